"""Nonlinear disturbance observer, Eq. (14)–(19)/(53), Chen-type, internal model of order r = 2.

The lumped disturbance at acceleration level, d_a = q̈ − f with f = M0⁻¹(τ − C0 q̇ − G0), is
modelled as W = [d_a; ḋ_a] with Ẇ = S W + E d_a^(2), d_a = L W (Eq. (14)–(16)),
S = [[0, I], [0, 0]], E = [0; I], L = [I 0].  With p(x2) = [c1 x2; c2 x2] (Eq. (53):
c1 = 40, c2 = 400) and O2 = Ŵ − p(x2) (Eq. (17)), Eq. (19) reads

    Ȯ2 = (S − l L) O2 + S p − l (f + L p) = S Ŵ − l (f + L Ŵ),   l = ∂p/∂x2 = [c1 I; c2 I],
    Ŵ = O2 + p(x2),   d̂ = L Ŵ.

The error W − Ŵ obeys ė = (S − l L) e + E d_a^(2): per joint s² + c1 s + c2, a double pole at
−20 for the paper's gains.  Fed the state observer's velocity estimate (the hybrid coupling).
"""
from __future__ import annotations

from typing import NamedTuple

import jax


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


def step(dt: float, params: NDOParams, state: NDOState, x2, f) -> NDOState:
    """One explicit-Euler step of Eq. (19) from time t_k: x2 and f must both be at t_k (mixing
    time levels here would leak f into d̂ at O(dt c1²)).  Read d̂ at t_{k+1} with
    :func:`estimate` and the latest velocity estimate."""
    wa = state.oa + params.c1 * x2
    wb = state.ob + params.c2 * x2
    innov = f + wa
    return NDOState(oa=state.oa + dt * (wb - params.c1 * innov), ob=state.ob - dt * params.c2 * innov)
