"""Implicit (backward-Euler) discretization of the state observer, Eq. (11)/(52).

The recursive differentiator of :mod:`diffctrl.observers.levant` is, in continuous time, the
non-recursive form (per joint, e = z0 − y, ⌈e⌋^p = |e|^p sgn(e)):

    ż0 = −k1 ⌈e⌋^(2/3) + z1,   ż1 = −k2 ⌈e⌋^(1/3) + z2 + a,   ż2 ∈ −k3 Sgn(e),          (I1)

with k1 = l1 L^(1/3), k2 = l2 √l1 L^(2/3), k3 = l3 L (substitute v0 of (52) into the second
stage: |z1 − v0|^(1/2) = √l1 L^(1/6) |e|^(1/3), and sgn(z2 − v1 + a) = sgn(e)).  Following
Seeber (arXiv 2404.02770, 2024), (I1) is discretized by implicit Euler over the sampling period
H with the correction evaluated at the *new* error e⁺ = z0⁺ − y (y the fresh sample):

    z2⁺ = z2 − H k3 σ,   σ ∈ Sgn(e⁺)
    z1⁺ = z1⁻ − H k2 ⌈e⁺⌋^(1/3) − H² k3 σ                                               (I2)
    z0⁺ = z0c + H z1⁺ − H k1 ⌈e⁺⌋^(2/3)

where z1⁻ = z1 + Σ h (z2 + a_j) is the model prediction of the velocity state over the period
(the control steps j since the last sample, a = f + d̂ of the hybrid coupling) and z0c the
position state at the last sample.  With s = ⌈e⁺⌋^(1/3) (e⁺ = s³) the implicit equations reduce
to one scalar monotone equation per joint,

    s³ + H k1 s|s| + H² k2 s + H³ k3 σ = r,   r = z0c + H z1⁻ − y,                         (I3)

solved exactly: if |r| ≤ H³ k3 the error stays on the sliding set (s = 0, σ = r/(H³ k3), the
set-valued sign), otherwise σ = sgn(r) and |s| is the root of the convex increasing cubic
s³ + H k1 s² + H² k2 s = |r| − H³ k3 on s > 0, found by Newton from the upper bound
min(ρ^(1/3), √(ρ/(H k1)), ρ/(H² k2)) (within a factor 3 of the root; Newton from above on a
convex increasing function converges monotonically; NEWTON_ITERS steps reach round-off).  The
derivative of the root is that of the implicit-function theorem: the iterations run under
``stop_gradient`` and one last Newton step is differentiated, ds = (dρ − ∂g/∂θ)/g'(s) — exact at
the root, in forward and reverse mode alike, finite since g' ≥ H² k2 > 0.

Output combination.  On the sliding set (noise-free, |d³q/dt³ − ȧ| ≤ k3) (I2) makes z0⁺ = y,
z1⁺ the backward difference (y_k − y_{k−1})/H and z2 + a the second backward difference: exact
finite differences, no discretization chattering, but z1 is the velocity at mid-step (error
−H q̈/2) and z2 + a the acceleration one step back.  The estimates handed out are

    q̂ = z0,   q̂̇ = z1 + (H/2)(z2 + a),   q̂̈ = z2 + a                                   (I4)

with errors O(H³), O(H²) (−H² q⃛/3), O(H) — Levant's accuracy orders — and, with bounded
noise ε, O(ε), O(ε^(2/3)), O(ε^(1/3)) off the sliding set.  They are the estimates *at the
sample instant* (y is used the step it arrives): no one-step lag.

Multi-rate: between samples only the model prediction runs (z0 += h q̂̇ + h²/2 (z2 + a),
z1 += h (z2 + a)); (I2)/(I3) act on fresh samples with H = the time since the last one.  The
offset of (I4) that moves z1 from mid-period to the sample instant is the acceleration over
that half period, so it is taken once, at the sample, from the samples themselves and held:

    q̂̇ = z1 + δv,   δv = (H/2)(z2⁺ + ā) at the sample, ā = (1/H) Σ_j h a_j over the period    (I5)

(on the sliding set z2⁺ + ā is the second backward difference of the samples, so q̂̇ at a sample
is (3y_k − 4y_{k−S} + y_{k−2S})/(2H) whatever the model inputs a_j were).  At sample_every = 1,
ā = a and (I5) is (I4).  Before issue 27 the offset was (H/2)(z2 + a) with the latest a at every
step: a direct feedthrough of the last torque into the velocity estimate with gain H/2, a loop
gain (K/M + k1) H/2 per step on the alternating mode (3.6 on the JAKA's J6 at 20 Hz sampling).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.observers.levant import LevantParams
from diffctrl.spec import config_class

NEWTON_ITERS = 6


class ImplicitState(NamedTuple):
    z0: jax.Array  # (n,) position state (= q̂)
    z1: jax.Array  # (n,) velocity state (backward difference on the sliding set)
    z2: jax.Array  # (n,) residual acceleration state (q̈ − a)
    z0c: jax.Array  # (n,) z0 at the last sample
    a: jax.Array  # (n,) model input a = f + d̂ of the last step
    tau: jax.Array  # () time since the last sample (s)
    # multi-rate only (None at sample_every = 1, where every step is a sample): Σ h a since the
    # last sample, and the velocity offset (H/2) a_s of (I4) frozen at the last sample (I5)
    ia: jax.Array | None = None
    dv: jax.Array | None = None

    CLOCKS = ("tau",)  # fields that count time: not states of the dynamics (diffctrl.linear)


@config_class({})
class ImplicitConfig:
    """The implicit differentiator's static config: the loop's rates alone (no defaults:
    ``run.dt`` and ``run.sample_every``, or what a hand-built one states); it reads no static
    field of ``[observer]`` (``smooth`` is the explicit form's)."""

    dt: float
    sample_every: int


def gains(params: LevantParams):
    """Non-recursive gains (k1, k2, k3) of (I1) from the recursive l1, l2, l3 and L of (52)."""
    L = params.lipschitz
    return (params.l1 * L ** (1.0 / 3.0), params.l2 * jnp.sqrt(params.l1) * L ** (2.0 / 3.0),
            params.l3 * L)


def init(params: LevantParams, y0, sample_every: int) -> ImplicitState:
    z = jnp.zeros_like(y0)
    multi = z if sample_every > 1 else None
    return ImplicitState(z0=y0, z1=z, z2=z, z0c=y0, a=z, tau=jnp.zeros((), y0.dtype), ia=multi, dv=multi)


def _cubic_root(b, c, rho):
    """The root s > 0 of g(s) = s³ + b s² + c s = rho (rho > 0, b, c > 0), with IFT derivative."""
    sg = jax.lax.stop_gradient
    b0, c0, r0 = sg(b), sg(c), sg(rho)
    s = jnp.minimum(jnp.minimum(jnp.cbrt(r0), jnp.sqrt(r0 / b0)), r0 / c0)  # upper bound
    for _ in range(NEWTON_ITERS):  # monotone from above
        s = s - (s * (s * (s + b0) + c0) - r0) / (s * (3.0 * s + 2.0 * b0) + c0)
    s = sg(jnp.maximum(s, 0.0))
    # one differentiated Newton step at the root: value unchanged, derivative = implicit function theorem
    return s - (s * (s * (s + b) + c) - rho) / (s * (3.0 * s + 2.0 * b) + c)


def solve(h, k1, k2, k3, r):
    """Solve (I3) for (s, σ): the sliding branch when |r| <= h³ k3, else the cubic's root."""
    thr = h ** 3 * k3
    rho = jnp.abs(r) - thr
    slide = rho <= 0.0
    rho_safe = jnp.where(slide, thr, rho)  # any positive value: keeps the unused branch finite
    s = jnp.where(slide, 0.0, jnp.sign(r) * _cubic_root(h * k1, h * h * k2, rho_safe))
    sigma = jnp.where(slide, r / thr, jnp.sign(r))
    return s, sigma


def outputs(cfg: ImplicitConfig, state: ImplicitState):
    """(q̂, q̂̇, q̂̈) of (I4) at the instant of ``state``."""
    acc = state.z2 + state.a
    if cfg.sample_every > 1:  # (I5): the offset frozen at the last sample
        return state.z0, state.z1 + state.dv, acc
    return state.z0, state.z1 + 0.5 * cfg.dt * acc, acc


def step(cfg: ImplicitConfig, params: LevantParams, state: ImplicitState, y, a, fresh):
    """Advance over one control step [t_{k−1}, t_k] with the model input a (held over the step)
    and the sample y = y(t_k); returns the state at t_k and its estimates (I4)."""
    h = cfg.dt
    k1, k2, k3 = gains(params)
    _, v, _ = outputs(cfg, state)  # velocity estimate at t_{k−1}, for the position prediction
    b = state.z2 + a
    # model prediction over the step (I2's z1⁻; the position from the estimate q̂̇)
    z0p = state.z0 + h * v + 0.5 * h * h * b
    z1p = state.z1 + h * b
    H = state.tau + h
    r = state.z0c + H * z1p - y
    s, sigma = solve(H, k1, k2, k3, r)
    z2n = state.z2 - H * k3 * sigma
    z1n = z1p - H * k2 * s - H * H * k3 * sigma
    z0n = y + s * s * s
    if cfg.sample_every > 1:
        keep = fresh > 0
        ia = state.ia + h * a  # Σ h a_j over the period [t_s, t_k]
        dv = 0.5 * H * (z2n + ia / H)  # (I5): (H/2) x the samples' second difference on the sliding set
        z0n = jnp.where(keep, z0n, z0p)
        z1n = jnp.where(keep, z1n, z1p)
        z2n = jnp.where(keep, z2n, state.z2)
        z0c = jnp.where(keep, z0n, state.z0c)
        tau = jnp.where(keep, jnp.zeros_like(H), H)
        ia = jnp.where(keep, jnp.zeros_like(ia), ia)
        dv = jnp.where(keep, dv, state.dv)
        new = ImplicitState(z0=z0n, z1=z1n, z2=z2n, z0c=z0c, a=a, tau=tau, ia=ia, dv=dv)
    else:
        z0c, tau = z0n, jnp.zeros_like(H)
        new = ImplicitState(z0=z0n, z1=z1n, z2=z2n, z0c=z0c, a=a, tau=tau)
    return new, outputs(cfg, new)
