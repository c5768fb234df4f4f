"""Computed-torque (inverse-dynamics) control with the nominal model (classical reference).

    τ = M0(q̂) (ẍ_d − K_d ė − K_p e) + C0(q̂, q̂̇) q̂̇ + G0(q̂),   e = q̂ − x_d,

Spong, Hutchinson & Vidyasagar, *Robot Modeling and Control*, 2006, Ch. 8 (Luh, Walker & Paul
1980).  With the exact model the error obeys ë + K_d ė + K_p e = 0 (K_p = ω², K_d = 2ζω give
poles at −ω for ζ = 1); with the nominal model of Eq. (47) the residual is
M0⁻¹(d − ΔM q̈ − ΔC q̇ − ΔG), which this law does not reject.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax

from diffctrl.controllers.common import model_torque, nominal_model
from diffctrl.core import Component
from diffctrl.plants.common import RigidBodyModel
from diffctrl.spec import ControllerKind, Field


class ComputedTorqueParams(NamedTuple):
    Kp: jax.Array  # (n,) 1/s²
    Kd: jax.Array  # (n,) 1/s
    model: Any  # nominal model params


def make_computed_torque_controller(model: RigidBodyModel) -> Component:
    def init(params: ComputedTorqueParams):
        return ()

    def step(params: ComputedTorqueParams, state, inputs):
        obs, ref = inputs.obs, inputs.ref
        e, e_dot = obs.q_hat - ref.xd, obs.qd_hat - ref.xd_dot
        a = ref.xd_ddot - params.Kd * e_dot - params.Kp * e
        return state, model_torque(model, params.model, obs.q_hat, obs.qd_hat, obs.qd_hat, a)

    return Component(init, step)


# Config section ``[controller]`` (registered in diffctrl.config.kinds).
FIELDS = {
    "kind": Field("str", "computed_torque"),
    "Kp": Field("vec", 400.0, ge=0, doc="ω², 1/s²"),
    "Kd": Field("vec", 40.0, ge=0, doc="2ζω, 1/s"),
}

KIND = ControllerKind(fields=FIELDS, params_type=ComputedTorqueParams, derive=nominal_model,
                      make=lambda sec, ctx: make_computed_torque_controller(ctx.model))
