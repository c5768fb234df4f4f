"""The ``[tune]`` table: its schema, the loss ingredients, the optimiser and method choices, and
:func:`parse_settings` (one-line :class:`ConfigError` naming ``tune.<key>``); ``[tune.limits]`` (metric = ratio,
with ``limit_penalty`` and ``limit_ref``) declares the constraints that :mod:`diffctrl.tune.loss` applies as a hinge.

``tune.fields`` lists what is tuned: each entry a field name (``"controller.k1"``) or an inline
table ``{field = "controller.gamma", scale = "log" | "linear", low = ..., high = ...}``
(:class:`FieldSpec`); the entries are checked against the config's fields by
:func:`diffctrl.tune.params.parametrise`.  ``tune.method`` picks the tuner
(:mod:`diffctrl.tune.methods`), ``tune.budget`` the training rollouts of the whole run,
``[tune.init]`` where the tuner starts (``field = value`` for some tuned fields; the others start
at the config's values, which stay the evaluation's baseline either way)."""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import optax

from diffctrl import config as config_lib
from diffctrl.config import ConfigError, Field

DEFAULT_GAINS = config_lib.tunable_fields()  # declared by the components (tunable=True)
# Loss ingredients: metrics of diffctrl.metrics, and rmse_steady = sqrt(mse_steady) (rad), which
# weighs the tracking error linearly, like the MAE it stands for; chatter_steady is the torque
# change per step over the steady window only (there the noise the loop amplifies, where chatter
# is dominated by the saturated start); tau_cmd_peak_steady (N·m, per joint, its mean over
# joints in the loss) is the peak commanded torque of the steady window.
# slow_time_steady (s) = 1 / max(-lambda, 1e-3 /s), lambda the largest finite-time Lyapunov exponent
# over the steady window (diffctrl.stability.lyapunov_exponent): the time constant of the loop's
# slowest mode along its trajectory, 1000 s where it is neutral or unstable; computed (a second
# scan with one tangent, about 1.5x a rollout) only when a weight or a limit names it.
LOSS_METRICS = ("rmse_steady", "mse_steady", "mse", "effort", "overload", "chatter", "chatter_steady",
                "breach", "tau_cmd_peak_steady", "slow_time_steady")
OPTIMIZERS = {
    "adam": optax.adam,
    "adamw": optax.adamw,
    "sgd": lambda lr: optax.sgd(lr, momentum=0.9),
    "rmsprop": optax.rmsprop,
}
SCHEDULES = ("constant", "cosine", "exponential", "warmup_cosine")
GRAD_MODES = ("auto", "forward", "reverse")
AGGREGATES = ("mean", "cvar")  # the batch loss over rollouts (diffctrl.tune.loss.aggregate)
TRANSFORMS = ("log", "softplus")
# tune.limits: the reference of a limit "metric <= ratio x reference" (diffctrl.tune.loss.limit_hinge):
# the scenario set's max over its ok rollouts at the starting values, for every rollout ("batch", the
# statistic the tune report gives for tau_cmd_peak_steady: its held-out max), or each rollout's own
# value at the starting values ("rollout").
LIMIT_REFS = ("batch", "rollout")
METHODS = ("gradient", "cmaes", "population", "lm", "cmaes_lm")
SCALES = ("log", "linear")
# tune.normalize: what the loss divides a metric by (diffctrl.tune.loss.initial_scales).  "batch": its
# training-batch mean at the start, over rollouts and joints, with the tracking terms pooled over the
# joints (rmse_steady = sqrt of the joints' mean squared error); "joint": every per-joint metric by
# that joint's own mean, the tracking terms taken per joint (rmse_steady = the joints' mean of
# rmse_j / rmse_j(start)): each joint's relative error weighs the same, whatever its size.
NORMALIZE = ("batch", "joint")
# Forward mode's cost grows with the number of parameters, reverse mode's does not.  First
# round (explicit observer, float64, batch 8): forward 2.3x a forward batch for 1, 3.9x for 8,
# 5.5x for 16; reverse 7.0x with sqrt(n) segments, 5.6x with per-step remat, so forward mode up
# to ~20 parameters.  The default config now (implicit, float32, batch 32, 2026-12-18): forward
# 3.1x / 5.1x / 7.0x for 1 / 8 / 16, reverse 5.7x per-step remat: the crossover has moved to
# ~10-12 parameters; the threshold is left at 20 until remeasured on more cases
# (experiments/bench_grad.py, experiments/results/bench_grad/cpu*.json).
FORWARD_MAX_PARAMS = 20
# observer.eps >= EPS_FLOOR·dt·max(l_i): the linearised smoothed observer has gains l_i/eps and
# explicit Euler needs dt·l_i/eps well below 1 (at dt = 2e-4, l = 15: eps = 5 ms is stable and
# finite-gradient, 2 ms is not).
EPS_FLOOR = 2.0
# Regrowth of the update's trust factor per accepted step after a backtrack halved it (10 steps ~ x2.6).
TRUST_GROWTH = 1.1
# A step whose training loss exceeds LOSS_JUMP x the last accepted loss is backtracked like one
# that loses rollouts: past the start-up stability cliff the loop stays finite and "ok" but stops
# tracking (the default tune's loss went 0.24 -> 3.5 -> 48.6 with all 32 rollouts ok, and never came
# back: docs/tuning.md).  Adam's ordinary steps raise the loss by far less than 2x.
LOSS_JUMP = 2.0

