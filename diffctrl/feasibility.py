"""What the actuator limits allow on the 2-DOF plant, whatever the controller: the torque that
follows the reference exactly (inverse dynamics along it), the torque range of the shipped
actuator chain, and a computed-torque oracle with the true model, disturbance and state.
``experiments/robust_floor.py`` measures with them the floor of a tune config's envelope
(docs/tuning.md); ``tests/test_robust_floor.py`` checks them on the paper case."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from diffctrl import metrics, timebase
from diffctrl.core import PlantInput
from diffctrl.disturbances import external_torque
from diffctrl.plants import two_link


def inverse_dynamics(p, q, qd, qdd, t):
    """tau with which the true plant of ``p`` (PlantParams) has acceleration qdd at (q, qd, t)."""
    M, Cqd, G = two_link.MODEL.terms(p.model, q, qd, qd)
    return (1.0 + p.delta) * (M @ qdd + Cqd + G) + p.viscous * qd - external_torque(p.disturbance, t)


def requirement(loop, params):
    """tau_req along the reference at every control step (n_steps, n) and the plant's residual
    |acceleration(tau_req) - x_d''| (a check that the inverse dynamics is the plant's)."""
    cfg = loop.config
    dtype = params.constraint.dtype

    def at(k):
        tm = timebase.at_step(k, cfg.dt, dtype)
        ref = loop.reference(params.reference, tm)
        tau = inverse_dynamics(params.plant, ref.xd, ref.xd_dot, ref.xd_ddot, tm)
        back = two_link.acceleration(params.plant, ref.xd, ref.xd_dot, tau, tm)
        return tau, jnp.max(jnp.abs(back - ref.xd_ddot))

    return jax.vmap(at)(jnp.arange(cfg.n_steps, dtype=jnp.int32))


def chain_range(loop, params, n_grid: int = 4001):
    """(lowest, highest) torque per joint the shipped chain applies over demands w in
    [-tau_max, tau_max] (its compensator clips w there): ``loop.actuator.step`` on a grid."""
    act = loop.actuator
    state = act.init(params.actuator)
    tau_max = params.actuator.tau_max
    s = jnp.linspace(-1.0, 1.0, n_grid, dtype=tau_max.dtype)
    applied = jax.vmap(lambda si: act.step(params.actuator, state, si * tau_max)[1].applied)(s)
    return applied.min(axis=0), applied.max(axis=0)


def oracle(loop, params, omega, lo, hi):
    """Steady MAE (deg, per joint) and finiteness of the computed-torque oracle (true model, true
    disturbance, true state), its torque clipped to [lo, hi] and applied through the actuator
    component with the true deadzone as the compensator's model."""
    cfg = loop.config
    dtype = params.constraint.dtype
    p = params.plant
    act_p = params.actuator._replace(deadzone_nominal=params.actuator.deadzone)
    omega = jnp.asarray(omega, dtype)
    kp, kd = omega * omega, 2.0 * omega
    lo, hi = jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)

    def step(carry, k):
        ps, acs, sum_e = carry
        tm = timebase.at_step(k, cfg.dt, dtype)
        ref = loop.reference(params.reference, tm)
        e, ed = ps.q - ref.xd, ps.qd - ref.xd_dot
        a = ref.xd_ddot - kd * ed - kp * e
        tau = jnp.clip(inverse_dynamics(p, ps.q, ps.qd, a, tm), lo, hi)
        acs, out = loop.actuator.step(act_p, acs, tau)
        ps, _ = loop.plant.step(p, ps, PlantInput(tau=out.applied, t=tm))
        sum_e = sum_e + jnp.where(k >= cfg.steady_step, jnp.abs(e), 0.0)
        return (ps, acs, sum_e), None

    init = (loop.plant.init(p), loop.actuator.init(act_p), jnp.zeros_like(p.q0))
    (ps, _, sum_e), _ = jax.lax.scan(step, init, jnp.arange(cfg.n_steps, dtype=jnp.int32))
    mae = sum_e / (cfg.n_steps - cfg.steady_step) * metrics.RAD2DEG
    finite = jnp.all(jnp.isfinite(mae)) & jnp.all(jnp.isfinite(ps.q))
    return mae, finite
