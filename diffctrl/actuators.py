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
  D_r(u) = w, which lies on the rising branch of the first hump of D_r whose peak reaches w
  (humps located once per rollout; root by a fixed number of safeguarded Newton steps,
  started from the previous step's root when that lies on the same branch and is closer).
  Tolerance |D_r(D_r⁻¹(w)) − w| <= INVERSE_TOL · max(1, |w|) on every path (1e-6 in float64,
  2e-6 in float32).  D_l is inverted exactly, u = b_l + cbrt(w).
* ``"linear"``: the standard slope form, D_r(u) = m_r (u − b_r), D_l(u) = m_l (u − b_l).
* ``"none"``.

Hysteresis (Eq. (9), a Duhem / backlash-like model, Su et al. 2000):
    dφ = a |dv| (c v − φ) + b dv,
discretised per control step on the increment Δv in the unconditionally stable form
    φ⁺ = (φ + a |Δv| c v⁺ + b Δv) / (1 + a |Δv|).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.core import ActuatorOutput, Component
from diffctrl.errors import ConfigError
from diffctrl.spec import AUTO, Field, Kind, config_class

DEADZONE_FORMS = ("none", "paper", "linear")
# stated tolerance of the paper-form inverse, relative to max(1, |w|) (see _paper_right_inverse)
INVERSE_TOL = {"float64": 1e-6, "float32": 2e-6}


# a torque within this fraction of tau_max counts as at the limit (sat_frac): well above the
# compensation's round trip (INVERSE_TOL, ~2e-6 relative in float32), well below anything physical
SAT_RTOL = 1e-4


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
    u_prev: jax.Array  # (n,) previous command (warm start of the paper-form inverse)
    humps: tuple  # paper-form inverse: rising branches of the nominal D_r (see paper_humps)


# ----------------------------------------------------------------------------------------------
# Config section ``[actuator]`` (registered in diffctrl.config.kinds): each field declared once, here;
# the static ones (but the AUTO inverse_span) are also the attributes of ActuatorConfig.

FIELDS = {
    "deadzone": Field("str", "paper", choices=DEADZONE_FORMS, doc="form of Eq. (8)"),
    "b_r": Field("vec", 2.5, param="deadzone.b_r", unit="N·m"),
    "b_l": Field("vec", -4.5, param="deadzone.b_l", unit="N·m"),
    "m_r": Field("vec", 1.0, gt=0, param=("deadzone.m_r", "deadzone_nominal.m_r"), doc="slope (linear form)"),
    "m_l": Field("vec", 1.0, gt=0, param=("deadzone.m_l", "deadzone_nominal.m_l"), doc="slope (linear form)"),
    "compensate": Field("bool", True, doc="controller-side inverse of the nominal deadzone"),
    "nominal_b_r": Field("vec", [], param="deadzone_nominal.b_r", doc="compensator's b_r (default: b_r)"),
    "nominal_b_l": Field("vec", [], param="deadzone_nominal.b_l", doc="compensator's b_l (default: b_l)"),
    "inverse_span": Field("float", AUTO, gt=0, static=True, unit="N·m",
                          doc="demand the paper-form inverse reaches (sizes its hump table; default 1.2 max tau_max)"),
    "saturation": Field("bool", True),
    "tau_max": Field("vec", 50.0, gt=0, unit="N·m", doc="output saturation, Eq. (7)"),
    "hysteresis": Field("bool", False, doc="Eq. (9)"),
    "hysteresis_a": Field("vec", 1.0, ge=0, param="hysteresis.a"),
    "hysteresis_c": Field("vec", 1.0, gt=0, param="hysteresis.c"),
    "hysteresis_b": Field("vec", 0.8, ge=0, param="hysteresis.b"),
}


@config_class(FIELDS)
class ActuatorConfig:
    """The chain's static config: the static fields of FIELDS (deadzone, compensate, saturation,
    hysteresis), declared there once, plus the paper-form inverse's table size and iterations."""

    inverse_humps: int = 4  # paper form: humps of D_r searched for the smallest root (covers
    # w up to the 4th peak, about 4 (3π/2 + 6π − b_r) N·m: ~70 N·m for b_r = 2.5); the config
    # layer sizes it from inverse_span (humps_needed)
    newton_steps: int = 6  # paper-form inverse: safeguarded Newton steps, on every path (warm or
    # cold start): what the stated tolerance needs from the cold start (see _paper_right_inverse)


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


def _D_r(u, b_r):
    return 2.0 * (u - b_r) * (jnp.sin(u) + 1.0)


def _dD_r(u, b_r):
    return 2.0 * (jnp.sin(u) + 1.0) + 2.0 * (u - b_r) * jnp.cos(u)


def paper_humps(cfg: "ActuatorConfig", b_r):
    """The rising branches of D_r(u) = 2(u − b_r)(sin u + 1), per joint.

    D_r >= 0 on u >= b_r and vanishes at b_r and at the zeros 3π/2 + 2πm of sin u + 1; between
    consecutive zeros it is one hump.  Returns (start, peak_u, peak_value), each (n, K) for the
    first K = ``cfg.inverse_humps`` humps: the smallest root of D_r(u) = w lies on the rising
    branch [start_k, peak_u_k] of the first hump whose peak reaches w.  Depends only on params,
    so the actuator computes it once, in ``init``.
    """
    K = cfg.inverse_humps
    m0 = jnp.ceil((b_r - 1.5 * jnp.pi) / (2.0 * jnp.pi))
    zeros = 1.5 * jnp.pi + 2.0 * jnp.pi * (m0[:, None] + jnp.arange(K, dtype=b_r.dtype))  # (n, K)
    start = jnp.concatenate([b_r[:, None], zeros[:, :-1]], axis=1)
    lo, hi = start, zeros
    for _ in range(48):  # bisection on the sign of D_r' (positive rising, negative falling)
        mid = 0.5 * (lo + hi)
        rising = _dD_r(mid, b_r[:, None]) > 0
        lo, hi = jnp.where(rising, mid, lo), jnp.where(rising, hi, mid)
    peak_u = 0.5 * (lo + hi)
    peak = jax.lax.cummax(_D_r(peak_u, b_r[:, None]), axis=1)
    curv = -(4.0 * jnp.cos(peak_u) - 2.0 * (peak_u - b_r[:, None]) * jnp.sin(peak_u))
    return start, peak_u, peak, jnp.maximum(curv, 1e-6)


def _paper_right_inverse(cfg: "ActuatorConfig", b_r, humps, w, u_warm=None):
    """Smallest u >= b_r with D_r(u) = w, for w > 0 (all joints): safeguarded Newton on the
    rising branch of the first hump whose peak reaches w.

    Tolerance, on every path (cold, warm start accepted, warm start rejected):
    |D_r(u) − w| <= INVERSE_TOL[dtype] · max(1, |w|) — 1e-6 in float64 (reached: ~1e-14) and
    2e-6 in float32 (reached: ~1e-6, the float32 evaluation floor of D_r near u ~ 20) — for w up to
    the last located peak (w above it is clipped to that peak: the covered range is
    ``cfg.inverse_humps``).  The iteration count is fixed (``cfg.newton_steps``, the same on
    every path), so the cost does not depend on the data and the function jits and vmaps.  The
    iterations run on values only (``stop_gradient``); the derivative is that of the
    implicit-function theorem at the root, du = (dw − ∂D_r/∂b_r db_r) / D_r'(u), as in
    :mod:`diffctrl.observers.levant_implicit`: one term instead of every iteration's tangent
    (the actuator's share of a forward-mode gradient step fell from 50 XLA fusions to a few).

    The start is the better (smaller residual) of two points of the branch: the secant / peak
    model, and ``u_warm`` (the previous step's root) when it lies on this branch.  A rejected
    warm start (w crossed a peak onto another hump, or jumped) thus costs nothing in accuracy."""
    start, peak_u, peak, curv = humps
    # the first hump whose peak reaches w (select chain, not a gather: it vectorises and fuses)
    lo, hi, top, c = start[:, -1], peak_u[:, -1], peak[:, -1], curv[:, -1]
    for i in range(cfg.inverse_humps - 2, -1, -1):
        here = w <= peak[:, i]
        lo, hi = jnp.where(here, start[:, i], lo), jnp.where(here, peak_u[:, i], hi)
        top, c = jnp.where(here, peak[:, i], top), jnp.where(here, curv[:, i], c)
    w = jnp.minimum(w, top)
    w_diff, b_diff = w, b_r
    # the search runs on values only: its iterations are not differentiated (the derivative
    # is the implicit-function theorem's, below)
    sg = jax.lax.stop_gradient
    lo, hi, top, c, w, b_r = sg(lo), sg(hi), sg(top), sg(c), sg(w), sg(b_r)
    # start: the secant on the lower part of the branch, the quadratic peak model near the top
    # (where D_r' -> 0 and plain Newton would crawl)
    secant = lo + (hi - lo) * w / jnp.maximum(top, 1e-12)
    quad = jnp.clip(hi - jnp.sqrt(2.0 * (top - w) / c), lo, hi)
    u = jnp.where(w > 0.5 * top, quad, secant)
    if u_warm is not None:
        u_warm = sg(u_warm)
        on_branch = (u_warm >= lo) & (u_warm <= hi)
        better = jnp.abs(_D_r(u_warm, b_r) - w) < jnp.abs(_D_r(u, b_r) - w)
        u = jnp.where(on_branch & better, u_warm, u)
    # At the rounding floor (|r| <= 8 ulps of max(1, |w|)) u is the root as far as D_r can tell:
    # there a step of more than 8 ulps of u is noise, and it is not taken.  Such a step happens
    # near a peak, where D_r' ~ 0 turns a residual of one ulp into a jump far down the branch,
    # and inside a compiled loop, where XLA may evaluate r in each fusion that uses it with its
    # own rounding, so the bracket update and the Newton step see opposite signs, the step lands
    # an ulp outside [lo, hi] and bisection throws the root away for the middle of the branch
    # (issue 25: misses of 1e-4 to 25 N·m near a peak, in a lax.scan only).  Every other step,
    # at the floor included, is the safeguarded Newton step as before.
    floor = 8.0 * jnp.finfo(w.dtype).eps * jnp.maximum(1.0, jnp.abs(w))
    for _ in range(cfg.newton_steps):
        r = _D_r(u, b_r) - w
        lo, hi = jnp.where(r < 0, u, lo), jnp.where(r < 0, hi, u)
        d = _dD_r(u, b_r)
        nxt = u - r / jnp.where(jnp.abs(d) > 1e-9, d, 1e-9)
        step = jnp.where((nxt >= lo) & (nxt <= hi), nxt, 0.5 * (lo + hi))
        noise = (jnp.abs(r) <= floor) & (jnp.abs(step - u) > 8.0 * jnp.finfo(w.dtype).eps * jnp.abs(u))
        u = jnp.where(noise, u, step)
    # D_r(u, b_r) = w  =>  du = (dw − ∂D_r/∂b_r db_r) / D_r'(u): the value stays u exactly
    # (g − sg(g) = 0), the derivative is exact at the root, in forward and reverse mode alike
    g = _D_r(u, b_diff) - w_diff
    d = _dD_r(u, b_r)
    return u - (g - sg(g)) / jnp.where(jnp.abs(d) > 1e-9, d, 1e-9)


def deadzone_inverse(cfg: ActuatorConfig, p: DeadzoneParams, w, humps=None, u_warm=None):
    """Command u with U(u) = w (the smallest-magnitude root); u = 0 for w = 0.

    For the paper form pass ``humps = paper_humps(cfg, p.b_r)`` (computed if omitted) and,
    inside a loop, the previous command as ``u_warm``."""
    if cfg.deadzone == "none":
        return w
    pos, neg = w > 0, w < 0
    if cfg.deadzone == "paper":
        humps = paper_humps(cfg, p.b_r) if humps is None else humps
        right = _paper_right_inverse(cfg, p.b_r, humps, jnp.where(pos, w, 1.0), u_warm)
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
        paper_comp = cfg.compensate and cfg.deadzone == "paper"
        humps = paper_humps(cfg, params.deadzone_nominal.b_r) if paper_comp else ()
        return ActuatorState(phi=z, v_prev=z, u_prev=z, humps=humps)

    def step(params: ActuatorParams, state: ActuatorState, w):
        tau_max = params.tau_max
        w_model = jnp.clip(w, -tau_max, tau_max) if cfg.saturation else w
        if cfg.compensate and cfg.deadzone != "none":
            u = deadzone_inverse(cfg, params.deadzone_nominal, w_model, state.humps or None, state.u_prev)
            state = state._replace(u_prev=u)
        else:
            u = w
        v = deadzone(cfg.deadzone, params.deadzone, u)
        if cfg.hysteresis:
            h = params.hysteresis
            dv = v - state.v_prev
            adv = h.a * jnp.abs(dv)
            phi = (state.phi + adv * h.c * v + h.b * dv) / (1.0 + adv)
            state = state._replace(phi=phi, v_prev=v)
            v = phi
        if cfg.saturation:
            applied = jnp.clip(v, -tau_max, tau_max)
            excess = jax.nn.relu(jnp.abs(w) - tau_max)
            # at the limit within SAT_RTOL: a demand clipped to tau_max comes back through the
            # compensation as tau_max +- the inverse's tolerance, so |v| >= tau_max alone
            # counted float32 round-off (sat_frac 0.0173 in float32, 0.0088 in float64)
            saturated = (jnp.abs(v) >= tau_max * (1.0 - SAT_RTOL)).astype(v.dtype)
        else:
            applied, excess, saturated = v, jnp.zeros_like(v), jnp.zeros_like(v)
        return state, ActuatorOutput(u=u, applied=applied, model=w_model, saturated=saturated,
                                     excess=excess)

    return Component(init, step)


def humps_needed(span: float, b_r: float) -> int:
    """Paper deadzone: humps of D_r searched so that the inverse reaches demand ``span`` from the
    smallest breakpoint ``b_r`` (hump k peaks near 4 (3π/2 + 2πk − b_r)), plus one spare."""
    k = 0
    while 4.0 * (math.pi / 2 + 2 * math.pi * (k + math.ceil((b_r - 1.5 * math.pi) / (2 * math.pi))) - b_r) < span:
        k += 1
    return k + 2


def _finish(sec: dict):
    """Nominal breakpoints default to the true ones; the inverse's span to 1.2 x max tau_max."""
    for side in ("b_r", "b_l"):
        if not sec["nominal_" + side]:
            sec["nominal_" + side] = list(sec[side])
    if any(r < l for r, l in zip(sec["b_r"], sec["b_l"])):
        raise ConfigError(f"actuator.b_r = {sec['b_r']} must be >= actuator.b_l = {sec['b_l']}")
    if sec["inverse_span"] is None:
        sec["inverse_span"] = 1.2 * max(sec["tau_max"])
    paper_inverse = sec["deadzone"] == "paper" and sec["compensate"] and sec["saturation"]
    if paper_inverse and sec["inverse_span"] < max(sec["tau_max"]):
        raise ConfigError(f"actuator.inverse_span = {sec['inverse_span']} must be >= max actuator.tau_max = "
                          f"{max(sec['tau_max'])} (the deadzone inverse must reach every demand)")


def _make(sec: dict, ctx) -> Component:
    humps = humps_needed(sec["inverse_span"], min(sec["nominal_b_r"]))
    return make_actuator(ActuatorConfig.from_section(sec, ctx, inverse_humps=humps))


KIND = Kind(fields=FIELDS, params_type=ActuatorParams, make=_make, finish=_finish, config=ActuatorConfig)
