"""Actuator chain: controller-side deadzone compensation, then the drive's deadzone (Eq. (8)),
hysteresis (Eq. (9)) and output saturation (Eq. (7)).

The controller asks for a torque w.  If compensation is on, the command is u = D̂⁻¹(w), the
inverse of the *nominal* deadzone model; otherwise u = w.  The drive then applies
    applied = sat(H(D(u)))
with the *true* deadzone D, an optional hysteresis H and the saturation |τ_i| ≤ τ_max,i; each
stage can be switched off.  The observer is told the torque the controller believes was applied,
clip(w, ±τ_max).

Deadzone forms (Eq. (8): U(u) = D_r(u) for u ≥ b_r, 0 for b_l < u < b_r, D_l(u) for u ≤ b_l):

* ``"paper"``: Eq. (50), D_r(u) = 2 (u − b_r)(sin u + 1), D_l(u) = (u − b_l)³.  D_r is not
  monotone (zero again at u = 3π/2 + 2πk); its compensation takes the *smallest* root of
  D_r(u) = w, which lies on a rising branch (found on a table of the running maximum of D_r
  and refined by Newton steps).  D_l is inverted exactly, u = b_l + cbrt(w).
* ``"linear"``: the standard slope form, D_r(u) = m_r (u − b_r), D_l(u) = m_l (u − b_l).
* ``"none"``.

Hysteresis (Eq. (9), a Duhem / backlash-like model, Su et al. 2000):
    dφ = a |dv| (c v − φ) + b dv,
discretised per control step on the increment Δv in the unconditionally stable form
    φ⁺ = (φ + a |Δv| c v⁺ + b Δv) / (1 + a |Δv|).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.core import ActuatorOutput, Component

DEADZONE_FORMS = ("none", "paper", "linear")


class DeadzoneParams(NamedTuple):
    b_r: jax.Array  # (n,) right breakpoint
    b_l: jax.Array  # (n,) left breakpoint
    m_r: jax.Array  # (n,) right slope (linear form)
    m_l: jax.Array  # (n,) left slope (linear form)


class HysteresisParams(NamedTuple):
    a: jax.Array  # (n,) rate of approach to the anhysteretic curve
    c: jax.Array  # (n,) slope of the anhysteretic curve
    b: jax.Array  # (n,) instantaneous slope


class ActuatorParams(NamedTuple):
    deadzone: DeadzoneParams  # the drive's true deadzone
    deadzone_nominal: DeadzoneParams  # the controller's model of it (for compensation)
    hysteresis: HysteresisParams
    tau_max: jax.Array  # (n,) output saturation limit, N·m


class ActuatorState(NamedTuple):
    phi: jax.Array  # (n,) hysteresis output
    v_prev: jax.Array  # (n,) hysteresis input at the previous step


@dataclasses.dataclass(frozen=True)
class ActuatorConfig:
    deadzone: str = "paper"  # "none" | "paper" | "linear"
    compensate: bool = True  # controller-side inverse of the nominal deadzone
    hysteresis: bool = False
    saturation: bool = True
    inverse_span: float = 30.0  # paper form: the inverse table covers u in [b_r, b_r + span]
    inverse_table: int = 256  # paper form: table size for the smallest-root search
    newton_steps: int = 3

    def __post_init__(self):
        if self.deadzone not in DEADZONE_FORMS:
            raise ValueError(f"actuator.deadzone must be one of {DEADZONE_FORMS}, got {self.deadzone!r}")


# ----------------------------------------------------------------------------------------------
# Deadzone, Eq. (8)/(50).


def deadzone(form: str, p: DeadzoneParams, u):
    """U(u) of Eq. (8) with D_r, D_l of the given form."""
    if form == "none":
        return u
    if form == "paper":
        right = 2.0 * (u - p.b_r) * (jnp.sin(u) + 1.0)
        left = (u - p.b_l) ** 3
    else:
        right = p.m_r * (u - p.b_r)
        left = p.m_l * (u - p.b_l)
    return jnp.where(u >= p.b_r, right, jnp.where(u <= p.b_l, left, jnp.zeros_like(u)))


def _cbrt_neg(w):
    """cbrt(w) for w < 0, with a finite gradient where w = 0 (double-where)."""
    safe = jnp.where(w < 0, w, -1.0)
    return jnp.where(w < 0, -jnp.abs(safe) ** (1.0 / 3.0), 0.0)


def _paper_right_inverse(cfg: ActuatorConfig, b_r, w):
    """Smallest u >= b_r with 2 (u - b_r)(sin u + 1) = w, for w > 0 (one joint, scalars)."""
    D = lambda u: 2.0 * (u - b_r) * (jnp.sin(u) + 1.0)
    dD = lambda u: 2.0 * (jnp.sin(u) + 1.0) + 2.0 * (u - b_r) * jnp.cos(u)
    grid = b_r + jnp.linspace(0.0, cfg.inverse_span, cfg.inverse_table, dtype=w.dtype)
    run_max = jax.lax.cummax(D(grid))
    j = jnp.clip(jnp.searchsorted(run_max, w, side="left"), 1, cfg.inverse_table - 1)
    lo, hi = grid[j - 1], grid[j]
    d_lo, d_hi = D(lo), D(hi)
    # D(lo) < w <= D(hi) on a rising stretch: secant start, then bracketed Newton.
    u = lo + (hi - lo) * jnp.clip((w - d_lo) / jnp.maximum(d_hi - d_lo, 1e-12), 0.0, 1.0)
    for _ in range(cfg.newton_steps):
        u = jnp.clip(u - (D(u) - w) / jnp.maximum(dD(u), 1e-6), lo, hi)
    return u


def deadzone_inverse(cfg: ActuatorConfig, p: DeadzoneParams, w):
    """Command u with U(u) = w (the smallest-magnitude root); u = 0 for w = 0."""
    if cfg.deadzone == "none":
        return w
    pos, neg = w > 0, w < 0
    if cfg.deadzone == "paper":
        w_pos = jnp.where(pos, w, 1.0)
        right = jax.vmap(lambda b, x: _paper_right_inverse(cfg, b, x))(p.b_r, w_pos)
        left = p.b_l + _cbrt_neg(w)
    else:
        right = p.b_r + w / p.m_r
        left = p.b_l + w / p.m_l
    return jnp.where(pos, right, jnp.where(neg, left, jnp.zeros_like(w)))


# ----------------------------------------------------------------------------------------------
# The chain.


def make_actuator(cfg: ActuatorConfig) -> Component:
    """Actuator component: step(params, state, w) -> (state, ActuatorOutput)."""

    def init(params: ActuatorParams) -> ActuatorState:
        z = jnp.zeros_like(params.tau_max)
        return ActuatorState(phi=z, v_prev=z)

    def step(params: ActuatorParams, state: ActuatorState, w):
        tau_max = params.tau_max
        w_model = jnp.clip(w, -tau_max, tau_max) if cfg.saturation else w
        if cfg.compensate and cfg.deadzone != "none":
            u = deadzone_inverse(cfg, params.deadzone_nominal, w_model)
        else:
            u = w
        v = deadzone(cfg.deadzone, params.deadzone, u)
        if cfg.hysteresis:
            h = params.hysteresis
            dv = v - state.v_prev
            adv = h.a * jnp.abs(dv)
            phi = (state.phi + adv * h.c * v + h.b * dv) / (1.0 + adv)
            state = ActuatorState(phi=phi, v_prev=v)
            v = phi
        if cfg.saturation:
            applied = jnp.clip(v, -tau_max, tau_max)
            excess = jax.nn.relu(jnp.abs(w) - tau_max)
            saturated = (jnp.abs(v) >= tau_max).astype(v.dtype)
        else:
            applied, excess, saturated = v, jnp.zeros_like(v), jnp.zeros_like(v)
        return state, ActuatorOutput(u=u, applied=applied, model=w_model, saturated=saturated,
                                     excess=excess)

    return Component(init, step)
