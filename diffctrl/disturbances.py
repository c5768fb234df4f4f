"""External disturbance τ_d(t) (Eq. (48)) in a general form; uncertainty of Eq. (47) lives in
the plant (a relative scale of the true model), measurement noise in the loop.

τ_d,i(t) = A_i (1 − exp(−β t)) sin(ω_i t + φ_i)

Eq. (48) is A = (10, 10) N·m, β = 0.28 1/s, ω = (0.5π, 0.5π) rad/s, φ = (0, π/2) (the second
joint's cos written as a phase-shifted sin).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffctrl import timebase
from diffctrl.spec import Field, Kind


class DisturbanceParams(NamedTuple):
    amplitude: jax.Array  # (n,) N·m
    rise_rate: jax.Array  # () 1/s, the β of the (1 − exp(−β t)) envelope
    omega: jax.Array  # (n,) rad/s
    phase: jax.Array  # (n,) rad


def external_torque(p: DisturbanceParams, t) -> jax.Array:
    """τ_d(t) of Eq. (48), shape (n,); t a float or an exact :class:`~diffctrl.timebase.Time`
    (then the phase is reduced mod 2π exactly, see :func:`diffctrl.timebase.phase`)."""
    t_val = t.value if isinstance(t, timebase.Time) else t
    return p.amplitude * (1.0 - jnp.exp(-p.rise_rate * t_val)) * jnp.sin(timebase.phase(p.omega, t, p.phase))


# Config section ``[disturbance]`` (registered in diffctrl.config.kinds; the plant carries it).
FIELDS = {
    "amplitude": Field("vec", [10.0, 10.0], unit="N·m", doc="A of Eq. (48)"),
    "rise_rate": Field("float", 0.28, ge=0, unit="1/s", doc="β of Eq. (48)"),
    "omega": Field("vec", [0.5 * math.pi] * 2, unit="rad/s"),
    "phase": Field("vec", [0.0, 0.5 * math.pi], unit="rad"),
}

KIND = Kind(fields=FIELDS, params_type=DisturbanceParams)
