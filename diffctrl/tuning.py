"""Gain tuning by gradient through batches of closed-loop rollouts.

What is tuned: positive gains of the observer and the controller, per joint or shared: the state
observer gains l1, l2, l3 (Eq. (11)/(52)), the NDO gains c1, c2 (Eq. (53)), the barrier bound
k_a (Eq. (27)), k_1 (Eq. (32)) and K (Eq. (38)).  The optimiser works on unconstrained θ:

* a positive gain is g = exp(θ) (``transform = "log"``) or softplus(θ);
* the barrier bound is k_a = k_lo + exp(θ) (or softplus), k_lo = max_t |x_d(t)| + ``k_a_margin``
  over the longer of the tuning and evaluation horizons, so the BLF feasibility condition
  |x_d| < k_a of Eq. (27) holds for every θ.  When the config's output constraint is the
  default (task.constraint = k_a) it follows the tuned k_a, so a breach of the barrier is a
  breach of the task.

The loss of one rollout is a weighted sum of its metrics (:mod:`diffctrl.metrics`), each divided
by its mean over the training batch at the initial gains, so the weights are dimensionless and
the initial loss is Σ w:

    ℓ = Σ_m w_m · metric_m / scale_m,   m ∈ {rmse_steady, mse_steady, mse, effort, overload,
                                             chatter, breach}.

The batch loss is the mean of ℓ over the rollouts whose status is ok plus ``fail_penalty`` times
the fraction that failed (non-finite or barrier breached); failed rollouts contribute no gradient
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

Tuning rollouts use ``[tune.run]`` (a shorter horizon / coarser dt than the evaluation) and the
smooth observer (``observer.smooth = true``), whose time scale ``observer.eps`` is annealed
geometrically from ``eps_start`` to ``eps_end`` and never below 2·dt·max(l_i) (the explicit-Euler
stability limit of the smoothed observer, see :mod:`diffctrl.observers.levant`).

Gradients: reverse mode (``jax.value_and_grad`` through ``lax.scan`` with ``jax.checkpoint``
on segments of S steps, memory ∝ n/S + S: S ≈ √n by default, ``segment = 1`` remats every
step, memory ∝ n) or forward mode (``jax.jacfwd``: DiffTune-style sensitivity propagation, memory
independent of the horizon, cost growing with the number of tuned parameters).  ``auto`` picks
forward mode up to :data:`FORWARD_MAX_PARAMS` parameters and reverse mode above (measured by
``experiments/bench_grad.py``).
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from diffctrl import config as config_lib
from diffctrl import core, references, scenarios
from diffctrl.config import ConfigError, Field
from diffctrl.jobs import common

DEFAULT_GAINS = ("observer.l1", "observer.l2", "observer.l3", "observer.ndo_c1", "observer.ndo_c2",
                 "controller.k_a", "controller.k_1", "controller.K")
# Loss ingredients: metrics of diffctrl.metrics, and rmse_steady = sqrt(mse_steady) (rad), which
# weighs the tracking error linearly, like the MAE it stands for.
LOSS_METRICS = ("rmse_steady", "mse_steady", "mse", "effort", "overload", "chatter", "breach")
OPTIMIZERS = {
    "adam": optax.adam,
    "adamw": optax.adamw,
    "sgd": lambda lr: optax.sgd(lr, momentum=0.9),
    "rmsprop": optax.rmsprop,
}
SCHEDULES = ("constant", "cosine", "exponential", "warmup_cosine")
GRAD_MODES = ("auto", "forward", "reverse")
TRANSFORMS = ("log", "softplus")
# Forward mode's cost grows with the number of parameters (2.3x a forward batch for 1, 3.9x for
# 8, 5.5x for 16), reverse mode's does not (7.0x with sqrt(n) segments, 5.6x with per-step
# remat): on 2 CPU cores forward mode is the faster up to ~20 parameters
# (experiments/bench_grad.py, experiments/results/bench_grad_cpu.json).
FORWARD_MAX_PARAMS = 20
# observer.eps >= EPS_FLOOR·dt·max(l_i): the linearised smoothed observer has gains l_i/eps and
# explicit Euler needs dt·l_i/eps well below 1 (at dt = 2e-4, l = 15: eps = 5 ms is stable and
# finite-gradient, 2 ms is not).
EPS_FLOOR = 2.0
# Regrowth of the update's trust factor per accepted step after a backtrack halved it (10 steps ~ x2.6).
TRUST_GROWTH = 1.1

SCHEMA = {
    "per_joint": Field("bool", True, doc="one gain per joint (else one shared value)"),
    "transform": Field("str", "log", choices=TRANSFORMS),
    "k_a_margin": Field("float", 0.1, positive=True, doc="k_a >= max|x_d| + margin (rad)"),
    "steps": Field("int", 150, positive=True),
    "batch": Field("int", 8, positive=True, doc="training scenarios (fixed batch)"),
    "val_batch": Field("int", 8, nonneg=True, doc="held-out validation scenarios (0: none)"),
    "val_every": Field("int", 10, positive=True),
    "eval_batch": Field("int", 16, nonneg=True, doc="held-out scenarios of the final evaluation"),
    "checkpoint_every": Field("int", 1, positive=True),
    "optimizer": Field("str", "adam", choices=tuple(OPTIMIZERS)),
    "lr": Field("float", 0.05, positive=True, doc="peak learning rate (steps in log-gain)"),
    "lr_end": Field("float", 0.005, positive=True, doc="final learning rate (cosine, exponential)"),
    "schedule": Field("str", "cosine", choices=SCHEDULES),
    "warmup": Field("int", 0, nonneg=True, doc="warm-up steps (warmup_cosine)"),
    "clip": Field("float", 1.0, nonneg=True, doc="global-norm gradient clip (0: none)"),
    "grad_mode": Field("str", "auto", choices=GRAD_MODES),
    "segment": Field("int", 0, nonneg=True,
                     doc="reverse mode: remat segments of this many steps (0: about sqrt(steps), 1: every step)"),
    "eps_start": Field("float", 0.02, positive=True, doc="observer.eps at the first step (s)"),
    "eps_end": Field("float", 0.005, positive=True, doc="observer.eps at the last step (s)"),
    "fail_penalty": Field("float", 10.0, nonneg=True, doc="loss added per failed rollout fraction"),
    "select": Field("str", "best_val", choices=("best_val", "last"),
                    doc="result: the step with the lowest validation loss, or the last step"),
}
DEFAULT_WEIGHTS = {"rmse_steady": 1.0, "effort": 0.001, "overload": 0.002, "chatter": 0.01}
REPORTED = ("mae_steady_deg", "tau_peak", "status")


@dataclasses.dataclass(frozen=True)
class Settings:
    """The validated ``[tune]`` table: the keys of :data:`SCHEMA` (defaults and meaning there)
    and the sub-tables gains, weights, run and vary.  Build it with :func:`parse_settings`."""

    gains: tuple[str, ...]
    weights: tuple[tuple[str, float], ...]
    run: tuple[tuple[str, Any], ...]  # overrides of [run] for the tuning rollouts
    vary: dict = dataclasses.field(compare=False, hash=False)  # raw scenario spec
    per_joint: bool
    transform: str
    k_a_margin: float
    steps: int
    batch: int
    val_batch: int
    val_every: int
    eval_batch: int
    checkpoint_every: int
    optimizer: str
    lr: float
    lr_end: float
    schedule: str
    warmup: int
    clip: float
    grad_mode: str
    segment: int
    eps_start: float
    eps_end: float
    fail_penalty: float
    select: str


def parse_settings(raw: dict | None) -> Settings:
    """Validate a raw ``[tune]`` table; one-line :class:`ConfigError` naming ``tune.<key>``."""
    raw = {} if raw is None else raw
    sec = config_lib.validate_section("tune", raw, SCHEMA, None, allow_sub=("gains", "weights", "run", "vary"))
    gains = sec.pop("gains", list(DEFAULT_GAINS))
    if not (isinstance(gains, list) and gains and all(isinstance(g, str) for g in gains)):
        raise ConfigError(f"tune.gains must be a non-empty list of field names, got {gains!r}")
    if len(set(gains)) != len(gains):
        raise ConfigError(f"tune.gains lists a field twice, got {gains!r}")
    weights = sec.pop("weights", DEFAULT_WEIGHTS)
    if not isinstance(weights, dict) or not weights:
        raise ConfigError(f"tune.weights must be a table of metric = weight, got {weights!r}")
    for name, w in weights.items():
        if name not in LOSS_METRICS:
            raise ConfigError(f"tune.weights.{name}: unknown metric (known: {', '.join(LOSS_METRICS)})")
        if not isinstance(w, (int, float)) or isinstance(w, bool) or not math.isfinite(w) or w < 0:
            raise ConfigError(f"tune.weights.{name} must be a number >= 0, got {w!r}")
    if not any(w > 0 for w in weights.values()):
        raise ConfigError(f"tune.weights needs at least one weight > 0, got {weights!r}")
    run = sec.pop("run", {})
    if not isinstance(run, dict):
        raise ConfigError(f"tune.run must be a table of [run] keys, got {run!r}")
    for key in run:
        if key not in config_lib.RUN:
            raise ConfigError(f"unknown key tune.run.{key} (known: {', '.join(sorted(config_lib.RUN))})")
    run = config_lib.validate_section("tune.run", run, {k: config_lib.RUN[k] for k in run}, None)
    vary = sec.pop("vary", {})
    if sec["eps_end"] > sec["eps_start"]:
        raise ConfigError(f"tune.eps_end = {sec['eps_end']} must be <= tune.eps_start = {sec['eps_start']}")
    if sec["lr_end"] > sec["lr"]:
        raise ConfigError(f"tune.lr_end = {sec['lr_end']} must be <= tune.lr = {sec['lr']}")
    if sec["schedule"] == "warmup_cosine" and sec["warmup"] >= sec["steps"]:
        raise ConfigError(f"tune.warmup = {sec['warmup']} must be below tune.steps = {sec['steps']}")
    return Settings(gains=tuple(gains), weights=tuple((k, float(v)) for k, v in weights.items()),
                    run=tuple(run.items()), vary=vary, **sec)


# ----------------------------------------------------------------------------------------------
# Positive / feasible parametrisation.


def _positive(transform: str, theta):
    return jnp.exp(theta) if transform == "log" else jax.nn.softplus(theta)


def _positive_inverse(transform: str, g):
    g = np.asarray(g, np.float64)
    return np.log(g) if transform == "log" else g + np.log(-np.expm1(-g))


class Problem(NamedTuple):
    """Everything a tuner needs: the loops, the parametrisation, the scenario batches, the loss.

    Build it with :func:`make_problem`; every function here is pure and jit-able.
    """

    settings: Settings
    cfg: dict  # the evaluation config (validated, without the tune section)
    cfg_train: dict  # the tuning rollouts' config (tune.run overrides, smooth observer)
    loop_forward: core.Loop  # tuning rollouts, no checkpointing
    loop_reverse: core.Loop  # tuning rollouts, checkpointed scan
    loop_eval: core.Loop  # evaluation rollouts (exact observer as configured)
    shapes: dict  # path -> shape of θ[path]: (n,) per joint, () shared
    k_lo: dict  # path -> lower bound added to the positive part (k_a only)
    tie_constraint: bool  # task.constraint follows the tuned k_a
    spec: scenarios.Spec
    sets: dict  # "train" | "val" | "eval" -> (scenario values (B, ...), rollout keys (B, 2))
    weights: dict
    grad_mode: str  # "forward" | "reverse" (auto resolved)
    dtype: Any

    @property
    def n_params(self) -> int:
        return sum(math.prod(s) for s in self.shapes.values())

    def gains(self, theta: dict) -> dict:
        """θ -> physical gains {path: value}: positive, and k_a >= max|x_d| + margin."""
        tr = self.settings.transform
        return {p: self.k_lo.get(p, 0.0) + _positive(tr, theta[p]) for p in self.shapes}

    def theta(self, gains: dict) -> dict:
        """Physical gains -> θ (the inverse of :meth:`gains`)."""
        out = {}
        for p, shape in self.shapes.items():
            g = np.asarray(gains[p], np.float64) - np.asarray(self.k_lo.get(p, 0.0))
            g = g if shape else np.asarray(g).reshape(-1)[0]
            out[p] = jnp.asarray(_positive_inverse(self.settings.transform, g), self.dtype)
        return out


def _lookup_schema(cfg: dict, path: str) -> Field:
    field = config_lib.field_schema(cfg, path)
    if path.partition(".")[0] not in ("observer", "controller") or field is None:
        raise ConfigError(f"tune.gains: {path!r} is not an observer.* or controller.* field")
    return field


def make_problem(cfg: dict, settings: Settings | None = None) -> Problem:
    """Build the tuning problem from a validated config whose ``tune`` table holds the settings."""
    settings = parse_settings(cfg.get("tune")) if settings is None else settings
    base = {k: v for k, v in cfg.items() if k != "tune"}
    train_raw = copy.deepcopy(base)
    train_raw["run"].update(dict(settings.run))
    train_raw["observer"]["smooth"] = base["observer"]["discretization"] == "explicit"  # implicit: exact loop
    try:
        cfg_train = config_lib.validate(train_raw)
    except ConfigError as exc:
        raise ConfigError(f"tune.run: {exc}") from None
    dtype = config_lib._dtype(cfg_train)  # raises a ConfigError for float64 without x64

    spec = scenarios.parse(base, settings.vary, where="tune.vary")
    reserved = {"observer.eps", "task.constraint"}
    for path in spec.paths:
        if path in settings.gains or path in reserved:
            raise ConfigError(f"tune.vary.{path!r}: a tuned or tuner-controlled field cannot be varied")
        if path.startswith("reference.") and "controller.k_a" in settings.gains:
            raise ConfigError(f"tune.vary.{path!r}: k_a cannot be kept feasible when the reference varies")

    n = len(base["plant"]["q0"])
    horizon = max(base["run"]["horizon"], cfg_train["run"]["horizon"])
    xd_max = references.max_abs(config_lib._reference_params(base["reference"], np.float64), horizon)
    shapes, k_lo = {}, {}
    for path in settings.gains:
        if path in reserved:
            raise ConfigError(f"tune.gains: {path} is set by the tuner itself")
        field = _lookup_schema(base, path)
        value = config_lib.get_field(base, path)
        if path != "controller.k_a" and not field.positive:
            raise ConfigError(f"tune.gains: {path} is not a positive gain")
        if path == "controller.k_a":
            k_lo[path] = jnp.asarray(xd_max + settings.k_a_margin, dtype)
            if np.any(np.asarray(value) <= np.asarray(k_lo[path])):
                raise ConfigError(f"controller.k_a = {value} must exceed max |x_d| + tune.k_a_margin = "
                                  f"{np.round(np.asarray(k_lo[path]), 4).tolist()} to be tuned")
        vec = isinstance(value, list)
        if vec and not settings.per_joint and len(set(value)) > 1:
            raise ConfigError(f"tune.per_joint = false needs one value for all joints of {path}, got {value}")
        shapes[path] = (n,) if (vec and settings.per_joint) else ()
        if path in k_lo and not shapes[path]:
            k_lo[path] = jnp.max(k_lo[path])  # one shared k_a above every joint's max |x_d|

    loop_f = config_lib.build_loop(scenarios.static_config(cfg_train, spec))
    seg = settings.segment or max(int(round(math.sqrt(loop_f.config.n_steps))), 1)
    loop_r = loop_f._replace(config=dataclasses.replace(loop_f.config, checkpoint=True,
                                                        checkpoint_segment=seg))
    loop_e = config_lib.build_loop(scenarios.static_config(base, spec))

    draw = jax.vmap(scenarios.make_sampler(spec, dtype), in_axes=(None, 0))
    root = jax.random.PRNGKey(base["run"]["seed"])
    sets = {}
    for i, (name, size) in enumerate((("train", settings.batch), ("val", settings.val_batch),
                                      ("eval", settings.eval_batch))):
        k = jax.random.fold_in(root, i)
        idx = jnp.arange(size)
        vals = draw(jax.random.fold_in(k, 0), idx) if spec.fields else {}
        keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(jax.random.fold_in(k, 1), idx)
        sets[name] = (vals, keys)

    n_params = sum(math.prod(s) for s in shapes.values())
    mode = settings.grad_mode
    if mode == "auto":
        mode = "forward" if n_params <= FORWARD_MAX_PARAMS else "reverse"
    tied = base["task"]["constraint"] == base["controller"]["k_a"] if "k_a" in base["controller"] else False
    return Problem(settings=settings, cfg=base, cfg_train=cfg_train, loop_forward=loop_f,
                   loop_reverse=loop_r, loop_eval=loop_e, shapes=shapes, k_lo=k_lo,
                   tie_constraint=bool(tied) and "controller.k_a" in shapes, spec=spec, sets=sets,
                   weights=dict(settings.weights), grad_mode=mode, dtype=dtype)


# ----------------------------------------------------------------------------------------------
# The loss.


def _fields(problem: Problem) -> list[str]:
    out = list(problem.spec.paths) + list(problem.shapes) + ["observer.eps"]
    return out + (["task.constraint"] if problem.tie_constraint else [])


def smoothing(problem: Problem, theta: dict, eps):
    """The observer time scale used: eps, floored at EPS_FLOOR·dt·max(l_i) for stability."""
    g, cfg = problem.gains(theta), problem.cfg_train
    ls = [jnp.max(jnp.asarray(g.get(f"observer.{k}", cfg["observer"][k]))) for k in ("l1", "l2", "l3")]
    run = cfg["run"]
    return jnp.maximum(eps, EPS_FLOOR * run["dt"] * run["sample_every"] * jnp.max(jnp.stack(ls)))


def _values(problem: Problem, theta: dict, eps) -> dict:
    """The config fields one tuning rollout sets: tuned gains, observer.eps, the bound if tied."""
    g = problem.gains(theta)
    values = dict(g, **{"observer.eps": smoothing(problem, theta, eps)})
    if problem.tie_constraint:
        values["task.constraint"] = g["controller.k_a"]
    return values


def rollout_loss(problem: Problem, loop: core.Loop, theta: dict, eps, scenario: dict, key, scales: dict):
    """ℓ of one tuning rollout; returns (ℓ, (ℓ, ok, metrics)) (the aux form suits jacfwd too)."""
    build = config_lib.param_builder(problem.cfg_train, _fields(problem))
    m = core.rollout(loop, build({**scenario, **_values(problem, theta, eps)}), key).metrics
    m = dict(m, rmse_steady=jnp.sqrt(m["mse_steady"]))
    loss = sum(w * m[name] / scales[name] for name, w in problem.weights.items())
    ok = (m["status"] == 0) & jnp.isfinite(loss)
    return loss, (loss, ok, {k: m[k] for k in LOSS_METRICS + REPORTED})


def _combine(problem: Problem, losses, ok):
    """Mean over ok rollouts + fail_penalty x failed fraction (failed ones carry no value)."""
    n_ok = jnp.sum(ok)
    mean_ok = jnp.sum(jnp.where(ok, losses, 0.0)) / jnp.maximum(n_ok, 1)
    return mean_ok + problem.settings.fail_penalty * (1.0 - n_ok / ok.shape[0])


def batch_loss(problem: Problem, theta: dict, eps, scales: dict, which: str = "train"):
    """Batch loss of a scenario set (forward only); returns (loss, (ok, metrics))."""
    vals, keys = problem.sets[which]
    f = lambda v, k: rollout_loss(problem, problem.loop_forward, theta, eps, v, k, scales)[1]
    losses, ok, m = jax.vmap(f)(vals, keys)
    return _combine(problem, losses, ok), (ok, m)


def value_and_grad(problem: Problem, theta: dict, eps, scales: dict, mode: str | None = None):
    """Training-batch loss and its gradient in θ, by forward or reverse mode.

    Per-rollout gradients of failed rollouts are dropped by value (``where`` on the gradient,
    not inside the differentiated function), so NaNs in them never reach the average.  A rollout
    whose loss is finite but whose gradient is not (it is about to diverge) counts as failed.
    Returns (loss, grad, (ok, metrics)).
    """
    mode = mode or problem.grad_mode
    vals, keys = problem.sets["train"]
    if mode == "reverse":
        def one(v, k):
            f = lambda th: rollout_loss(problem, problem.loop_reverse, th, eps, v, k, scales)
            (_, aux), g = jax.value_and_grad(f, has_aux=True)(theta)
            return g, aux
    elif mode == "forward":
        def one(v, k):
            f = lambda th: rollout_loss(problem, problem.loop_forward, th, eps, v, k, scales)
            return jax.jacfwd(f, has_aux=True)(theta)
    else:
        raise ValueError(f"grad mode must be forward or reverse, got {mode!r}")
    grads, (losses, ok, m) = jax.vmap(one)(vals, keys)
    finite_g = [jnp.all(jnp.isfinite(g.reshape(g.shape[0], -1)), axis=1) for g in jax.tree.leaves(grads)]
    ok = ok & jnp.all(jnp.stack(finite_g), axis=0)  # a rollout with a non-finite gradient failed too
    n_ok = jnp.maximum(jnp.sum(ok), 1)
    mask = lambda g: jnp.where(ok.reshape((-1,) + (1,) * (g.ndim - 1)), g, 0.0)
    grad = jax.tree.map(lambda g: jnp.sum(mask(g), axis=0) / n_ok, grads)
    return _combine(problem, losses, ok), grad, (ok, m)


def initial_scales(problem: Problem) -> dict:
    """Per-metric normalisation: batch mean over ok rollouts at the initial gains and eps_start
    (1 where that mean is zero or undefined, e.g. no saturation at the start)."""
    theta0 = problem.theta({p: config_lib.get_field(problem.cfg, p) for p in problem.shapes})
    ones = {k: jnp.ones((), problem.dtype) for k in problem.weights}
    _, (ok, m) = jax.jit(functools.partial(batch_loss, problem))(theta0, problem.settings.eps_start, ones)
    ok = np.asarray(ok)
    out = {}
    for k in problem.weights:
        v = np.asarray(m[k], np.float64)[ok]
        mean = float(v.mean()) if v.size else 0.0
        out[k] = mean if (math.isfinite(mean) and mean > 0) else 1.0
    return out


# ----------------------------------------------------------------------------------------------
# The optimiser.


def make_schedule(s: Settings) -> optax.Schedule:
    if s.schedule == "constant":
        return optax.constant_schedule(s.lr)
    if s.schedule == "cosine":
        return optax.cosine_decay_schedule(s.lr, s.steps, alpha=s.lr_end / s.lr)
    if s.schedule == "exponential":
        return optax.exponential_decay(s.lr, s.steps, decay_rate=s.lr_end / s.lr)
    return optax.warmup_cosine_decay_schedule(0.0, s.lr, s.warmup, s.steps, end_value=s.lr_end)


def make_optimizer(s: Settings) -> optax.GradientTransformation:
    """Clip by global norm (if ``clip`` > 0), then the chosen optimiser on the lr schedule."""
    opt = OPTIMIZERS[s.optimizer](make_schedule(s))
    return optax.chain(optax.clip_by_global_norm(s.clip), opt) if s.clip > 0 else opt


def eps_schedule(s: Settings, step):
    """Geometric annealing of the observer's smoothing time scale, eps_start -> eps_end."""
    frac = jnp.minimum(step / max(s.steps - 1, 1), 1.0)
    return s.eps_start * (s.eps_end / s.eps_start) ** frac


