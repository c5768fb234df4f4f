"""Robust adaptive control: Slotine–Li parameter adaptation on the arm's regressor plus a
boundary-layer robust term for the bounded disturbance.

With e = q̂ − x_d, Λ = diag(lam), q̇_r = ẋ_d − Λ e, q̈_r = ẍ_d − Λ ė, s = ė + Λ e
(:func:`diffctrl.controllers.common.tracking`) and the arm linear in θ,
Y(q, q̇, q̇_r, q̈_r) θ = M(q) q̈_r + C(q, q̇) q̇_r + G(q):

    τ  = Y θ̂ − K_D s − k_s sat(s / φ)                                  (control)
    θ̂̇  = Proj_Θ(−Γ Yᵀ s)                                              (adaptation)

* Slotine & Li, "On the adaptive control of robot manipulators", Int. J. Robotics Research
  6(3), 1987: with d = 0, V = ½ sᵀ M s + ½ θ̃ᵀ Γ⁻¹ θ̃ (θ̃ = θ̂ − θ) gives V̇ = −sᵀ K_D s, using the
  skew-symmetry of Ṁ − 2C.
* Robust term for the bounded disturbance |d_i| ≤ k_s,i (Slotine & Li, *Applied Nonlinear
  Control*, 1991, Ch. 7 (boundary layer) and Ch. 9 (robots)): the sign term with a boundary
  layer φ keeps the torque continuous; outside the layer sᵢ dᵢ − k_s |sᵢ| ≤ 0; inside, s
  converges to O(φ).
* Projection onto a box Θ around the nominal θ0, θ0,i (1 ± theta_bound), which keeps θ̂
  bounded whatever d does (Ioannou & Sun, *Robust Adaptive Control*, 1996, Ch. 8).  Discrete
  time: explicit Euler, then clipping, which is the exact Γ⁻¹-weighted projection onto a box
  for diagonal Γ.

Γ = gamma · diag(θ0²): the same relative adaptation rate for parameters of different units
(d(θ̂_i/θ0,i)/dt = −gamma (Y_i θ0,i)ᵀ s).  gamma = 0 switches adaptation off (θ̂ = θ0).

The regressor depends on the plant: each plant kind that is linear in its parameters declares
(θ(params), Y) (``PlantKind.regressor``), handed over as ``ctx.regressor``.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.controllers.common import GAIN_ON_S, LAM, sat, tracking
from diffctrl.core import Component
from diffctrl.errors import ConfigError
from diffctrl.spec import ControllerKind, Field, config_class


class RobustAdaptiveParams(NamedTuple):
    lam: jax.Array  # (n,) Λ, 1/s
    K_D: jax.Array  # (n,) N·m·s/rad
    gamma: jax.Array  # () relative adaptation gain (Γ = gamma diag(θ0²))
    k_s: jax.Array  # (n,) robust gain, N·m (a bound on |d_i|)
    phi: jax.Array  # (n,) boundary-layer width, rad/s
    theta_bound: jax.Array  # () θ̂_i ∈ θ0,i [1 − theta_bound, 1 + theta_bound]
    theta0: jax.Array  # (p,) nominal θ (initial estimate, centre of the box)


class RobustAdaptiveState(NamedTuple):
    theta_hat: jax.Array  # (p,)


# Config section ``[controller]`` (registered in diffctrl.config.kinds): each field declared once, here.
FIELDS = {
    "kind": Field("str", "robust_adaptive"),
    "lam": LAM,
    "K_D": GAIN_ON_S,
    "gamma": Field("float", 1.0, ge=0, doc="relative adaptation gain; 0 = off"),
    "k_s": Field("vec", 12.0, ge=0, unit="N·m", doc="robust gain (disturbance bound)"),
    "phi": Field("vec", 0.05, gt=0, unit="rad/s", doc="boundary layer on s"),
    "theta_bound": Field("float", 0.5, ge=0, doc="projection box half-width, relative to θ0"),
}


@config_class(FIELDS)
class RobustAdaptiveConfig:
    """The controller's static config (it has no static field of its own)."""

    dt: float  # control period (the adaptation law is integrated with it)


def bounds(params: RobustAdaptiveParams):
    """The box Θ = {θ: lo <= θ <= hi} (ordered also for negative θ0)."""
    a = params.theta0 * (1.0 - params.theta_bound)
    b = params.theta0 * (1.0 + params.theta_bound)
    return jnp.minimum(a, b), jnp.maximum(a, b)


def make_robust_adaptive_controller(cfg: RobustAdaptiveConfig, regressor: Callable) -> Component:
    def init(params: RobustAdaptiveParams) -> RobustAdaptiveState:
        return RobustAdaptiveState(theta_hat=params.theta0)

    def step(params: RobustAdaptiveParams, state: RobustAdaptiveState, inputs):
        tr = tracking(inputs, params.lam)
        Y = regressor(inputs.obs.q_hat, inputs.obs.qd_hat, tr.qd_r, tr.qdd_r)
        tau = Y @ state.theta_hat - params.K_D * tr.s - params.k_s * sat(tr.s / params.phi)
        Gamma = params.gamma * params.theta0 * params.theta0
        lo, hi = bounds(params)
        theta = jnp.clip(state.theta_hat - cfg.dt * Gamma * (Y.T @ tr.s), lo, hi)
        return RobustAdaptiveState(theta_hat=theta), tau

    return Component(init, step)


def regressor_pair(ctx) -> tuple[Callable, Callable]:
    """The plant's (θ(nominal), Y) from the build context; a ConfigError if it has none."""
    if ctx.regressor is None:
        raise ConfigError(f"controller.kind = 'robust_adaptive' needs a regressor for plant.kind = "
                          f"{ctx.cfg['plant']['kind']!r} (its plant kind declares none)")
    return ctx.regressor


KIND = ControllerKind(
    fields=FIELDS, params_type=RobustAdaptiveParams,
    derive=lambda v, ctx: {"theta0": regressor_pair(ctx)[0](ctx.nominal).astype(ctx.dtype)},
    config=RobustAdaptiveConfig,
    make=lambda sec, ctx: make_robust_adaptive_controller(RobustAdaptiveConfig.from_section(sec, ctx),
                                                          regressor_pair(ctx)[1]))
