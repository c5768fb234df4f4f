"""Finite-time state observer, Eq. (11)/(52): Levant's recursive second-order robust exact
differentiator on the measured position, optionally driven by a known model acceleration.

Per joint, with e0 = z0 − y (step h):

    v0 = −l1 L^(1/3) |e0|^(2/3) sgn(e0) + z1
    v1 = −l2 L^(1/2) |z1 − v0|^(1/2) sgn(z1 − v0) + z2 + a
    ż2 = −l3 L sgn(z2 − (v1 − a))

and the update z0 += h v0 + h²/2 (z2 + a), z1 += h v1, z2 += h ż2 — the Taylor term of
Livne & Levant's discrete differentiator (2014), which keeps the continuous-time accuracy
orders |z0 − q| ~ L h³, |z1 − q̇| ~ L h², |z2 + a − q̈| ~ L h (plain Euler loses one order in
z1: it lags half a step).  z0 ≈ q, z1 ≈ q̇ and z2 + a ≈ q̈.  With a = 0 this is exactly Levant (2003) (the paper's (52)
with its sign and argument typos corrected, see docs/paper-notes.md).  In the hybrid observer
a = f + d̂ (nominal model acceleration plus the disturbance estimate): z2 then only has to
track the residual q̈ − f − d̂, whose derivative is far smaller than that of q̈, so a much
smaller Lipschitz constant L — and a much smaller chattering floor — suffices.  This is how the
disturbance estimate enters the state observer in (11).

``smooth=True`` replaces sgn(x) by tanh(x/ε) and |x|^p sgn(x) by x (x² + ε²)^((p−1)/2) for
gradient work; the exact form uses the double-where trick so its gradient is finite at 0.
The three stages act on errors of different units (rad, rad/s, rad/s²), so the widths follow
the differentiator's homogeneity, ε_i = L τ^(3−i) for stage i = 0, 1, 2, with one time scale
τ = ``eps`` (s).  For errors inside the widths the observer is then the linear high-gain
observer with gains l_i/τ at every stage; explicit Euler keeps it (and its gradients) stable
while h·max(l_i)/τ ≲ 1, and it tends to the exact form as τ → 0.  (One width for all three
stages makes the last stage's slope l3 L/ε and the gradients overflow for any useful ε.)

Multi-rate: when positions arrive every ``sample_every`` control steps, the model prediction
runs every step and the correction terms act only on fresh samples, their increments weighted
by w = ``sample_every`` (i.e. the differentiator is run at the sampling period H = w h): z0 +=
H c0, z1 += H c1, z2 += H ż2 on top of the prediction, with c0, c1, ż2 the stages above
evaluated on the errors themselves.  (Before issue 27 the weight also entered the recursion,
v0 = w c0 + z1, so the second stage saw |z1 − v0| = w |c0| and the velocity correction was √w
too large: √5 at the JAKA's 100 Hz / 20 Hz, i.e. l2 acted as √5 l2.)
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.spec import Field, config_class


class LevantParams(NamedTuple):
    l1: jax.Array  # (n,)
    l2: jax.Array  # (n,)
    l3: jax.Array  # (n,)
    lipschitz: jax.Array  # (n,) L, a bound on |d/dt (q̈ − a)|
    eps: jax.Array  # () smoothing time scale τ (s), only with smooth=True


class LevantState(NamedTuple):
    z0: jax.Array
    z1: jax.Array
    z2: jax.Array


# The differentiator's static field, declared once here; the [observer] section
# (diffctrl.observers.hybrid.FIELDS) holds this Field itself.
FIELDS = {
    "smooth": Field("bool", False, doc="tanh(x/eps) instead of sign(x) (gradient work)"),
}


@config_class(FIELDS)
class LevantConfig:
    """The differentiator's static config: the loop's rates (no defaults: ``run.dt`` and
    ``run.sample_every``, or what a hand-built one states) plus ``smooth`` (FIELDS)."""

    dt: float
    sample_every: int


def sgn(x, eps, smooth: bool):
    return jnp.tanh(x / eps) if smooth else jnp.sign(x)


def spow(x, p: float, eps, smooth: bool):
    """|x|^p sgn(x); smooth: x (x² + ε²)^((p − 1)/2); exact: finite (zero) gradient at x = 0."""
    if smooth:
        return x * (x * x + eps * eps) ** (0.5 * (p - 1.0))
    nz = x != 0
    safe = jnp.where(nz, x, 1.0)
    return jnp.where(nz, jnp.sign(safe) * jnp.abs(safe) ** p, 0.0)


def init(params: LevantParams, y0) -> LevantState:
    z = jnp.zeros_like(y0)
    return LevantState(z0=y0, z1=z, z2=z)


def step(cfg: LevantConfig, params: LevantParams, state: LevantState, y, a, fresh):
    """One step.  Returns (state at t_{k+1}, its (q̂, q̂̇, q̂̈): the one-step prediction)."""
    h = cfg.dt
    L = params.lipschitz
    w = fresh * cfg.sample_every if cfg.sample_every > 1 else 1.0
    z0, z1, z2 = state
    tau = params.eps
    eps0, eps1, eps2 = L * tau ** 3, L * tau ** 2, L * tau  # homogeneous widths (smooth only)
    # the recursion of (52) on the errors as they are; the weight w scales the increments only
    c0 = -params.l1 * L ** (1.0 / 3.0) * spow(z0 - y, 2.0 / 3.0, eps0, cfg.smooth)
    v0 = c0 + z1
    c1 = -params.l2 * jnp.sqrt(L) * spow(z1 - v0, 0.5, eps1, cfg.smooth)
    v1 = c1 + z2 + a
    dz2 = -w * params.l3 * L * sgn(z2 - (v1 - a), eps2, cfg.smooth)
    new = LevantState(z0 + h * (w * c0 + z1) + 0.5 * h * h * (z2 + a), z1 + h * (w * c1 + z2 + a), z2 + h * dz2)
    return new, (new.z0, new.z1, new.z2 + a)