class TuneState(NamedTuple):
    step: jax.Array  # () int32, steps taken (all kinds)
    theta: dict
    opt_state: Any
    theta_ref: dict  # the last accepted point
    n_ok_ref: jax.Array  # () int32, its number of ok training rollouts (-1 before the first step)
    skipped: jax.Array  # () int32, steps skipped for a non-finite loss or gradient
    backtracked: jax.Array  # () int32, steps that halved back towards theta_ref
    trust: jax.Array  # () multiplier of the update: halved by a backtrack or skip, regrows by TRUST_GROWTH


class StepInfo(NamedTuple):
    loss: jax.Array
    grad_norm: jax.Array
    eps: jax.Array
    lr: jax.Array
    n_ok: jax.Array


def init_state(opt: optax.GradientTransformation, theta: dict) -> TuneState:
    zero = jnp.zeros((), jnp.int32)
    return TuneState(step=zero, theta=theta, opt_state=opt.init(theta), theta_ref=theta,
                     n_ok_ref=zero - 1, skipped=zero, backtracked=zero,
                     trust=jnp.ones((), jax.tree.leaves(theta)[0].dtype))


def train_step(problem: Problem, opt: optax.GradientTransformation, scales: dict,
               state: TuneState) -> tuple[TuneState, StepInfo]:
    """One step of the tuner (pure; jit it).  At the current θ the batch loss and gradient are
    evaluated, then exactly one of:

    * accept: the optimiser update (times ``trust``) is applied, θ becomes the reference point;
    * backtrack: fewer training rollouts are ok than at the reference point (the last update
      crossed a stability boundary, where failed rollouts carry no gradient to push back), so
      θ moves halfway back towards the reference and the optimiser state is kept;
    * skip: the loss or gradient is non-finite (or no rollout is ok): θ also moves halfway back
      (staying would repeat the same non-finite evaluation once eps has stopped changing).

    A backtrack or skip halves ``trust``, each accepted step multiplies it by TRUST_GROWTH (at
    most 1): without it Adam's momentum carries θ straight back across the boundary it just
    retreated from, and the run oscillates there instead of settling near it.
    """
    eps = eps_schedule(problem.settings, state.step)
    loss, grad, (ok, _) = value_and_grad(problem, state.theta, eps, scales)
    n_ok = jnp.sum(ok).astype(jnp.int32)
    updates, opt_state = opt.update(grad, state.opt_state, state.theta)
    theta = optax.apply_updates(state.theta, jax.tree.map(lambda u: state.trust * u, updates))
    finite = lambda t: jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(t)]))
    back = n_ok < state.n_ok_ref
    good = ~back & jnp.isfinite(loss) & finite(grad) & finite(theta) & (n_ok > 0)
    pick = lambda c, a, b: jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)
    halfway = jax.tree.map(lambda r, t: r + 0.5 * (t - r), state.theta_ref, state.theta)
    new = TuneState(step=state.step + 1,
                    theta=pick(good, theta, halfway),
                    opt_state=pick(good, opt_state, state.opt_state),
                    theta_ref=pick(good, state.theta, state.theta_ref),
                    n_ok_ref=jnp.where(good, n_ok, state.n_ok_ref),
                    skipped=state.skipped + (~good & ~back).astype(jnp.int32),
                    backtracked=state.backtracked + back.astype(jnp.int32),
                    trust=jnp.where(good, jnp.minimum(1.0, TRUST_GROWTH * state.trust), 0.5 * state.trust))
    lr = state.trust * make_schedule(problem.settings)(state.step - state.skipped - state.backtracked)
    return new, StepInfo(loss=loss, grad_norm=optax.tree.norm(grad), eps=smoothing(problem, state.theta, eps),
                         lr=jnp.asarray(lr), n_ok=n_ok)