SCHEMA = {
    "method": Field("str", "gradient", choices=METHODS,
                    doc="gradient (optax), cmaes (the cma package), population (vmapped gradient restarts), lm "
                        "(trust-region Levenberg-Marquardt on the residual vector) or cmaes_lm (CMA-ES, then lm)"),
    "budget": Field("int", 0, ge=0, lt=2 ** 31,
                    doc="training rollouts of the whole run (0: steps x batch); every method stops within it"),
    "per_joint": Field("bool", True, doc="one gain per joint (else one shared value)"),
    "transform": Field("str", "log", choices=TRANSFORMS, doc="map of an unbounded log-scale field: exp or softplus"),
    "k_a_margin": Field("float", 0.1, positive=True, doc="k_a >= max|x_d| + margin (rad)"),
    "steps": Field("int", 150, gt=0, lt=2 ** 31),
    "batch": Field("int", 8, gt=0, lt=2 ** 31, doc="training scenarios (fixed batch)"),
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
    "aggregate": Field("str", "mean", choices=AGGREGATES,
                       doc="batch loss: mean over ok rollouts + fail_penalty x failed fraction, or the CVaR "
                           "(mean of the worst cvar_alpha fraction, a failed rollout counted at fail_penalty)"),
    "cvar_alpha": Field("float", 0.25, gt=0.0, le=1.0, doc="aggregate = cvar: the tail fraction averaged"),
    "rollout_clip": Field("float", 0.0, nonneg=True,
                          doc="clip each rollout's gradient to this global norm before the batch sum (0: none)"),
    "limit_penalty": Field("float", 100.0, nonneg=True,
                           doc="weight of the hinge of tune.limits: loss += limit_penalty x sum over limited metrics "
                               "and joints of max(0, metric / (ratio x reference) - 1), per rollout"),
    "limit_ref": Field("str", "batch", choices=LIMIT_REFS,
                       doc="reference of tune.limits: the scenario set's max over ok rollouts at the starting "
                           "values (batch) or each rollout's own value there (rollout)"),
    "normalize": Field("str", "batch", choices=NORMALIZE,
                       doc="loss scales: each metric over its training-batch mean at the start (batch), or each "
                           "joint's tracking error (and per-joint metric) over that joint's own (joint)"),
    "select": Field("str", "best_val", choices=("best_val", "last"),
                    doc="result: the step with the lowest validation loss, or the last step"),
    "allow_plant": Field("bool", False, doc="let tune.fields move the system itself (plant, disturbance, noise, "
                                            "reference, task, the drive's true actuator fields), not only the "
                                            "controller, observer and deadzone compensation (CONTROLLER_SIDE)"),
}
# What a tuner moves without tune.allow_plant: the controller's side of the loop.
CONTROLLER_SIDE = ("controller.", "observer.", "actuator.nominal_b_r", "actuator.nominal_b_l")
# [tune.cmaes] and [tune.population]: the methods' own keys.
CMAES_SCHEMA = {
    "library": Field("str", "cma", choices=("cma", "evosax"),
                     doc="the CMA-ES implementation: the cma package (ask / tell on the host) or evosax's CMA_ES (jitted)"),
    "popsize": Field("int", 0, ge=0, lt=2 ** 31, doc="candidates per generation, 0 or >= 2 (0: CMA-ES's 4 + 3 ln(dim))"),
    "sigma0": Field("float", 0.3, positive=True, doc="initial step size in theta (log-gain: a factor e^0.3)"),
    "seed": Field("int", 1, ge=1, lt=2**32, doc="the search's random seed (replayed on --resume)"),
}
POPULATION_SCHEMA = {
    "size": Field("int", 8, positive=True, doc="gradient descents run side by side (member 0 starts at the config)"),
    "spread": Field("float", 0.3, nonneg=True, doc="std of the other members' start around the config, in theta"),
    "seed": Field("int", 1, nonneg=True, lt=2**32, doc="seed of the start perturbations"),
}
# [tune.lm]: the Levenberg-Marquardt method (diffctrl.tune.lm) and the hybrid cmaes_lm.
LM_SCHEMA = {
    "trials": Field("int", 4, positive=True,
                    doc="trial steps per Jacobian, damping mu x growth^k (k = 0 .. trials - 1), one batch"),
    "mu0": Field("float", 0.1, positive=True, doc="initial damping, relative to diag(J'J) (Marquardt scaling)"),
    "growth": Field("float", 4.0, gt=1.0, doc="factor between the trials' damping values"),
    "prior": Field("float", 1.0e-4, nonneg=True,
                   doc="weight of 0.5 prior |theta - theta0|^2 added to the loss (flat directions stay near the start)"),
    "max_step": Field("float", 1.0, positive=True, doc="largest step of one theta entry per iteration (log-gain: a factor e)"),
    "stride": Field("int", 4, positive=True, doc="tracking residuals every stride control steps of the steady window"),
    "memory": Field("int", 3, nonneg=True,
                    doc="directions of the last cliff-crossing trials, excluded from later steps (0: none)"),
    "global_budget": Field("float", 0.5, gt=0.0, lt=1.0,
                           doc="cmaes_lm: the fraction of tune.budget spent by CMA-ES before lm polishes its result"),
}
DEFAULT_WEIGHTS = {"rmse_steady": 1.0, "effort": 0.001, "overload": 0.002, "chatter": 0.01}
REPORTED = ("mae_steady_deg", "tau_peak", "status")


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One entry of ``tune.fields``: the field, its scale (None: the default, see
    :func:`diffctrl.tune.params.parametrise`) and optional bounds (None: unbounded)."""

    path: str
    scale: str | None = None
    low: float | None = None
    high: float | None = None


def _field_spec(entry) -> FieldSpec:
    if isinstance(entry, str):
        return FieldSpec(entry)
    if not isinstance(entry, dict) or not isinstance(entry.get("field"), str):
        raise ConfigError(f"tune.fields: each entry is a field name or {{field = ..., scale = ..., low = ..., "
                          f"high = ...}}, got {entry!r}")
    unknown = set(entry) - {"field", "scale", "low", "high"}
    if unknown:
        raise ConfigError(f"tune.fields: unknown key {sorted(unknown)[0]!r} in {entry!r} (known: field, scale, low, high)")
    path, scale = entry["field"], entry.get("scale")
    if scale is not None and scale not in SCALES:
        raise ConfigError(f"tune.fields: {path} scale must be \"log\" or \"linear\", got {scale!r}")
    bounds = {}
    for k in ("low", "high"):
        v = entry.get(k)
        if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v)):
            raise ConfigError(f"tune.fields: {path} {k} must be a finite number, got {v!r}")
        bounds[k] = None if v is None else float(v)
    if (bounds["low"] is None) != (bounds["high"] is None):
        raise ConfigError(f"tune.fields: {path} needs both low and high (or neither), got {entry!r}")
    if bounds["low"] is not None and not bounds["low"] < bounds["high"]:
        raise ConfigError(f"tune.fields: {path} low = {bounds['low']} must be below high = {bounds['high']}")
    return FieldSpec(path, scale, bounds["low"], bounds["high"])


_PY = {"str": str, "int": int, "float": float, "bool": bool}


def schema_fields(cls):
    """Class decorator: the frozen dataclass ``cls`` plus one keyword-only attribute per key of
    :data:`SCHEMA`, typed and defaulted by its Field (each ``[tune]`` key declared once, there)."""
    own = dict(cls.__dict__.get("__annotations__", {}))
    twice = sorted(set(own) & set(SCHEMA))
    if twice:
        raise TypeError(f"Settings: {', '.join(twice)} declared twice, in the class body and in SCHEMA")
    for key, f in SCHEMA.items():
        own[key] = _PY[f.kind]
        setattr(cls, key, dataclasses.field(default=f.default, kw_only=True, metadata={"field": f}))
    cls.__annotations__ = own
    return dataclasses.dataclass(frozen=True)(cls)


@schema_fields
class Settings:
    """The validated ``[tune]`` table: the keys of :data:`SCHEMA` (attributes with the Fields'
    defaults, declared there once) and the sub-tables fields, weights, run, vary, cmaes,
    population, lm, init and limits.  Build it with :func:`parse_settings`."""

    fields: tuple[FieldSpec, ...]
    weights: tuple[tuple[str, float], ...]
    run: tuple[tuple[str, Any], ...]  # overrides of [run] for the tuning rollouts
    vary: dict = dataclasses.field(compare=False, hash=False)  # raw scenario spec
    cmaes: tuple[tuple[str, Any], ...]  # [tune.cmaes], validated against CMAES_SCHEMA
    lm: tuple[tuple[str, Any], ...]  # [tune.lm], against LM_SCHEMA
    population: tuple[tuple[str, Any], ...]  # [tune.population], against POPULATION_SCHEMA
    # [tune.init]: (path, value) pairs, value a float or a tuple per joint: where the tuner starts
    # for those tuned fields instead of the config's value (checked by parametrise)
    init: tuple[tuple[str, Any], ...] = ()
    limits: tuple[tuple[str, float], ...] = ()  # [tune.limits]: metric -> ratio to its reference

    @property
    def paths(self) -> tuple[str, ...]:
        """The tuned fields' names, in the order of ``tune.fields``."""
        return tuple(f.path for f in self.fields)

    gains = paths  # the former name (``tune.gains``)

    def total_budget(self) -> int:
        """Training rollouts of the whole run: ``budget``, or ``steps`` x ``batch`` when 0."""
        return self.budget or self.steps * self.batch


