"""Barrier-Lyapunov backstepping controller, Eq. (25)–(40), written as is physically right.

Step 1 (integral BLF, Eq. (28)–(33)).  With e = x1 − x_d and the stable form of ρ (Eq. (30)),
    w = k e / (k² − x_d x1),   ρ = k²/(k² − x_d x1) · artanh(w)/w,
which equals (k/2e) ln[(k + x1)(k − x_d) / ((k − x1)(k + x_d))] and tends to Eq. (31),
k²/(k² − x_d²), as e → 0 (the series 1 + w²/3 + w⁴/5 is used for |w| < 1e-3, so float32 keeps
full relative accuracy there).  The virtual control of Eq. (32) is
    α = −k1 e + (k² − x1²)/k² · ρ ẋ_d = −k1 e + (k² − x1²)/(k² − x_d x1) · artanh(w)/w · ẋ_d,
giving V̇1 = −Σ k1 k² e²/(k² − x1²) + Σ k² e z/(k² − x1²) with z = x2 − α (Eq. (25)).

Step 2 (Eq. (34)–(38)).  V2 = V1 + ½ zᵀ M z.  The torque
    τ = −k² e/(k² − x1²) − K z + C0(x1, x2) α + G0(x1) + M0(x1) α̇ − M0 d̂
(per-joint cross term k² e_i/(k² − x1i²), not a sum with ż; d̂ is at acceleration level and
is *subtracted*, since d enters Eq. (4) on the torque side; see docs/paper-notes.md) gives
V̇2 = −Σ k1 k² e²/(k² − x1²) − zᵀ K z (Eq. (41)) for the nominal model and exact d̂.
α̇ is exact: a JVP of α(x1, x_d, ẋ_d) along (x̂2, ẋ_d, ẍ_d).  x1 and x2 are the observer's
q̂ and q̂̇.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.controllers.common import nominal_model
from diffctrl.core import Component
from diffctrl.plants.common import RigidBodyModel
from diffctrl.spec import ControllerKind, Field, config_class

_TINY = 1e-6  # barrier guards: keep 1 − x1²/k² and 1 − |w| at least this (finite past a breach)


class BLFParams(NamedTuple):
    k_a: jax.Array  # (n,) barrier bound k_a of Eq. (27)
    k1: jax.Array  # (n,) virtual-control gain of Eq. (32) (not given in the paper)
    K: jax.Array  # (n,) diagonal of K in Eq. (38)
    model: Any  # nominal model params


# ----------------------------------------------------------------------------------------------
# Config section ``[controller]`` with kind = "blf" (registered in diffctrl.config.kinds): each field
# declared once, here; the static one is also BLFConfig's attribute.

FIELDS = {
    "kind": Field("str", "blf"),
    "k_a": Field("vec", 100.0, gt=0, tunable=True, unit="rad", doc="barrier bound, Eq. (27)"),
    "k1": Field("vec", 100.0, gt=0, tunable=True, unit="1/s", doc="virtual-control gain, Eq. (32)"),
    "K": Field("vec", 5.0, gt=0, tunable=True, unit="N·m·s/rad", doc="diag K, Eq. (38)"),
    "compensate_disturbance": Field("bool", True, doc="subtract M0 d̂ in Eq. (38)"),
}


@config_class(FIELDS)
class BLFConfig:
    """The controller's static config: compensate_disturbance (FIELDS), declared there once."""


def artanh_ratio(w):
    """artanh(w)/w, accurate near w = 0 (series) and finite-gradient everywhere."""
    small = jnp.abs(w) < 1e-3
    safe = jnp.where(small, 0.5, w)
    w2 = w * w
    return jnp.where(small, 1.0 + w2 / 3.0 + w2 * w2 / 5.0, jnp.arctanh(safe) / safe)


def rho(k_a, x1, xd):
    """ρ of Eq. (30) in its cancellation-free form (limit Eq. (31) at e = 0)."""
    k2 = k_a * k_a
    den = jnp.maximum(k2 - xd * x1, _TINY * k2)
    w = jnp.clip((x1 - xd) * k_a / den, -1.0 + _TINY, 1.0 - _TINY)
    return k2 / den * artanh_ratio(w)


def alpha(params: BLFParams, x1, xd, xd_dot):
    """Virtual control α of Eq. (32)."""
    k2 = params.k_a * params.k_a
    e = x1 - xd
    den1 = jnp.maximum(k2 - x1 * x1, _TINY * k2)
    return -params.k1 * e + den1 / k2 * rho(params.k_a, x1, xd) * xd_dot


def make_blf_controller(cfg: BLFConfig, model: RigidBodyModel) -> Component:
    def init(params: BLFParams):
        return ()

    def step(params: BLFParams, state, inputs):
        obs, ref = inputs.obs, inputs.ref
        x1, x2 = obs.q_hat, obs.qd_hat
        a, a_dot = jax.jvp(lambda x1_, xd_, xdd_: alpha(params, x1_, xd_, xdd_),
                           (x1, ref.xd, ref.xd_dot), (x2, ref.xd_dot, ref.xd_ddot))
        z = x2 - a
        k2 = params.k_a * params.k_a
        e = x1 - ref.xd
        cross = k2 * e / jnp.maximum(k2 - x1 * x1, _TINY * k2)
        M0, Ca, G0 = model.terms(params.model, x1, x2, a)
        acc = a_dot - obs.d_hat if cfg.compensate_disturbance else a_dot
        tau = -cross - params.K * z + Ca + G0 + M0 @ acc
        return state, tau

    return Component(init, step)


KIND = ControllerKind(
    fields=FIELDS, params_type=BLFParams, derive=nominal_model, bound="k_a", config=BLFConfig,
    make=lambda sec, ctx: make_blf_controller(BLFConfig.from_section(sec, ctx), ctx.model))
