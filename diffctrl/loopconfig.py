"""How the loop is run, declared once: the fields of the loop-level sections ``[run]``, ``[noise]``
(position-measurement noise) and ``[task]`` (the output constraint the metrics judge), which
belong to no component, and :class:`LoopConfig`, the loop's static config built from them
(:func:`diffctrl.spec.config_class`: no second default, no hand mapping).  The config layer
re-exports the sections (:mod:`diffctrl.config.sections`); :mod:`diffctrl.core` re-exports
:class:`LoopConfig`.  Imports only :mod:`diffctrl.metrics` and :mod:`diffctrl.spec`.
"""
from __future__ import annotations

import dataclasses
import math

from diffctrl.metrics import TRACK_FAIL_DEG, TRACK_TOL_DEG
from diffctrl.spec import AUTO, Field, config_class

MAX_STEPS = 2 ** 31  # k0 + n_steps of one run stay below this: the step counter is int32
REFERENCE_TIMES = ("sample", "estimate")

RUN = {
    "horizon": Field("float", 20.0, gt=0, static=True, unit="s", doc="simulated time"),
    "dt": Field("float", 1e-4, gt=0, static=True, unit="s", doc="control period"),
    "substeps": Field("int", 1, gt=0, doc="plant integration steps per control period"),
    "sample_every": Field("int", 1, gt=0, doc="position sampled every N control steps"),
    # the timing model (diffctrl.core): when the torque computed from y_k acts, which x_d it regulates to
    "delay": Field("int", 0, ge=0, le=1, unit="control periods",
                   doc="from the measurement to its torque: 0 (acts over [t_k, t_k+1]) or 1 (one period of "
                       "computation delay: over [t_k+1, t_k+2])"),
    "reference_time": Field("str", "sample", choices=REFERENCE_TIMES,
                            doc="x_d the controller regulates against: at the sample's t_k, or at the time of the "
                                "observer's estimate (t_k+1 with observer.aligned = false)"),
    "steady_start": Field("float", 5.0, ge=0, static=True, unit="s", doc="start of the steady-state window"),
    "save_every": Field("int", 100, gt=0, doc="trajectory decimation for plots"),
    "dtype": Field("str", "float32", choices=("float32", "float64")),
    "seed": Field("int", 0, ge=0, lt=2 ** 32, doc="PRNG seed (noise, scenarios)"),
    "unroll": Field("int", 1, gt=0, doc="lax.scan unroll factor"),
    "checkpoint": Field("bool", False, doc="remat the time loop (jax.checkpoint): reverse-mode memory bounded"),
    "checkpoint_segment": Field("int", 0, ge=0, doc="remat segments of S steps (memory ∝ n/S + S); 0 or 1: every step"),
}
NOISE = {
    "enabled": Field("bool", False, doc="add Gaussian position-measurement noise (compiled into the loop)"),
    "position_std": Field("float", 0.0, ge=0, unit="rad", doc="its standard deviation (needs enabled = true)"),
}
TASK = {
    "constraint": Field("vec", [], gt=0, unit="rad", doc="output bound |q_i| < constraint_i"),
    "follow_k_a": Field("bool", AUTO, doc="the bound is the controller's k_a (default: when constraint is unset)"),
    "track_fail_deg": Field("float", TRACK_FAIL_DEG, gt=0, static=True, unit="deg",
                            doc="status 'tracking lost' when some |e_i| exceeds this in the steady window"),
    "track_tol_deg": Field("float", TRACK_TOL_DEG, gt=0, static=True, unit="deg",
                           doc="status 'not tracking' when a joint's mean |e_i| over the steady window exceeds this"),
}


# ``LoopConfig`` carries these fields; the others shape the build, not the loop: horizon -> n_steps,
# substeps -> the plant, reference_time -> reference_lead, dtype -> the params, seed -> the key.
BUILD_ONLY = ("horizon", "substeps", "reference_time", "dtype", "seed")
LOOP_FIELDS = {**{k: f for k, f in RUN.items() if k not in BUILD_ONLY}, "noise": NOISE["enabled"],
               "track_fail_deg": TASK["track_fail_deg"], "track_tol_deg": TASK["track_tol_deg"]}


@config_class(LOOP_FIELDS)
class LoopConfig:
    """How the loop is run (static): control period, horizon, rates, what is recorded.

    Keyword arguments only.  ``dt``, ``sample_every``, ``steady_start``, ``save_every``, ``noise``,
    ``unroll``, ``checkpoint``, ``checkpoint_segment``, ``delay``, ``track_fail_deg`` and
    ``track_tol_deg`` are the fields of ``[run]``, ``noise.enabled`` and ``[task]`` above (defaults,
    bounds and meaning there, once: a loop wired by hand records every ``run.save_every`` = 100th
    step unless it says ``save_every=1``); ``build_loop`` fills them with ``LoopConfig.from_section``.
    checkpoint = true (metrics mode): checkpoint_segment 0 or 1 remats every step (memory ∝
    n_steps); S > 1 segments of S steps (one carry per segment plus one segment's residuals:
    ∝ n_steps/S + S, least at √n_steps).
    """

    _: dataclasses.KW_ONLY
    n_joints: int
    n_steps: int  # horizon / dt
    k0: int = 0  # first step: the run covers [k0 dt, (k0 + n_steps) dt) from the initial state
    reference_lead: int = 0  # timing model (core): the step offset of the controller's reference x_d(t_{k+lead})

    def __post_init__(self):
        if not (0 < self.n_steps and 0 <= self.k0 < MAX_STEPS - self.n_steps - 1):
            raise ValueError(f"n_steps={self.n_steps}, k0={self.k0}: need n_steps > 0 and 0 <= k0 < 2^31 - n_steps - 1 "
                             f"(the step counter is int32)")
        if self.reference_lead not in (0, 1):
            raise ValueError(f"reference_lead={self.reference_lead!r}: 0 or 1 control steps")
        if self.n_steps % self.save_every:
            raise ValueError(f"n_steps={self.n_steps} is not a multiple of save_every={self.save_every}")

    @property
    def steady_step(self) -> int:
        """First step of the steady window: the smallest k >= 0 with k dt >= steady_start - 1e-9 dt; n_steps if none."""
        return min(self.n_steps, max(0, math.ceil(self.steady_start / self.dt - 1e-9)))
