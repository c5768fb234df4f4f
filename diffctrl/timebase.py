"""Exact time, whatever the state dtype: t_k = k dt as a compensated (double-word) number.

A float32 ``t = k dt`` has a resolution of 2^-24 t: 1 ms at t = 16 000 s, ten control steps of
1e-4 s, so a long float32 run sees a staircase reference and disturbance.  Here the time of
control step k is kept as an unevaluated sum ``Time(hi, lo)`` (t = hi + lo, |lo| <= ulp(hi)/2),
computed from the integer k with error-free products and sums (Dekker / Knuth), so it carries
~2 × 24 bits in float32 (~1e-14 relative) and needs no ``jax_enable_x64``.

The time signals evaluate their phases from it with :func:`phase`: ω t + φ reduced mod 2π in
compensated arithmetic (Cody–Waite with an exact product), so sin/cos see an argument in [−π, π]
accurate to the dtype's rounding of that small number, not of ω t.  The float value
``t.value`` (hi + lo, rounded) is fine for slowly varying factors such as exp(−β t).

All of it is jnp code with a fixed operation count: it jits, vmaps and differentiates
(:func:`phase` has a custom JVP, ∂/∂ω = t, ∂/∂φ = 1).  XLA does not re-associate floating-point
sums unless fast-math is switched on (it is off by default on CPU and GPU), which the
error-free transformations rely on.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

_SPLIT = {np.dtype(np.float32): 4097.0, np.dtype(np.float64): 134217729.0}  # 2^ceil(p/2) + 1


def _two_sum(a, b):
    """s, e with s = fl(a + b) and a + b = s + e exactly (Knuth)."""
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def _fast_two_sum(a, b):
    """As :func:`_two_sum`, for |a| >= |b|."""
    s = a + b
    return s, b - (s - a)


def _split(a):
    c = _SPLIT[np.dtype(a.dtype)] * a
    hi = c - (c - a)
    return hi, a - hi


def _two_prod(a, b):
    """p, e with p = fl(a b) and a b = p + e exactly (Dekker, no FMA needed)."""
    p = a * b
    ah, al = _split(a)
    bh, bl = _split(b)
    return p, ((ah * bh - p) + ah * bl + al * bh) + al * bl


def _const(c: float, dtype):
    """A Python float as a double-word (hi, lo) of ``dtype``, split on the host in float64."""
    hi = np.asarray(c, np.float64).astype(dtype)
    lo = np.asarray(c - float(hi), np.float64).astype(dtype)
    return jnp.asarray(hi, dtype), jnp.asarray(lo, dtype)


@jax.tree_util.register_pytree_node_class
class Time:
    """t = hi + lo (double-word).  ``t + c`` (a Python float or an array) gives a Time."""

    def __init__(self, hi, lo):
        self.hi, self.lo = hi, lo

    def tree_flatten(self):
        return (self.hi, self.lo), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children)

    @property
    def dtype(self):
        return self.hi.dtype

    @property
    def value(self):
        """t rounded to the dtype (for slowly varying factors; not for phases: use :func:`phase`)."""
        return self.hi + self.lo

    def __add__(self, c):
        if isinstance(c, Time):
            s, e = _two_sum(self.hi, c.hi)
            return Time(*_fast_two_sum(s, e + self.lo + c.lo))
        if isinstance(c, (int, float)):
            c_hi, c_lo = _const(float(c), self.dtype)
        else:
            c_hi, c_lo = jnp.asarray(c, self.dtype), jnp.zeros((), self.dtype)
        s, e = _two_sum(self.hi, c_hi)
        return Time(*_fast_two_sum(s, e + self.lo + c_lo))

    __radd__ = __add__

    def __repr__(self):
        return f"Time(hi={self.hi!r}, lo={self.lo!r})"


def at_step(k, dt: float, dtype) -> Time:
    """t_k = k dt for an integer step k (int32, may be traced), exact to ~1e-14 relative."""
    k = jnp.asarray(k, jnp.int32)
    k_hi = (k >> 12) << 12  # <= 19 significant bits: exact in float32
    k_lo = k - k_hi  # < 4096
    dt_hi, dt_lo = _const(dt, dtype)
    p1, e1 = _two_prod(k_hi.astype(dtype), dt_hi)
    p2, e2 = _two_prod(k_lo.astype(dtype), dt_hi)
    s, e3 = _two_sum(p1, p2)
    lo = e1 + e2 + e3 + k.astype(dtype) * dt_lo
    return Time(*_fast_two_sum(s, lo))


def as_time(t, dtype=None) -> Time:
    """A Time from a float (array) t; a Time is returned unchanged."""
    if isinstance(t, Time):
        return t
    t = jnp.asarray(t, dtype)
    return Time(t, jnp.zeros_like(t))


_TWO_PI = 2.0 * math.pi
# 2π as a triple word: hi and mid each exact in the dtype, lo the rest (Cody–Waite)
_TWO_PI_PARTS = {}


def _two_pi(dtype):
    key = np.dtype(dtype)
    if key not in _TWO_PI_PARTS:
        hi = float(np.float64(_TWO_PI).astype(key))
        mid = float(np.float64(_TWO_PI - hi).astype(key))
        lo = (_TWO_PI - hi) - mid  # float64: ~1e-24 left out of 2π, irrelevant at t < 1e8 s
        _TWO_PI_PARTS[key] = (hi, mid, lo)
    return _TWO_PI_PARTS[key]


def _phase_value(omega, t_hi, t_lo, phi):
    dtype = omega.dtype
    p, e = _two_prod(omega, t_hi)
    e = e + omega * t_lo
    hi, mid, lo = (jnp.asarray(x, dtype) for x in _two_pi(dtype))
    n = jnp.round((p + e) / hi)
    a, ea = _two_prod(n, hi)
    r = p - a  # exact (Sterbenz: p and n·2π within a factor 2 when n != 0)
    r = r + (e - ea - n * mid - n * lo)
    return r + phi


@jax.custom_jvp
def _phase(omega, t_hi, t_lo, phi):
    return _phase_value(omega, t_hi, t_lo, phi)


@_phase.defjvp
def _phase_jvp(primals, tangents):
    omega, t_hi, t_lo, phi = primals
    d_omega, d_hi, d_lo, d_phi = tangents
    out = _phase(omega, t_hi, t_lo, phi)
    return out, d_omega * (t_hi + t_lo) + omega * (d_hi + d_lo) + d_phi


def phase(omega, t, phi):
    """ω t + φ (mod 2π, with the same sine and cosine) for a Time or float t, broadcasting."""
    if not isinstance(t, Time):
        return omega * t + phi
    omega, phi = jnp.asarray(omega), jnp.asarray(phi)
    dtype = jnp.result_type(omega, phi, t.hi)
    shape = jnp.broadcast_shapes(omega.shape, phi.shape)
    b = lambda x: jnp.broadcast_to(jnp.asarray(x, dtype), shape)
    return _phase(b(omega), b(t.hi), b(t.lo), b(phi))
