"""Desired trajectories with exact derivatives.

The general form is a sum of sines per joint,
    x_d,i(t) = c_i + Σ_j a_ij sin(ω_ij t + φ_ij),
whose first and second derivatives are written out exactly.  The paper's references are
special cases:

* Eq. (51) (2-DOF): x_d1 = sin(0.5 t) + 2 cos(t), x_d2 = 2 cos(0.5 t).  The paper prints
  ẍ_d2 = −sin(0.5 t); the exact value, used here, is −0.5 cos(0.5 t).
* Eq. (54) (JAKA Zu 7): amplitudes read as degrees (see docs/paper-notes.md).
"""
from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import timebase
from diffctrl.core import Reference
from diffctrl.errors import ConfigError
from diffctrl.spec import Field, Kind, config_class


class SumOfSinesParams(NamedTuple):
    offset: jax.Array  # (n,)
    amplitude: jax.Array  # (n, J)
    omega: jax.Array  # (n, J) rad/s
    phase: jax.Array  # (n, J) rad
    start: Any = None  # (2, n): the arm's q0, qd0, where a blended start begins (reference.blend_time)


def sum_of_sines(p: SumOfSinesParams, t) -> Reference:
    """x_d, ẋ_d, ẍ_d at time t (a float or an exact :class:`~diffctrl.timebase.Time`), each (n,).

    With a Time the phases ω t + φ are reduced mod 2π in compensated arithmetic, so a float32
    reference is as accurate at t = 1e4 s as at t = 1 s."""
    arg = timebase.phase(p.omega, t, p.phase)
    s, c = jnp.sin(arg), jnp.cos(arg)
    xd = p.offset + jnp.sum(p.amplitude * s, axis=-1)
    xd_dot = jnp.sum(p.amplitude * p.omega * c, axis=-1)
    xd_ddot = -jnp.sum(p.amplitude * p.omega * p.omega * s, axis=-1)
    return Reference(xd, xd_dot, xd_ddot)


def blend_weights(s):
    """φ(s) = 1 − (10 s³ − 15 s⁴ + 6 s⁵) and its derivatives in s, s clipped to [0, 1]: 1 → 0 with
    φ' = φ'' = 0 at both ends (the quintic smoothstep)."""
    s = jnp.clip(s, 0.0, 1.0)
    phi = 1.0 - s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
    return phi, -30.0 * s * s * (1.0 - s) ** 2, -60.0 * s * (1.0 - s) * (1.0 - 2.0 * s)


def blended(p: SumOfSinesParams, t, blend_time: float) -> Reference:
    """The sum of sines entered smoothly from the arm's start (``reference.blend_time`` = T > 0):

        x_d(t) = x_s(t) + φ(t/T) (p0(t) − x_s(t)),   p0(t) = q0 + q̇0 t,

    x_s the sum of sines, φ :func:`blend_weights`.  x_d(0) = q0, ẋ_d(0) = q̇0 (no step for the loop
    to take), and x_d = x_s exactly from t = T on; in between x_d is a convex combination of the
    arm's extrapolated start and x_s, so with q̇0 = 0 it stays within any bound both respect.
    ẋ_d and ẍ_d are the exact derivatives."""
    ref = sum_of_sines(p, t)
    tv = timebase.as_time(t, p.offset.dtype).value
    phi, d1, d2 = blend_weights(tv / blend_time)
    d1, d2 = d1 / blend_time, d2 / (blend_time * blend_time)
    q0, qd0 = p.start[0], p.start[1]
    gap, gap_dot = q0 + qd0 * tv - ref.xd, qd0 - ref.xd_dot
    return Reference(ref.xd + phi * gap, ref.xd_dot + d1 * gap + phi * gap_dot,
                     ref.xd_ddot + d2 * gap + 2.0 * d1 * gap_dot - phi * ref.xd_ddot)


def paper_two_link() -> dict:
    """Eq. (51) as sum-of-sines coefficients (cos x = sin(x + π/2))."""
    h = math.pi / 2
    return dict(offset=[0.0, 0.0],
                amplitude=[[1.0, 2.0], [2.0, 0.0]],
                omega=[[0.5, 1.0], [0.5, 0.0]],
                phase=[[0.0, h], [h, 0.0]])


def paper_jaka() -> dict:
    """Eq. (54), amplitudes in degrees converted to radians."""
    d = math.pi / 180.0
    h, pi = math.pi / 2, math.pi
    rows = [  # (amplitude_deg, omega, phase) pairs per joint
        [(4, pi / 2, 0), (3, pi, h)],
        [(3, pi / 2, h), (0.2, 1.0, 0)],
        [(4, pi / 2, 0), (2, pi, h)],
        [(3, pi / 2, h), (0, 0, 0)],
        [(1, pi / 5, 0), (2, 2 * pi / 5, h)],
        [(2, pi / 5, h), (0, 0, 0)],
    ]
    return dict(offset=[0.0] * 6,
                amplitude=[[a * d for a, _, _ in r] for r in rows],
                omega=[[w for _, w, _ in r] for r in rows],
                phase=[[ph for _, _, ph in r] for r in rows])


