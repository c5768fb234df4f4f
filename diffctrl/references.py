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

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import timebase
from diffctrl.core import Reference
from diffctrl.errors import ConfigError
from diffctrl.spec import Field, Kind


class SumOfSinesParams(NamedTuple):
    offset: jax.Array  # (n,)
    amplitude: jax.Array  # (n, J)
    omega: jax.Array  # (n, J) rad/s
    phase: jax.Array  # (n, J) rad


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


def max_abs(p: SumOfSinesParams, horizon: float, n_samples: int = 20001) -> np.ndarray:
    """max_t |x_d,i(t)| over [0, horizon] on a fine grid (host-side, for config validation)."""
    t = np.linspace(0.0, horizon, n_samples)[:, None, None]
    a, w, ph = (np.asarray(x, np.float64) for x in (p.amplitude, p.omega, p.phase))
    xd = np.asarray(p.offset, np.float64) + np.sum(a * np.sin(w * t + ph), axis=-1)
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
}


def _finish(sec: dict):
    """A preset fills the coefficients; a custom reference must give all four."""
    if sec["preset"] != "custom":
        sec.update(PRESETS[sec["preset"]]())
        return
    for key in ("offset", "amplitude", "omega", "phase"):
        if not sec[key]:
            raise ConfigError(f"reference.{key} is required with reference.preset = 'custom'")


KIND = Kind(fields=FIELDS, params_type=SumOfSinesParams, make=lambda sec, ctx: sum_of_sines, finish=_finish)
