"""The ``[tune]`` table: its schema, the loss ingredients, the optimiser choices, and
:func:`parse_settings` (one-line :class:`ConfigError` naming ``tune.<key>``)."""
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
LOSS_METRICS = ("rmse_steady", "mse_steady", "mse", "effort", "overload", "chatter", "chatter_steady",
                "breach", "tau_cmd_peak_steady")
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
    "aggregate": Field("str", "mean", choices=AGGREGATES,
                       doc="batch loss: mean over ok rollouts + fail_penalty x failed fraction, or the CVaR "
                           "(mean of the worst cvar_alpha fraction, a failed rollout counted at fail_penalty)"),
    "cvar_alpha": Field("float", 0.25, gt=0.0, le=1.0, doc="aggregate = cvar: the tail fraction averaged"),
    "rollout_clip": Field("float", 0.0, nonneg=True,
                          doc="clip each rollout's gradient to this global norm before the batch sum (0: none)"),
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
    aggregate: str = "mean"
    cvar_alpha: float = 0.25
    rollout_clip: float = 0.0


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

