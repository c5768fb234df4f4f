"""Tuning config fields over batches of closed-loop rollouts: by Levenberg-Marquardt on the
tracking errors, by gradient descent, by a population of descents, by CMA-ES, or CMA-ES then
Levenberg-Marquardt, all on the same objective, scenarios and budget.

What is tuned: ``tune.fields``, any numeric non-static field of any section and any plant /
controller kind (default: the fields declared ``tunable``: the state observer gains l1, l2, l3
(Eq. (11)/(52)), the NDO gains c1, c2 (Eq. (53)), the barrier bound k_a (Eq. (27)), k1 (Eq. (32))
and K (Eq. (38))), per joint or shared.  Every method moves one unconstrained θ
(:mod:`~diffctrl.tune.params`, ``Problem.gains`` / ``Problem.theta``): a log-scale field is
g = exp(θ) (or softplus), a linear one g = s·θ, a bounded one stays in [low, high] through a
logistic map; the barrier bound is k_a = k_lo + exp(θ), k_lo = max_t |x_d(t)| + ``k_a_margin``
over the longer of the tuning and evaluation horizons, so the BLF feasibility condition
|x_d| < k_a of Eq. (27) holds for every θ.  When the config's output constraint is the default
(task.constraint = k_a) it follows the tuned k_a, so a breach of the barrier is a breach of the task.

How (``tune.method``, :mod:`~diffctrl.tune.methods`): ``lm`` (trust-region
Levenberg-Marquardt on the residual vector of steady-window tracking errors, Jacobians by
forward-mode sensitivities through the scan, :mod:`~diffctrl.tune.lm`), ``gradient`` (optax,
below), ``population`` (``tune.population.size`` such descents from perturbed starts, one
vmapped step), ``cmaes`` (the ``cma`` package, each generation one vmapped batch) or
``cmaes_lm`` (CMA-ES for a share of the budget, then ``lm`` from its best point).  The driver
(:func:`tune`) runs the method until ``tune.budget`` training rollouts are spent, validates its
candidates every ``val_every`` steps and returns the best by validation.

The loss of one rollout is a weighted sum of its metrics (:mod:`diffctrl.metrics`), each divided
by its mean over the training batch at the initial gains, so the weights are dimensionless and
the initial loss is Σ w:

    ℓ = Σ_m w_m · metric_m / scale_m,   m ∈ :data:`LOSS_METRICS` (rmse_steady, effort, chatter,
                                             tau_cmd_peak_steady, ...).

The batch loss (``tune.aggregate``) is the mean of ℓ over the rollouts whose status is ok, or
with ``"cvar"`` the mean of the worst ``cvar_alpha`` fraction of them (a tail-aware loss), plus
``fail_penalty`` times the fraction that failed (non-finite or barrier breached); failed rollouts contribute no gradient
(their per-rollout gradients are dropped by value, so a NaN in them cannot leak through).  A step
whose loss or gradient is still non-finite is skipped and counted; θ is never updated to a
non-finite value.  Because failed rollouts carry no gradient, nothing pushes θ back from a
stability boundary once it is crossed: a step at which fewer training rollouts are ok than at
the last accepted point moves θ halfway back to that point instead (backtracking, counted), as
does a skipped step, and the next updates are damped (``trust``) so that the run settles near
the boundary instead of oscillating across it.  The result is the step with the lowest
validation loss (``select = "best_val"``) or the last.

Scenarios (plant errors, disturbance, noise, initial state, ...) come from a
:mod:`diffctrl.scenarios` spec (``[tune.vary]``): a fixed training batch, a held-out validation
batch reported every ``val_every`` steps, and a held-out evaluation batch run at the end on the
evaluation config (the config file's own ``[run]``, with the exact observer).  Rollout i of a
set draws its scenario from fold_in(set_key, i), so any rollout can be re-run alone.

Tuning rollouts use ``[tune.run]`` (a shorter horizon / coarser dt than the evaluation).  With
the implicit observer (``observer.discretization = "implicit"``, the packaged config) they run
the exact loop, the same one the evaluation uses, for every method.  Only an explicit-observer
config trains on the smooth observer (``observer.smooth = true``), whose time scale
``observer.eps`` is annealed geometrically from ``eps_start`` to ``eps_end`` and never below
2·dt·max(l_i) (the explicit-Euler stability limit of the smoothed observer, see
:mod:`diffctrl.observers.levant`).

Gradients: reverse mode (``jax.value_and_grad`` through ``lax.scan`` with ``jax.checkpoint``
on segments of S steps, memory ∝ n/S + S: S ≈ √n by default, ``segment = 1`` remats every
step, memory ∝ n) or forward mode (``jax.jacfwd``: DiffTune-style sensitivity propagation, memory
independent of the horizon, cost growing with the number of tuned parameters).  ``auto`` picks
forward mode up to :data:`FORWARD_MAX_PARAMS` parameters and reverse mode above (measured by
``experiments/bench_grad.py``).

The package, one module per job: :mod:`~diffctrl.tune.settings` (the ``[tune]`` schema),
:mod:`~diffctrl.tune.params` (parametrisation), :mod:`~diffctrl.tune.problem`,
:mod:`~diffctrl.tune.loss`, :mod:`~diffctrl.tune.optim` (optax chain + the backtracking
transformation), :mod:`~diffctrl.tune.methods` and :mod:`~diffctrl.tune.cmaes` (the tuners),
:mod:`~diffctrl.tune.checkpoint`, :mod:`~diffctrl.tune.driver` (:func:`tune`),
:mod:`~diffctrl.tune.evaluate` and :mod:`~diffctrl.tune.artefacts` (:func:`run`: tune into a run
folder and write what ``diffctrl tune`` writes, for the CLI and a Python user alike).
"""
from __future__ import annotations

