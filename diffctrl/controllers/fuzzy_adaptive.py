"""Adaptive fuzzy control: a fuzzy logic system per joint with Gaussian memberships and adaptive
consequent parameters, on top of the nominal model and the filtered tracking error.

Per joint i, a fuzzy logic system with singleton consequents (zero-order Takagi–Sugeno), product
inference, singleton fuzzifier and centre-average defuzzifier over the joint's own states x_i = (q̂_i, q̂̇_i) (Wang, *Adaptive Fuzzy
Systems and Control*, 1994; Wang & Mendel, IEEE TNN 3(5), 1992):

    μ_A^k(x) = exp(−½ ((x − c_k) / b)²),  k = 1..m per input  (m² rules "IF q_i is A^k AND q̇_i
    is B^l THEN F_i is θ_i,kl"),
    ξ_kl(x_i) = μ_A^k(q̂_i) μ_B^l(q̂̇_i) / Σ_kl μ_A^k μ_B^l   (fuzzy basis functions),
    F̂_i = θ_iᵀ ξ(x_i),

which compensates the joint's unmodelled torque in

    τ = M0 q̈_r + C0 q̇_r + G0 + F̂ − K_D s,        s = ė + Λ e, q̇_r = ẋ_d − Λ e,
    θ̇_i = −γ ξ(x_i) s_i,   projected onto the box |θ_i,kl| ≤ theta_max

(Wang, "Stable adaptive fuzzy control of nonlinear systems", IEEE Trans. Fuzzy Systems 1(2),
1993; the per-joint fuzzy compensator on a nominal model is the common manipulator form, e.g.
J. Liu, *Intelligent Control Design and MATLAB Simulation*, 2018).  With V = ½ sᵀ M s +
Σ_i ‖θ̃_i‖²/(2γ), V̇ = −sᵀ K_D s + sᵀ ε (ε the approximation error).  Wang projects θ_i onto a
ball; a box is used here because, ξ being a partition of unity, it bounds the compensation
itself, |F̂_i| ≤ theta_max (default 50 N·m, the actuator limit: more cannot be applied), where a
ball of that radius would also cap the sum of squares over the m² rules.  Discrete time:
explicit Euler, then clipping (the Euclidean projection onto the box).
gamma = 0 switches adaptation off (F̂ = 0: the nominal Slotine–Li law without adaptation).

Where it differs from :mod:`nn_adaptive`: normalised basis (a partition of unity, so F̂ stays
within the range of the consequents), one small rule base per joint on that joint's states
(m² rules rather than m^(2n)), projection instead of a leakage modification.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.controllers.common import GAIN_ON_S, LAM, grid_centers, grid_spacing, model_torque, tracking
from diffctrl.core import Component
from diffctrl.plants.common import RigidBodyModel
from diffctrl.spec import ControllerKind, Field, config_class


class FuzzyParams(NamedTuple):
    lam: jax.Array  # (n,) Λ, 1/s
    K_D: jax.Array  # (n,) N·m·s/rad
    gamma: jax.Array  # () adaptation gain
    theta_max: jax.Array  # () bound on every consequent |θ_i,kl| (hence on |F̂_i|), N·m
    centers: jax.Array  # (n, m², 2) rule centres over (q_i, q̇_i)
    widths: jax.Array  # (n, 2) membership widths
    model: Any  # nominal model params


class FuzzyState(NamedTuple):
    theta: jax.Array  # (n, m²) consequent parameters


# Config section ``[controller]`` (registered in diffctrl.config.kinds): each field declared once, here;
# the static one (memberships) is also FuzzyConfig's attribute.
FIELDS = {
    "kind": Field("str", "fuzzy_adaptive"),
    "lam": LAM,
    "K_D": GAIN_ON_S,
    "gamma": Field("float", 100.0, ge=0, doc="adaptation gain; 0 = off"),
    "theta_max": Field("float", 50.0, gt=0, unit="N·m", doc="bound on each consequent (so on |F̂_i|)"),
    "memberships": Field("int", 5, gt=0, doc="Gaussian memberships per input (m² rules per joint)"),
    "q_span": Field("vec", 3.0, gt=0, unit="rad", param=None, doc="membership centres cover q_i in [-span, span]"),
    "qd_span": Field("vec", 3.0, gt=0, unit="rad/s", param=None, doc="... and q̇_i in [-span, span]"),
    "width": Field("float", 1.0, gt=0, param=None, doc="membership width in units of the centre spacing"),
}


@config_class(FIELDS)
class FuzzyConfig:
    """The controller's static config: the control period plus memberships (FIELDS), declared
    there once."""

    dt: float

    @property
    def n_rules(self) -> int:
        """m² rules per joint."""
        return self.memberships ** 2


def fuzzy_basis(params: FuzzyParams, q, qd):
    """ξ(x_i) per joint, (n, m²); each row sums to 1.

    The product of Gaussian memberships is exp of a sum, so the normalisation is a softmax of the
    log-memberships: exact, and never 0/0 far from every centre (where each μ underflows).
    """
    x = jnp.stack([q, qd], axis=-1)  # (n, 2)
    u = (x[:, None, :] - params.centers) / params.widths[:, None, :]
    return jax.nn.softmax(-0.5 * jnp.sum(u * u, axis=-1), axis=-1)


def make_fuzzy_adaptive_controller(cfg: FuzzyConfig, model: RigidBodyModel) -> Component:
    def init(params: FuzzyParams) -> FuzzyState:
        return FuzzyState(theta=jnp.zeros((params.lam.shape[0], cfg.n_rules), params.lam.dtype))

    def step(params: FuzzyParams, state: FuzzyState, inputs):
        q, qd = inputs.obs.q_hat, inputs.obs.qd_hat
        tr = tracking(inputs, params.lam)
        xi = fuzzy_basis(params, q, qd)
        F_hat = jnp.sum(state.theta * xi, axis=-1)
        tau = model_torque(model, params.model, q, qd, tr.qd_r, tr.qdd_r) + F_hat - params.K_D * tr.s
        theta = state.theta - cfg.dt * params.gamma * xi * tr.s[:, None]
        return FuzzyState(theta=jnp.clip(theta, -params.theta_max, params.theta_max)), tau

    return Component(init, step)


def _derive(v, ctx) -> dict:
    """Rule centres and membership widths from the spans; the nominal model."""
    m = ctx.cfg["controller"]["memberships"]
    spans = jnp.stack([v["q_span"], v["qd_span"]], axis=-1)  # (n, 2)
    centers = jnp.stack([grid_centers(list(sp), m) for sp in spans])
    widths = jnp.stack([grid_spacing(list(sp), m) for sp in spans]) * v["width"]
    return {"centers": centers, "widths": widths, "model": ctx.nominal}


KIND = ControllerKind(
    fields=FIELDS, params_type=FuzzyParams, derive=_derive, config=FuzzyConfig,
    make=lambda sec, ctx: make_fuzzy_adaptive_controller(FuzzyConfig.from_section(sec, ctx), ctx.model))
