"""PD control with gravity compensation (classical reference, no adaptation).

    τ = −K_p e − K_d ė + G0(q̂),   e = q̂ − x_d,

Takegaki & Arimoto, "A new feedback method for dynamic control of manipulators", J. Dyn. Sys.
Meas. Control 103(2), 1981 (global asymptotic stability for set points); used here as the
standard model-light tracking reference (Spong, Hutchinson & Vidyasagar, *Robot Modeling and
Control*, 2006, Ch. 8).  G0 is the nominal gravity; q̂, q̂̇ come from the state observer.  It has
no feed-forward of ẍ_d and no disturbance rejection, so its tracking error scales like
(unmodelled torque) / K_p.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax

from diffctrl.controllers.common import nominal_model
from diffctrl.core import Component
from diffctrl.plants.common import RigidBodyModel
from diffctrl.spec import ControllerKind, Field


class PDParams(NamedTuple):
    Kp: jax.Array  # (n,) N·m/rad
    Kd: jax.Array  # (n,) N·m·s/rad
    model: Any  # nominal model params


def make_pd_gravity_controller(model: RigidBodyModel) -> Component:
    def init(params: PDParams):
        return ()

    def step(params: PDParams, state, inputs):
        obs, ref = inputs.obs, inputs.ref
        e, e_dot = obs.q_hat - ref.xd, obs.qd_hat - ref.xd_dot
        tau = -params.Kp * e - params.Kd * e_dot + model.gravity(params.model, obs.q_hat)
        return state, tau

    return Component(init, step)


# Config section ``[controller]`` (registered in diffctrl.config.kinds).
FIELDS = {
    "kind": Field("str", "pd_gravity"),
    "Kp": Field("vec", 400.0, ge=0, doc="proportional gain, N·m/rad"),
    "Kd": Field("vec", 40.0, ge=0, doc="derivative gain, N·m·s/rad"),
}

KIND = ControllerKind(fields=FIELDS, params_type=PDParams, derive=nominal_model,
                      make=lambda sec, ctx: make_pd_gravity_controller(ctx.model))