from diffctrl.tune.checkpoint import HISTORY_KEYS, TIMING_KEYS, History, fingerprint, load_checkpoint, save_checkpoint
from diffctrl.tune.driver import TuneResult, gains_report, open_folder, tune
from diffctrl.tune.artefacts import TuneRun, run
from diffctrl.tune.evaluate import evaluate, gains_from_params, held_out_summary, report, tuned_config, tuned_params
from diffctrl.tune.loss import (batch_loss, forward_batch, initial_scales, metrics_program, rollout_loss, smoothing,
                                value_and_grad)
from diffctrl.tune.optim import (BacktrackState, StepInfo, TuneState, backtrack_on_failure, eps_schedule,
                                 init_state, make_optimizer, make_schedule, train_step)
from diffctrl.tune.lm import CMAESLM, LM
from diffctrl.tune.methods import Gradient, Method, Population, make_fitness, make_method, method_class
from diffctrl.tune.params import FieldMap
from diffctrl.tune.problem import Problem, make_problem
from diffctrl.tune.settings import (CMAES_SCHEMA, DEFAULT_GAINS, LM_SCHEMA, DEFAULT_WEIGHTS, EPS_FLOOR, FORWARD_MAX_PARAMS,
                                    GRAD_MODES, LOSS_METRICS, METHODS, OPTIMIZERS, POPULATION_SCHEMA, SCALES,
                                    SCHEDULES, SCHEMA, TRANSFORMS, TRUST_GROWTH, LOSS_JUMP, FieldSpec, Settings,
                                    parse_settings)

__all__ = [
    "CMAES_SCHEMA", "CMAESLM", "LM", "LM_SCHEMA", "FieldMap", "FieldSpec", "Gradient", "METHODS", "Method", "POPULATION_SCHEMA", "Population",
    "SCALES", "TIMING_KEYS", "make_fitness", "make_method", "method_class",
    "BacktrackState", "DEFAULT_GAINS", "DEFAULT_WEIGHTS", "EPS_FLOOR", "FORWARD_MAX_PARAMS", "GRAD_MODES",
    "HISTORY_KEYS", "History", "LOSS_METRICS", "OPTIMIZERS", "Problem", "SCHEDULES", "SCHEMA", "Settings",
    "StepInfo", "TRANSFORMS", "TRUST_GROWTH", "LOSS_JUMP", "TuneResult", "TuneState", "backtrack_on_failure", "batch_loss",
    "eps_schedule", "evaluate", "forward_batch", "metrics_program", "fingerprint", "gains_from_params", "gains_report", "held_out_summary", "init_state", "initial_scales", "load_checkpoint",
    "make_optimizer", "make_problem", "make_schedule", "open_folder", "parse_settings", "report", "rollout_loss",
    "save_checkpoint", "smoothing", "train_step", "tune", "tuned_config", "tuned_params", "value_and_grad", "TuneRun", "run",
]
