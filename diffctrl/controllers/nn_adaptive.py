"""RBF neural-network adaptive control with the filtered tracking error and e-/σ-modification.

With s = ė + Λ e, q̇_r = ẋ_d − Λ e, q̈_r = ẍ_d − Λ ė (:func:`diffctrl.controllers.common.tracking`)
and a Gaussian RBF network over the joint states z = [q̂, q̂̇] (2n inputs),

    φ_j(z) = exp(−½ Σ_i ((z_i − c_ji) / b_i)²),   j = 1..N   (centres on a grid),
    τ  = τ0 + Ŵᵀ φ(z) − K_v s,      τ0 = M0 q̈_r + C0 q̇_r + G0  (or 0, see below),
    Ŵ̇  = −F φ sᵀ − κ F ‖s‖ Ŵ      (e-modification)   or   − κ F Ŵ   (σ-modification),

Lewis, Yeşildirek & Liu, "Multilayer neural-net robot controller with guaranteed tracking
performance", IEEE Trans. Neural Networks 7(2), 1996 (one-layer / RBF case: Lewis, Jagannathan &
Yeşildirek, *Neural Network Control of Robot Manipulators and Nonlinear Systems*, 1999;
Ge, Lee & Harris, *Adaptive Neural Network Control of Robotic Manipulators*, 1998).  The network
learns the part of M q̈_r + C q̇_r + G − d that τ0 does not supply; with V = ½ sᵀ M s +
½ tr(W̃ᵀ F⁻¹ W̃) the modification term keeps s and Ŵ uniformly ultimately bounded (e-modification:
Narendra & Annaswamy, IEEE TAC 32(2), 1987; σ-modification: Ioannou & Kokotović, 1984).
F = gamma · I; gamma = 0 switches learning off (Ŵ = 0).

``model_feedforward = true`` (default) gives the network the nominal model τ0 as a known part, as
every other method here has M0, C0, G0 (the "NN compensation of a nominal model" form of Ge et
al. 1998); ``false`` is the model-free controller of Lewis et al., where Ŵᵀφ learns all of it.

Discrete time: Ŵ⁺ = Proj((Ŵ − dt F φ sᵀ) / (1 + dt · leak)), the leakage implicit (so it never
overshoots), then the projection onto ‖Ŵ‖_F ≤ w_max (a hard bound on top of the modification,
needed because the 2 rad initial error of the paper case drives ‖s‖ far outside the region where
the continuous-time UUB argument is quantitative).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.controllers.common import (GAIN_ON_S, LAM, gaussian, grid_centers, grid_spacing, leaky_step, model_torque,
                                         project_ball, tracking)
from diffctrl.core import Component
from diffctrl.plants.common import RigidBodyModel
from diffctrl.spec import ControllerKind, Field, config_class

MODIFICATIONS = ("e", "sigma")


class NNParams(NamedTuple):
    lam: jax.Array  # (n,) Λ, 1/s
    K_v: jax.Array  # (n,) N·m·s/rad
    gamma: jax.Array  # () learning rate F = gamma I
    kappa: jax.Array  # () e-/σ-modification gain
    w_max: jax.Array  # () bound on ‖Ŵ‖_F
    centers: jax.Array  # (N, 2n) RBF centres over [q, q̇]
    widths: jax.Array  # (2n,) RBF widths b_i
    model: Any  # nominal model params


class NNState(NamedTuple):
    W: jax.Array  # (N, n) output weights Ŵ


# Config section ``[controller]`` (registered in diffctrl.config.kinds): each field declared once, here;
# the static ones are also the attributes of NNConfig.
FIELDS = {
    "kind": Field("str", "nn_adaptive"),
    "lam": LAM,
    "K_v": GAIN_ON_S,
    "gamma": Field("float", 100.0, ge=0, doc="learning rate F = gamma I; 0 = off"),
    "kappa": Field("float", 0.01, ge=0, doc="e-/σ-modification gain"),
    "modification": Field("str", "e", choices=MODIFICATIONS),
    "w_max": Field("float", 100.0, gt=0, doc="projection bound on ‖Ŵ‖_F"),
    "centers": Field("int", 5, gt=0, doc="centres per input on the grid (N = centers^(2n))"),
    "q_span": Field("vec", 3.0, gt=0, unit="rad", param=None, doc="grid covers q_i in [-span, span]"),
    "qd_span": Field("vec", 3.0, gt=0, unit="rad/s", param=None, doc="grid covers q̇_i in [-span, span]"),
    "width": Field("float", 1.0, gt=0, param=None, doc="RBF width b_i in units of the grid spacing"),
    "model_feedforward": Field("bool", True, doc="add the nominal M0 q̈_r + C0 q̇_r + G0"),
}


@config_class(FIELDS)
class NNConfig:
    """The controller's static config: the control period and joints plus the static fields of
    FIELDS (modification, centers, model_feedforward), declared there once."""

    dt: float
    n: int  # joints: the network has 2n inputs

    @property
    def n_basis(self) -> int:
        """N = centers^(2n) RBFs on the grid."""
        return self.centers ** (2 * self.n)


def basis(params: NNParams, q, qd):
    """φ(z) at z = [q, q̇], (N,)."""
    return gaussian(jnp.concatenate([q, qd]), params.centers, params.widths)


def make_nn_adaptive_controller(cfg: NNConfig, model: RigidBodyModel) -> Component:
    def init(params: NNParams) -> NNState:
        return NNState(W=jnp.zeros((cfg.n_basis, params.lam.shape[0]), params.lam.dtype))

    def step(params: NNParams, state: NNState, inputs):
        q, qd = inputs.obs.q_hat, inputs.obs.qd_hat
        tr = tracking(inputs, params.lam)
        phi = basis(params, q, qd)
        tau = state.W.T @ phi - params.K_v * tr.s
        if cfg.model_feedforward:
            tau = tau + model_torque(model, params.model, q, qd, tr.qd_r, tr.qdd_r)
        s_norm = jnp.sqrt(jnp.sum(tr.s * tr.s) + 1e-30)
        leak = params.gamma * params.kappa * (s_norm if cfg.modification == "e" else 1.0)
        W = leaky_step(state.W, -params.gamma * jnp.outer(phi, tr.s), leak, cfg.dt)
        return NNState(W=project_ball(W, params.w_max)), tau

    return Component(init, step)


def _derive(v, ctx) -> dict:
    """RBF centres and widths from the spans; the nominal model."""
    count = ctx.cfg["controller"]["centers"]
    spans = [*v["q_span"], *v["qd_span"]]
    return {"centers": grid_centers(spans, count), "widths": grid_spacing(spans, count) * v["width"],
            "model": ctx.nominal}


KIND = ControllerKind(fields=FIELDS, params_type=NNParams, derive=_derive, config=NNConfig,
                      make=lambda sec, ctx: make_nn_adaptive_controller(NNConfig.from_section(sec, ctx), ctx.model))
