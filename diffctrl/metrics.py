"""Per-rollout metrics, accumulated inside the scan so metrics-only runs keep no trajectory.

All sums are per joint, shape (n,).  :func:`finalize` turns them into the reported metrics:

* ``mae_deg``, ``rmse_deg``: mean absolute / root-mean-square tracking error over the whole run;
* ``mae_steady_deg``, ``rmse_steady_deg``: the same over the window t >= ``steady_start``;
  ``max_err_steady_deg``: the largest |e_i| over that window;
* ``max_abs_q`` and ``constraint_ratio`` (max |q_i| / bound_i), ``constraint_violated``;
* ``tau_peak``, ``tau_rms`` (applied torque), ``sat_frac`` (fraction of steps at the limit);
  ``tau_cmd_peak_steady``: the largest commanded |tau_cmd_i| over the steady window (the
  controller's demand once the start-up transient is over: a gain set that wins by a stiffer,
  noisier command shows here, where the saturated start hides it from ``tau_peak``);
* ``qd_err_rms``, ``qdd_err_rms``, ``d_err_rms`` (observer errors, steady window);
* loss ingredients for tuning: ``mse_steady`` (rad^2), ``effort`` (mean tau_cmd^2),
  ``chatter`` (mean (Delta tau_cmd)^2), ``chatter_steady`` (the same over the steady window),
  ``overload`` (mean squared excess of the demanded torque over the actuator limit),
  ``breach`` (mean squared excess of |q| over the bound);
* ``status`` (:data:`STATUS_NAMES`), the first that applies of: 1 non-finite, 2 barrier
  breached, 4 empty steady window (no step with t >= ``steady_start``: the steady metrics are
  NaN, never 0; config validation refuses such a window), 3 tracking lost (some joint's error
  |e_i| exceeds ``track_fail_deg`` inside the steady window), 5 not tracking (some joint's
  mean |e_i| over the steady window, ``mae_steady_deg``, exceeds ``track_tol_deg``), else 0 ok.
  Every status but ok is a failure.
* ``first_nonfinite_step`` / ``first_nonfinite_t``: the first step (and its time t = k dt from the
  run's start) at which q or tau_cmd went non-finite: where a diverged rollout diverged (-1 / NaN
  when it never did; one int32 in the carry).

Tracking lost: an arm that spins or falls away from the reference with |q| still inside a loose
barrier (the default k_a = 100 rad) is not a result to average.  The threshold
(``task.track_fail_deg``, default :data:`TRACK_FAIL_DEG` = 720°, two turns) is a bound on the
largest |e_i| in the steady window, set above every loop that recovers: the short test windows
that open inside the start-up transient reach 393° (computed torque, joint 2, t in [0.1, 0.5] s
of the 0.5 s compare test) and the paper case is within 0.03° after 5 s, while a joint that
spins passes two turns within a few seconds (tau_max = 3 N·m: 1415° over [2, 4] s).  A
steady-MAE criterion was rejected: any threshold low enough to be useful (1–10°) flags short
runs whose window still holds the start-up transient.  For long windows a lower threshold
(e.g. 90°) also catches an arm that slips by less than two turns.

Not tracking (issue 25): a loop that stays finite inside its barrier but does not follow the
reference (a fallen arm, an observer that never converges) was "ok".  ``task.track_tol_deg``
(default :data:`TRACK_TOL_DEG` = 1°) bounds each joint's *mean* |e_i| over the steady window:
200x the paper case's 0.0053 / 0.0044° (20 s, t >= 5 s) and 4x the tune tests' 0.23° (0.3 s runs
started on the reference), while a loop that does not track is off by tens to thousands of
degrees (tau_max = 3 N·m: 72 / 421°; observer.lipschitz = 1e-9 or tau_max = 1e-30: 300-40000°,
measured 2026-12-21).  A window that opens inside the start-up transient is not steady, and says
so: the 0.2 s runs with t >= 0.1 s of the tests have 85 / 18° (status not tracking); such a run
that is meant as a smoke test raises the threshold (``task.track_tol_deg = 360``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

STATUS_OK, STATUS_NONFINITE, STATUS_BREACHED, STATUS_TRACKING_LOST, STATUS_NO_WINDOW = 0, 1, 2, 3, 4
STATUS_NOT_TRACKING = 5  # added last: the codes before it keep their meaning
STATUS_NAMES = {STATUS_OK: "ok", STATUS_NONFINITE: "non-finite", STATUS_BREACHED: "barrier breached",
                STATUS_TRACKING_LOST: "tracking lost", STATUS_NO_WINDOW: "empty steady window",
                STATUS_NOT_TRACKING: "not tracking"}
N_STATUS = len(STATUS_NAMES)  # codes are 0 .. N_STATUS - 1 (np.bincount(status, minlength=N_STATUS))
TRACK_FAIL_DEG = 720.0  # default tracking-failure threshold on max |e_i| over the steady window (see above)
TRACK_TOL_DEG = 1.0  # default "not tracking" threshold on the steady mean |e_i| of any joint (see above)
RAD2DEG = 180.0 / 3.141592653589793
# The unit of every metric key (docs/metrics.md, the table a test holds these to): for titles.
UNITS = {"mae_deg": "deg", "rmse_deg": "deg", "mae_steady_deg": "deg", "rmse_steady_deg": "deg",
         "mse": "rad²", "mse_steady": "rad²", "max_abs_q": "rad", "constraint": "rad", "constraint_ratio": "1",
         "constraint_violated": "bool", "breach": "rad²", "tau_peak": "N·m", "tau_rms": "N·m",
         "tau_cmd_peak_steady": "N·m", "effort": "(N·m)²", "chatter": "(N·m)²", "chatter_steady": "(N·m)²", "sat_frac": "1",
         "overload": "(N·m)²", "qd_err_rms": "rad/s", "qdd_err_rms": "rad/s²", "d_err_rms": "rad/s²",
         "status": "code"}


def label(key: str) -> str:
    """``key`` with its unit for a title or axis, e.g. ``"mse_steady (rad²)"``; a per-joint
    ``key[j]`` (j counted from 1, as the sweep summary stores it) becomes ``"key, joint j (unit)"``."""
    base, _, idx = key.partition("[")
    unit = UNITS.get(base)
    name = f"{base}, joint {int(idx.rstrip(']'))}" if idx.rstrip("]").isdigit() else key
    return name if unit in (None, "1", "bool", "code") else f"{name} ({unit})"


class Accumulator(NamedTuple):
    sum_abs_e: jax.Array
    sum_sq_e: jax.Array
    sum_abs_e_ss: jax.Array
    sum_sq_e_ss: jax.Array
    n_ss: jax.Array
    max_abs_q: jax.Array
    max_ratio: jax.Array
    sum_breach: jax.Array
    tau_peak: jax.Array
    sum_sq_tau: jax.Array
    sum_sq_cmd: jax.Array
    sum_sq_dtau: jax.Array
    sum_sat: jax.Array
    sum_sq_excess: jax.Array
    sum_sq_qd_err: jax.Array
    sum_sq_qdd_err: jax.Array
    sum_sq_d_err: jax.Array
    finite: jax.Array
    sum_sq_dtau_ss: jax.Array
    max_abs_e_ss: jax.Array  # max |e| over the steady window (tracking-lost status)
    first_bad: jax.Array  # int32: first step k (counted from the run's start) whose q or tau_cmd is non-finite; -1 none
    max_abs_cmd_ss: jax.Array  # max |tau_cmd| over the steady window


def init(n: int, dtype) -> Accumulator:
    z = jnp.zeros((n,), dtype)
    return Accumulator(z, z, z, z, jnp.zeros((), dtype), z, z, z, z, z, z, z, z, z, z, z, z,
                       jnp.ones((), bool), z, z, jnp.full((), -1, jnp.int32), z)


def update(acc: Accumulator, *, steady, e, q, constraint, qd_err, qdd_err, d_err,
           tau_cmd, tau_prev, tau_applied, saturated, excess, first, k=None) -> Accumulator:
    """Add one control step; ``steady`` (bool) says whether it lies in the steady window;
    ``k`` (int) is the step index, recorded in ``first_bad`` at the first non-finite step."""
    ss = jnp.asarray(steady).astype(e.dtype)
    ratio = jnp.abs(q) / constraint
    dtau = jnp.where(first, 0.0, tau_cmd - tau_prev)
    step_finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(tau_cmd))
    finite = acc.finite & step_finite
    first_bad = acc.first_bad if k is None else jnp.where(
        (acc.first_bad < 0) & ~step_finite, jnp.asarray(k, jnp.int32), acc.first_bad)
    return Accumulator(
        sum_abs_e=acc.sum_abs_e + jnp.abs(e),
        sum_sq_e=acc.sum_sq_e + e * e,
        sum_abs_e_ss=acc.sum_abs_e_ss + ss * jnp.abs(e),
        sum_sq_e_ss=acc.sum_sq_e_ss + ss * e * e,
        n_ss=acc.n_ss + ss,
        max_abs_q=jnp.maximum(acc.max_abs_q, jnp.abs(q)),
        max_ratio=jnp.maximum(acc.max_ratio, ratio),
        sum_breach=acc.sum_breach + jnp.square(jax.nn.relu(jnp.abs(q) - constraint)),
        tau_peak=jnp.maximum(acc.tau_peak, jnp.abs(tau_applied)),
        sum_sq_tau=acc.sum_sq_tau + tau_applied * tau_applied,
        sum_sq_cmd=acc.sum_sq_cmd + tau_cmd * tau_cmd,
        sum_sq_dtau=acc.sum_sq_dtau + dtau * dtau,
        sum_sat=acc.sum_sat + saturated,
        sum_sq_excess=acc.sum_sq_excess + excess * excess,
        sum_sq_qd_err=acc.sum_sq_qd_err + ss * qd_err * qd_err,
        sum_sq_qdd_err=acc.sum_sq_qdd_err + ss * qdd_err * qdd_err,
        sum_sq_d_err=acc.sum_sq_d_err + ss * d_err * d_err,
        finite=finite,
        sum_sq_dtau_ss=acc.sum_sq_dtau_ss + ss * dtau * dtau,
        max_abs_e_ss=jnp.maximum(acc.max_abs_e_ss, ss * jnp.abs(e)),
        first_bad=first_bad,
        max_abs_cmd_ss=jnp.maximum(acc.max_abs_cmd_ss, ss * jnp.abs(tau_cmd)),
    )


def finalize(acc: Accumulator, *, n_steps: int, dt: float, steady_start: float, constraint,
             track_fail_deg: float = TRACK_FAIL_DEG, track_tol_deg: float = TRACK_TOL_DEG) -> dict:
    """Turn the sums into metrics (a dict of arrays; per joint where it makes sense).

    An empty steady window gives NaN steady metrics and status "empty steady window"."""
    n = jnp.asarray(n_steps, acc.sum_abs_e.dtype)
    empty = acc.n_ss <= 0
    n_ss = jnp.where(empty, jnp.nan, acc.n_ss)
    violated = jnp.any(acc.max_ratio >= 1.0)
    finite = acc.finite & jnp.all(jnp.isfinite(acc.sum_sq_e))
    mae_steady = acc.sum_abs_e_ss / n_ss * RAD2DEG
    max_err_steady = acc.max_abs_e_ss * RAD2DEG
    lost = jnp.max(max_err_steady) > track_fail_deg
    loose = jnp.max(mae_steady) > track_tol_deg
    status = jnp.where(~finite, STATUS_NONFINITE, jnp.where(
        violated, STATUS_BREACHED, jnp.where(empty, STATUS_NO_WINDOW, jnp.where(
            lost, STATUS_TRACKING_LOST, jnp.where(loose, STATUS_NOT_TRACKING, STATUS_OK)))))
    return {
        "mae_deg": acc.sum_abs_e / n * RAD2DEG,
        "rmse_deg": jnp.sqrt(acc.sum_sq_e / n) * RAD2DEG,
        "mae_steady_deg": mae_steady,
        "max_err_steady_deg": jnp.where(empty, jnp.nan, max_err_steady),
        "rmse_steady_deg": jnp.sqrt(acc.sum_sq_e_ss / n_ss) * RAD2DEG,
        "mse": jnp.mean(acc.sum_sq_e / n),
        "mse_steady": jnp.mean(acc.sum_sq_e_ss / n_ss),
        "max_abs_q": acc.max_abs_q,
        "constraint": jnp.asarray(constraint, acc.max_abs_q.dtype),
        "constraint_ratio": acc.max_ratio,
        "constraint_violated": violated,
        "breach": jnp.mean(acc.sum_breach / n),
        "tau_peak": acc.tau_peak,
        "tau_rms": jnp.sqrt(acc.sum_sq_tau / n),
        "tau_cmd_peak_steady": jnp.where(empty, jnp.nan, acc.max_abs_cmd_ss),
        "effort": jnp.mean(acc.sum_sq_cmd / n),
        "chatter": jnp.mean(acc.sum_sq_dtau / n),
        "chatter_steady": jnp.mean(acc.sum_sq_dtau_ss / n_ss),
        "sat_frac": acc.sum_sat / n,
        "overload": jnp.mean(acc.sum_sq_excess / n),
        "qd_err_rms": jnp.sqrt(acc.sum_sq_qd_err / n_ss),
        "qdd_err_rms": jnp.sqrt(acc.sum_sq_qdd_err / n_ss),
        "d_err_rms": jnp.sqrt(acc.sum_sq_d_err / n_ss),
        "status": status.astype(jnp.int32),
        # divergence onset: first step whose q or tau_cmd is non-finite (-1: none) and its time
        # from the run's start, t = k dt (NaN: none)
        "first_nonfinite_step": acc.first_bad,
        "first_nonfinite_t": jnp.where(acc.first_bad >= 0, acc.first_bad.astype(acc.sum_abs_e.dtype) * dt, jnp.nan),
    }


def status_counts(status) -> dict:
    """{status name: count} over an array of status codes, every status listed (0 included)."""
    import numpy as np

    counts = np.bincount(np.asarray(status, np.int64).ravel(), minlength=N_STATUS)
    return {STATUS_NAMES[s]: int(counts[s]) for s in range(N_STATUS)}


def failure_rate(count: int, n: int, level: float = 0.95) -> dict:
    """A failure count as a rate with its exact (Clopper-Pearson) two-sided interval.

    ``count`` of ``n`` rollouts failed: rate = count / n, and [low, high] the interval that holds
    the true rate with probability >= ``level`` whatever it is (the beta quantiles of the
    binomial; low = 0 when count = 0, high = 1 when count = n).  E.g. 0 of 1024: rate <= 0.36 %;
    5 of 20: [0.0866, 0.4910].  Returns {count, n, rate, low, high, level} (rate, low, high None
    for n = 0)."""
    from scipy.stats import beta

    count, n = int(count), int(n)
    if not 0 <= count <= n or not 0 < level < 1:
        raise ValueError(f"failure_rate: need 0 <= count <= n and 0 < level < 1, got {count}, {n}, {level}")
    if n == 0:
        return {"count": 0, "n": 0, "rate": None, "low": None, "high": None, "level": level}
    a = (1.0 - level) / 2
    low = 0.0 if count == 0 else float(beta.ppf(a, count, n - count + 1))
    high = 1.0 if count == n else float(beta.ppf(1.0 - a, count + 1, n - count))
    return {"count": count, "n": n, "rate": count / n, "low": low, "high": high, "level": level}


def rate_text(r: dict) -> str:
    """One line for a :func:`failure_rate`: "0 of 1024: rate <= 0.36 % at 95 %", "5 of 20: 25 %
    (8.66-49.1 % at 95 %)"."""
    if not r["n"]:
        return "0 of 0"
    pct = lambda x: f"{100 * x:.3g} %"
    lv = f"{100 * r['level']:g} %"
    if r["count"] == 0:
        return f"0 of {r['n']}: rate <= {pct(r['high'])} at {lv}"
    return f"{r['count']} of {r['n']}: {pct(r['rate'])} ({100 * r['low']:.3g}-{pct(r['high'])} at {lv})"