def parse_settings(raw: dict | None) -> Settings:
    """Validate a raw ``[tune]`` table; one-line :class:`ConfigError` naming ``tune.<key>``."""
    raw = {} if raw is None else raw
    if "gains" in raw:
        raise ConfigError(f"tune.gains was renamed tune.fields (same meaning for a list of names), got "
                          f"tune.gains = {raw['gains']!r}")
    subs = ("fields", "weights", "run", "vary", "cmaes", "population", "lm", "init", "limits")
    sec = config_lib.validate_section("tune", raw, SCHEMA, None, allow_sub=subs)
    entries = sec.pop("fields", list(DEFAULT_GAINS))
    if not (isinstance(entries, list) and entries):
        raise ConfigError(f"tune.fields must be a non-empty list of field names or tables, got {entries!r}")
    fields = tuple(_field_spec(e) for e in entries)
    paths = [f.path for f in fields]
    if len(set(paths)) != len(paths):
        raise ConfigError(f"tune.fields lists a field twice, got {paths!r}")
    methods = {name: tuple(config_lib.validate_section(f"tune.{name}", sec.pop(name, {}), schema, None).items())
               for name, schema in (("cmaes", CMAES_SCHEMA), ("population", POPULATION_SCHEMA), ("lm", LM_SCHEMA))}
    if dict(methods["cmaes"])["popsize"] == 1:
        raise ConfigError("tune.cmaes.popsize = 1: CMA-ES needs at least 2 candidates per generation "
                          "(0: its default 4 + 3 ln(dim))")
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
    limits = _limits(sec.pop("limits", {}))
    run = sec.pop("run", {})
    if not isinstance(run, dict):
        raise ConfigError(f"tune.run must be a table of [run] keys, got {run!r}")
    for key in run:
        if key not in config_lib.RUN:
            raise ConfigError(f"unknown key tune.run.{key} (known: {', '.join(sorted(config_lib.RUN))})")
    run = config_lib.validate_section("tune.run", run, {k: config_lib.RUN[k] for k in run}, None)
    vary = sec.pop("vary", {})
    init = _init(sec.pop("init", {}), paths)
    if sec["eps_end"] > sec["eps_start"]:
        raise ConfigError(f"tune.eps_end = {sec['eps_end']} must be <= tune.eps_start = {sec['eps_start']}")
    if sec["lr_end"] > sec["lr"]:
        raise ConfigError(f"tune.lr_end = {sec['lr_end']} must be <= tune.lr = {sec['lr']}")
    if sec["method"] in ("lm", "cmaes_lm") and sec["aggregate"] != "mean":
        raise ConfigError(f"tune.aggregate = {sec['aggregate']!r}: tune.method = {sec['method']!r} minimises a sum of "
                          f"squares, which needs tune.aggregate = \"mean\"")
    if sec["schedule"] == "warmup_cosine" and sec["warmup"] >= sec["steps"]:
        raise ConfigError(f"tune.warmup = {sec['warmup']} must be below tune.steps = {sec['steps']}")
    return Settings(fields=fields, **methods, weights=tuple((k, float(v)) for k, v in weights.items()),
                    run=tuple(run.items()), vary=vary, init=init, limits=limits, **sec)


