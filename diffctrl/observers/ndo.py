"""Nonlinear disturbance observer, Eq. (14)–(19)/(53), Chen-type, internal model of order r = 2.

The lumped disturbance at acceleration level, d_a = q̈ − f with f = M0⁻¹(τ − C0 q̇ − G0), is
modelled as W = [d_a; ḋ_a] with Ẇ = S W + E d_a^(2), d_a = L W (Eq. (14)–(16)),
S = [[0, I], [0, 0]], E = [0; I], L = [I 0].  With p(x2) = [c1 x2; c2 x2] (Eq. (53):
c1 = 40, c2 = 400) and O2 = Ŵ − p(x2) (Eq. (17)), Eq. (19) reads

    Ȯ2 = (S − l L) O2 + S p − l (f + L p) = S Ŵ − l (f + L Ŵ),   l = ∂p/∂x2 = [c1 I; c2 I],
    Ŵ = O2 + p(x2),   d̂ = L Ŵ.

The error W − Ŵ obeys ė = (S − l L) e + E d_a^(2): per joint s² + c1 s + c2, a double pole at
−20 for the paper's gains.  Fed the state observer's velocity estimate (the hybrid coupling).

Discretization over a step h with x2 and f held (zero-order hold), O2 = (oa, ob):
Ȯ2 = A O2 + u with A = [[−c1, 1], [−c2, 0]] and u = (c2 x2 − c1 f − c1² x2, −c2 (f + c1 x2)).

* ``"euler"`` (:func:`step`): O2 += h (A O2 + u), stable only while h c1 ≲ 2 (the paper's record);
* ``"implicit"`` (:func:`step_implicit`): backward Euler, O2⁺ = (I − hA)⁻¹ (O2 + h u),
  det(I − hA) = 1 + h c1 + h² c2 > 0: stable for any c1, c2 > 0 at any h;
* ``"exact"`` (:func:`step_exact`): the exact solution for f held and x2 varying linearly
  over the step (first-order hold, when the end value is known — the implicit hybrid observer
  knows it — else held: O2⁺ = O2* + e^{Ah} (O2 − O2*), O2* = −A⁻¹ u), with the closed-form 2×2 exponential e^{Ah} = e^{μh}[C I + S (A − μI)],
  μ = −c1/2, ω² = c1²/4 − c2, C = cosh(ωh), S = sinh(ωh)/ω (cos/sin for ω² < 0, a series
  near ω² = 0 — the paper's double pole c1² = 4 c2).  Exact for held inputs, stable for any
  c1, c2 > 0 at any h, smooth in c1, c2 (gradients through the series branch are finite).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

DISCRETIZATIONS = ("euler", "implicit", "exact")


class NDOParams(NamedTuple):
    c1: jax.Array  # (n,)
    c2: jax.Array  # (n,)


class NDOState(NamedTuple):
    oa: jax.Array  # (n,) first block of O2 (d̂ = oa + c1 x2)
    ob: jax.Array  # (n,) second block of O2


def init(params: NDOParams, x2) -> NDOState:
    """Start with Ŵ = 0 (the paper's initial disturbance guess d = 0)."""
    return NDOState(oa=-params.c1 * x2, ob=-params.c2 * x2)


def estimate(params: NDOParams, state: NDOState, x2):
    """d̂ = L Ŵ = oa + c1 x2."""
    return state.oa + params.c1 * x2


def step(dt: float, params: NDOParams, state: NDOState, x2, f, x2_next=None) -> NDOState:
    """One explicit-Euler step of Eq. (19) from time t_k: x2 and f must both be at t_k (mixing
    time levels here would leak f into d̂ at O(dt c1²)).  Read d̂ at t_{k+1} with
    :func:`estimate` and the latest velocity estimate.  (``x2_next`` is not used.)"""
    wa = state.oa + params.c1 * x2
    wb = state.ob + params.c2 * x2
    innov = f + wa
    return NDOState(oa=state.oa + dt * (wb - params.c1 * innov), ob=state.ob - dt * params.c2 * innov)


def forcing(params: NDOParams, x2, f):
    """The NDO's input terms (u_a, u_b) at the velocity ``x2`` and the model's acceleration ``f``."""
    c1, c2 = params.c1, params.c2
    return c2 * x2 - c1 * f - c1 * c1 * x2, -c2 * (f + c1 * x2)


def step_implicit(dt: float, params: NDOParams, state: NDOState, x2, f, x2_next=None) -> NDOState:
    """Backward-Euler step of Eq. (19): (I − hA) O2⁺ = O2 + h u, solved in closed form; u at the
    step's end (x2 = ``x2_next`` when given, f held)."""
    c1, c2 = params.c1, params.c2
    ua, ub = forcing(params, x2 if x2_next is None else x2_next, f)
    ra, rb = state.oa + dt * ua, state.ob + dt * ub
    det = 1.0 + dt * c1 + dt * dt * c2  # (I − hA) = [[1 + h c1, −h], [h c2, 1]]
    return NDOState(oa=(ra + dt * rb) / det, ob=((1.0 + dt * c1) * rb - dt * c2 * ra) / det)


def _exp_coeffs(c1, c2, h):
    """e^{μh} C and e^{μh} S of e^{Ah} = e^{μh}[C I + S (A − μI)] (module docstring)."""
    mu = -0.5 * c1
    x = 0.25 * c1 * c1 - c2  # ω²
    z = x * h * h
    small = jnp.abs(z) < 1e-2
    pos = z >= 1e-2
    em = jnp.exp(mu * h)
    # series in z = ω² h² (|z| < 1e-2: four terms are below 1e-16 relative)
    c_ser = em * (1.0 + z / 2.0 + z * z / 24.0 + z * z * z / 720.0)
    s_ser = em * h * (1.0 + z / 6.0 + z * z / 120.0 + z * z * z / 5040.0)
    # ω² > 0 (overdamped): exponentials of (μ ± ω)h <= 0, no overflow
    w = jnp.sqrt(jnp.where(pos, x, 1.0))
    ep, emn = jnp.exp((mu + w) * h), jnp.exp((mu - w) * h)
    c_pos, s_pos = 0.5 * (ep + emn), 0.5 * (ep - emn) / w
    # ω² < 0 (underdamped)
    wn = jnp.sqrt(jnp.where(~pos & ~small, -x, 1.0))
    c_neg, s_neg = em * jnp.cos(wn * h), em * jnp.sin(wn * h) / wn
    C = jnp.where(small, c_ser, jnp.where(pos, c_pos, c_neg))
    S = jnp.where(small, s_ser, jnp.where(pos, s_pos, s_neg))
    return mu, C, S


def _ainv(c1, c2, va, vb):
    """A⁻¹ v, A⁻¹ = [[0, −1], [c2, −c1]] / c2."""
    return -vb / c2, (c2 * va - c1 * vb) / c2


def step_exact(dt: float, params: NDOParams, state: NDOState, x2, f, x2_next=None) -> NDOState:
    """Exact step of Eq. (19) with f held and x2 linear over the step, from x2 to ``x2_next``
    (first-order hold; None: x2 held).  With u(t) = u0 + u1 t the particular solution is
    P0 + P1 t, P1 = −A⁻¹ u1, P0 = A⁻¹ (P1 − u0), and O2⁺ = P0 + P1 h + e^{Ah} (O2 − P0)."""
    c1, c2 = params.c1, params.c2
    ua, ub = forcing(params, x2, f)
    if x2_next is None:
        p1a = p1b = jnp.zeros_like(ua)
    else:
        rate = (x2_next - x2) / dt
        p1a, p1b = _ainv(c1, c2, -(c2 - c1 * c1) * rate, c2 * c1 * rate)
    p0a, p0b = _ainv(c1, c2, p1a - ua, p1b - ub)
    mu, C, S = _exp_coeffs(c1, c2, dt)
    da, db = state.oa - p0a, state.ob - p0b
    # (A − μI) = [[−c1 − μ, 1], [−c2, −μ]]
    na = C * da + S * ((-c1 - mu) * da + db)
    nb = C * db + S * (-c2 * da - mu * db)
    return NDOState(oa=p0a + dt * p1a + na, ob=p0b + dt * p1b + nb)


def make_step(discretization: str):
    """The step function of one discretization ("euler", "implicit", "exact")."""
    return {"euler": step, "implicit": step_implicit, "exact": step_exact}[discretization]
