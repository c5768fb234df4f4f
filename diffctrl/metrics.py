"""Per-rollout metrics, accumulated inside the scan so metrics-only runs keep no trajectory.

All sums are per joint, shape (n,).  :func:`finalize` turns them into the reported metrics:

* ``mae_deg``, ``rmse_deg``: mean absolute / root-mean-square tracking error over the whole run;
* ``mae_steady_deg``, ``rmse_steady_deg``: the same over the window t >= ``steady_start``;
* ``max_abs_q`` and ``constraint_ratio`` (max |q_i| / bound_i), ``constraint_violated``;
* ``tau_peak``, ``tau_rms`` (applied torque), ``sat_frac`` (fraction of steps at the limit);
* ``qd_err_rms``, ``qdd_err_rms``, ``d_err_rms`` (observer errors, steady window);
* loss ingredients for tuning: ``mse_steady`` (rad^2), ``effort`` (mean tau_cmd^2),
  ``chatter`` (mean (Delta tau_cmd)^2), ``chatter_steady`` (the same over the steady window),
  ``overload`` (mean squared excess of the demanded torque over the actuator limit),
  ``breach`` (mean squared excess of |q| over the bound);
* ``status``: 0 ok, 1 non-finite, 2 barrier breached (non-finite wins).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

STATUS_OK, STATUS_NONFINITE, STATUS_BREACHED = 0, 1, 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_NONFINITE: "non-finite", STATUS_BREACHED: "barrier breached"}
RAD2DEG = 180.0 / 3.141592653589793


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


def init(n: int, dtype) -> Accumulator:
    z = jnp.zeros((n,), dtype)
    return Accumulator(z, z, z, z, jnp.zeros((), dtype), z, z, z, z, z, z, z, z, z, z, z, z,
                       jnp.ones((), bool), z)


def update(acc: Accumulator, *, t, steady_start, e, q, constraint, qd_err, qdd_err, d_err,
           tau_cmd, tau_prev, tau_applied, saturated, excess, first) -> Accumulator:
    ss = (t >= steady_start).astype(e.dtype)
    ratio = jnp.abs(q) / constraint
    dtau = jnp.where(first, 0.0, tau_cmd - tau_prev)
    finite = acc.finite & jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(tau_cmd))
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
    )


def finalize(acc: Accumulator, *, n_steps: int, dt: float, steady_start: float, constraint) -> dict:
    """Turn the sums into metrics (a dict of arrays; per joint where it makes sense)."""
    n = jnp.asarray(n_steps, acc.sum_abs_e.dtype)
    n_ss = jnp.maximum(acc.n_ss, 1.0)
    violated = jnp.any(acc.max_ratio >= 1.0)
    finite = acc.finite & jnp.all(jnp.isfinite(acc.sum_sq_e))
    status = jnp.where(~finite, STATUS_NONFINITE, jnp.where(violated, STATUS_BREACHED, STATUS_OK))
    return {
        "mae_deg": acc.sum_abs_e / n * RAD2DEG,
        "rmse_deg": jnp.sqrt(acc.sum_sq_e / n) * RAD2DEG,
        "mae_steady_deg": acc.sum_abs_e_ss / n_ss * RAD2DEG,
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
        "effort": jnp.mean(acc.sum_sq_cmd / n),
        "chatter": jnp.mean(acc.sum_sq_dtau / n),
        "chatter_steady": jnp.mean(acc.sum_sq_dtau_ss / n_ss),
        "sat_frac": acc.sum_sat / n,
        "overload": jnp.mean(acc.sum_sq_excess / n),
        "qd_err_rms": jnp.sqrt(acc.sum_sq_qd_err / n_ss),
        "qdd_err_rms": jnp.sqrt(acc.sum_sq_qdd_err / n_ss),
        "d_err_rms": jnp.sqrt(acc.sum_sq_d_err / n_ss),
        "status": status.astype(jnp.int32),
    }