def max_abs(p: SumOfSinesParams, horizon: float, n_samples: int = 20001, blend_time: float = 0.0) -> np.ndarray:
    """max_t |x_d,i(t)| over [0, horizon] on a fine grid (host-side, for config validation); with
    ``blend_time`` > 0 of the blended start from ``p.start`` (:func:`blended`)."""
    t = np.linspace(0.0, horizon, n_samples)[:, None, None]
    a, w, ph = (np.asarray(x, np.float64) for x in (p.amplitude, p.omega, p.phase))
    xd = np.asarray(p.offset, np.float64) + np.sum(a * np.sin(w * t + ph), axis=-1)
    if blend_time > 0:
        phi = np.asarray(blend_weights(t[:, :, 0] / blend_time)[0], np.float64)
        q0, qd0 = (np.asarray(x, np.float64) for x in p.start)
        xd = xd + phi * (q0 + qd0 * t[:, :, 0] - xd)
    return np.max(np.abs(xd), axis=0)


def sampling_scales(p: SumOfSinesParams, t0: float, t1: float, f_samp: float, f_ctrl: float | None = None) -> dict:
    """Error scales (deg, per joint) of following this reference from position samples at
    ``f_samp`` Hz, over [t0, t1) (host side, a 1e-4 s grid): ``zoh_deg`` = h/2 mean|x_d'| (a
    zero-order-held sample), ``second_order_deg`` = h^2/6 mean|x_d''| (a predictor knowing position
    and velocity at each sample, not the acceleration), h = 1/f_samp; with ``f_ctrl`` also
    ``lag_deg`` = h_c mean|x_d'| (one control step h_c = 1/f_ctrl of lag).  experiments/jaka_rates.py
    prints them beside the JAKA's errors at each rate."""
    a, w, ph = (np.asarray(x, np.float64) for x in (p.amplitude, p.omega, p.phase))
    t = np.arange(t0, t1, 1e-4)[:, None, None]
    v = (a * w * np.cos(w * t + ph)).sum(-1)
    acc = -(a * w ** 2 * np.sin(w * t + ph)).sum(-1)
    h, deg = 1.0 / f_samp, 180.0 / math.pi
    out = {"zoh_deg": (h / 2 * np.abs(v).mean(0) * deg).tolist(),
           "second_order_deg": (h * h / 6 * np.abs(acc).mean(0) * deg).tolist()}
    if f_ctrl:
        out["lag_deg"] = (np.abs(v).mean(0) * deg / f_ctrl).tolist()
    return out


# ----------------------------------------------------------------------------------------------
# Config section ``[reference]`` (registered in diffctrl.config.kinds).

PRESETS = {"paper_51": paper_two_link, "paper_54": paper_jaka}
FIELDS = {
    "kind": Field("str", "sum_of_sines", choices=("sum_of_sines",)),
    "preset": Field("str", "paper_51", choices=(*PRESETS, "custom"), doc="Eq. (51), Eq. (54) or custom"),
    "offset": Field("vec", [], unit="rad", doc="c_i (custom)"),
    "amplitude": Field("matrix", [], unit="rad", doc="a_ij, one row per joint (custom)"),
    "omega": Field("matrix", [], unit="rad/s", doc="ω_ij (custom)"),
    "phase": Field("matrix", [], unit="rad", doc="φ_ij (custom)"),
    "blend_time": Field("float", 0.0, nonneg=True, static=True, unit="s",
                        doc="0: the reference from t = 0, a step from the arm's start (the paper's); T > 0: x_d "
                            "starts at plant.q0, plant.qd0 and joins the reference smoothly at t = T"),
}


def _finish(sec: dict):
    """A preset fills the coefficients; a custom reference must give all four."""
    if sec["preset"] != "custom":
        sec.update(PRESETS[sec["preset"]]())
        return
    for key in ("offset", "amplitude", "omega", "phase"):
        if not sec[key]:
            raise ConfigError(f"reference.{key} is required with reference.preset = 'custom'")


def _start(v, ctx) -> dict:
    """The arm's initial state (plant.q0, plant.qd0; traced when a scenario draws them), where a
    blended reference starts."""
    return {"start": ctx.initial_state}


@config_class(FIELDS)
class ReferenceConfig:
    """The reference's static config: ``blend_time`` (its Field in :data:`FIELDS`)."""


def _make(sec: dict, ctx):
    cfg = ReferenceConfig.from_section(sec, ctx)
    if cfg.blend_time == 0:
        return sum_of_sines
    return functools.partial(blended, blend_time=float(cfg.blend_time))


KIND = Kind(fields=FIELDS, params_type=SumOfSinesParams, derive=_start, make=_make, finish=_finish,
            config=ReferenceConfig)
