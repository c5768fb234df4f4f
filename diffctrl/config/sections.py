"""The loop-level sections, which belong to no component: ``[run]`` (how the loop is run:
:class:`diffctrl.core.LoopConfig`), ``[noise]`` (position-measurement noise) and ``[task]``
(the output constraint the metrics judge)."""
from __future__ import annotations

from diffctrl.metrics import TRACK_FAIL_DEG, TRACK_TOL_DEG
from diffctrl.spec import AUTO, Field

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