def _init(raw, paths: list[str]) -> tuple[tuple[str, Any], ...]:
    """``[tune.init]``: a table of tuned field = number or list of numbers (the start)."""
    if not isinstance(raw, dict):
        raise ConfigError(f"tune.init must be a table of tuned field = starting value, got {raw!r}")
    finite = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
    out = []
    for path, v in raw.items():
        if "." not in path and isinstance(v, dict):  # --set tune.init.controller.k1=...: unquoted
            raise ConfigError(config_lib.quoted_field_hint("tune.init", path, v))
        if path not in paths:
            raise ConfigError(f"tune.init.{path}: not a tuned field (tune.fields: {', '.join(paths)})")
        if finite(v):
            out.append((path, float(v)))
        elif isinstance(v, list) and v and all(finite(x) for x in v):
            out.append((path, tuple(float(x) for x in v)))
        else:
            raise ConfigError(f"tune.init.{path} must be a finite number or a list of finite numbers, got {v!r}")
    return tuple(out)


def _limits(raw) -> tuple[tuple[str, float], ...]:
    """``[tune.limits]``: metric = ratio (> 0) to its reference at the starting values (``tune.limit_ref``)."""
    if not isinstance(raw, dict):
        raise ConfigError(f"tune.limits must be a table of metric = ratio, got {raw!r}")
    for name, r in raw.items():
        if name not in LOSS_METRICS:
            raise ConfigError(f"tune.limits.{name}: unknown metric (known: {', '.join(LOSS_METRICS)})")
        if not isinstance(r, (int, float)) or isinstance(r, bool) or not math.isfinite(r) or r <= 0:
            raise ConfigError(f"tune.limits.{name} must be a ratio > 0 (to its value at the starting values), got {r!r}")
    return tuple((k, float(v)) for k, v in raw.items())