# ----------------------------------------------------------------------------------------------
# Checkpoints: plain NPZ, tied to the config by a fingerprint.

HISTORY_KEYS = ("step", "loss", "val_loss", "eps", "lr", "grad_norm", "n_ok", "skipped", "backtracked",
                "step_time")


def fingerprint(problem: Problem) -> str:
    """SHA-256 of the evaluation config and the tune settings: what a checkpoint belongs to."""
    s = dataclasses.asdict(problem.settings)
    blob = json.dumps(common.to_jsonable({"config": problem.cfg, "tune": s}), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


class History:
    """Per-step records (lists of floats) and the physical gains after every step."""

    def __init__(self, problem: Problem):
        self.rows = {k: [] for k in HISTORY_KEYS}
        self.gains = {p: [] for p in problem.shapes}

    def append(self, row: dict, gains: dict):
        for k in HISTORY_KEYS:
            self.rows[k].append(float(row[k]))
        for p in self.gains:
            self.gains[p].append(np.asarray(gains[p], np.float64).tolist())

    def arrays(self) -> dict:
        out = {f"hist_{k}": np.asarray(v, np.float64) for k, v in self.rows.items()}
        out.update({f"gain_{p}": np.asarray(v, np.float64) for p, v in self.gains.items()})
        return out

    @classmethod
    def from_arrays(cls, problem: Problem, z: dict) -> "History":
        h = cls(problem)
        h.rows = {k: z[f"hist_{k}"].tolist() for k in HISTORY_KEYS}
        h.gains = {p: z[f"gain_{p}"].tolist() for p in h.gains}
        return h


def save_checkpoint(path, problem: Problem, state: TuneState, scales: dict, history: History) -> None:
    leaves = {f"state_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}
    common.write_npz(path, fingerprint=np.asarray(fingerprint(problem)), scale_names=np.asarray(list(scales)),
                     scale_values=np.asarray(list(scales.values()), np.float64), **leaves, **history.arrays())


def load_checkpoint(path, problem: Problem, template: TuneState):
    """Restore (state, scales, history); refuse a checkpoint of another config."""
    try:
        z = common.read_npz(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read checkpoint {path}: {exc}") from None
    if str(z.get("fingerprint")) != fingerprint(problem):
        raise ConfigError(f"checkpoint {path} was written by a different config or tune settings "
                          f"(remove it or use another --out)")
    leaves, treedef = jax.tree.flatten(template)
    state = jax.tree.unflatten(treedef, [jnp.asarray(z[f"state_{i}"], x.dtype) for i, x in enumerate(leaves)])
    scales = dict(zip(z["scale_names"].tolist(), z["scale_values"].tolist()))
    return state, scales, History.from_arrays(problem, z)


# ----------------------------------------------------------------------------------------------
# The tuning loop.


class TuneResult(NamedTuple):
    gains: dict  # tuned physical gains {path: list or float} (of the selected step)
    initial_gains: dict
    theta: dict  # θ of the selected step
    selected_step: int  # 0: the initial gains
    history: History
    scales: dict
    state: TuneState  # the state after the last step


def gains_report(problem: Problem, theta: dict) -> dict:
    """Physical gains as plain Python, shaped like the config fields (lists per joint)."""
    out = {}
    for p, g in problem.gains(theta).items():
        v = np.asarray(g, np.float64)
        base = config_lib.get_field(problem.cfg, p)
        out[p] = np.broadcast_to(v, (len(base),)).tolist() if isinstance(base, list) else float(v)
    return out


def tune(problem: Problem, *, out: str | Path | None = None, resume: bool = False, progress: bool = True,
         callback: Callable[[int, dict], None] | None = None) -> TuneResult:
    """Run the gradient tuner; with ``out`` it checkpoints to ``out/checkpoint.npz`` every
    ``checkpoint_every`` steps and ``resume=True`` continues from there exactly.

    The validation loss (every ``val_every`` steps and at the end) is evaluated at the final
    smoothing ``eps_end``, so values of different steps compare; with ``select = "best_val"``
    the result is the step with the lowest one.  ``callback(step, row)`` is called after every
    step (after the checkpoint is written).
    """
    s = problem.settings
    opt = make_optimizer(s)
    theta0 = problem.theta({p: config_lib.get_field(problem.cfg, p) for p in problem.shapes})
    state = init_state(opt, theta0)
    ckpt = Path(out) / "checkpoint.npz" if out is not None else None
    if resume and ckpt is not None and ckpt.exists():
        state, scales, history = load_checkpoint(ckpt, problem, state)
    else:
        scales, history = initial_scales(problem), History(problem)
    scales_j = {k: jnp.asarray(v, problem.dtype) for k, v in scales.items()}

    step_fn = jax.jit(functools.partial(train_step, problem, opt, scales_j))
    val_fn = jax.jit(lambda th, eps: batch_loss(problem, th, eps, scales_j, "val")[0])
    gains_fn = jax.jit(problem.gains)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=s.steps, initial=int(state.step), desc=f"tune ({problem.grad_mode})", unit="step")
    last_val = history.rows["val_loss"][-1] if history.rows["val_loss"] else math.nan
    for k in range(int(state.step), s.steps):
        t0 = time.perf_counter()
        state, info = step_fn(state)
        info = jax.device_get(info)
        step_time = time.perf_counter() - t0
        val = math.nan
        if s.val_batch and ((k + 1) % s.val_every == 0 or k + 1 == s.steps):
            val = float(val_fn(state.theta, s.eps_end))
            last_val = val
        row = dict(step=k + 1, loss=info.loss, val_loss=val, eps=info.eps, lr=info.lr, grad_norm=info.grad_norm,
                   n_ok=info.n_ok, skipped=state.skipped, backtracked=state.backtracked, step_time=step_time)
        history.append(row, jax.device_get(gains_fn(state.theta)))
        if ckpt is not None and ((k + 1) % s.checkpoint_every == 0 or k + 1 == s.steps):
            save_checkpoint(ckpt, problem, state, scales, history)
        if bar is not None:
            bar.set_postfix(loss=f"{float(info.loss):.4g}", val=f"{last_val:.4g}", step_s=f"{step_time:.2f}",
                            skipped=int(state.skipped), back=int(state.backtracked))
            bar.update(1)
        if callback is not None:
            callback(k + 1, row)
    if bar is not None:
        bar.close()
    val = np.asarray(history.rows["val_loss"], np.float64)
    theta, chosen = state.theta, s.steps
    if s.select == "best_val" and np.isfinite(val).any():
        chosen = int(np.nanargmin(val)) + 1
        theta = problem.theta({p: history.gains[p][chosen - 1] for p in problem.shapes})
    return TuneResult(gains=gains_report(problem, theta), initial_gains=gains_report(problem, theta0),
                      theta=theta, selected_step=chosen, history=history, scales=scales, state=state)


# ----------------------------------------------------------------------------------------------
# Evaluation on the full evaluation config with the exact observer.


def evaluate(problem: Problem, gains_list: list[dict], *, trajectory: bool = False) -> list[dict]:
    """For each set of gains: metrics of the nominal evaluation case and of the held-out batch.

    Each result is {"nominal": metrics, "held_out": batched metrics (if eval_batch > 0),
    "trajectory": StepRecord of the nominal case (with ``trajectory=True``)}.
    """
    tie = ["task.constraint"] if problem.tie_constraint else []
    build = config_lib.param_builder(problem.cfg, list(problem.spec.paths) + list(problem.shapes) + tie)
    loop = problem.loop_eval
    key = jax.random.PRNGKey(problem.cfg["run"]["seed"])
    one = jax.jit(lambda gv: core.rollout(loop, build(gv), key, trajectory=trajectory))
    batch = jax.jit(jax.vmap(lambda v, k, gv: core.rollout(loop, build({**v, **gv}), k).metrics,
                             in_axes=(0, 0, None)))
    vals, keys = problem.sets["eval"]
    results = []
    for gains in gains_list:
        g = {p: jnp.asarray(v, problem.dtype) for p, v in gains.items()}
        if problem.tie_constraint:
            g["task.constraint"] = g["controller.k_a"]
        res = jax.block_until_ready(one(g))
        r = {"nominal": res.metrics}
        if trajectory:
            r["trajectory"] = res.trajectory
        if keys.shape[0]:
            r["held_out"] = jax.block_until_ready(batch(vals, keys, g))
        results.append(r)
    return results


def tuned_config(problem: Problem, gains: dict) -> dict:
    """The evaluation config with the tuned gains (task.constraint left to follow k_a if tied)."""
    cfg = copy.deepcopy(problem.cfg)
    for path, v in gains.items():
        sec, _, key = path.partition(".")
        cfg[sec][key] = v
    if problem.tie_constraint:
        cfg["task"].pop("constraint")
    return cfg
