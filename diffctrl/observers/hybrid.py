"""The hybrid state/disturbance observer (section 3.1): the state observer of Eq. (11)/(52)
and the disturbance observer of Eq. (14)–(19)/(53), coupled online.

The paper's two-step iteration ("estimate the states under the given disturbance, then the
disturbance under the given states, repeat") is realised once per control step:

1. f = M0⁻¹(τ_{k−1} − C0(q̂, q̂̇) q̂̇ − G0(q̂)) from the nominal model;
2. the state observer advances with the latest d̂ (model input a = f + d̂);
3. the NDO advances with the latest velocity estimate q̂̇ and f, giving the new d̂.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.core import Component, ObserverOutput
from diffctrl.observers import levant, ndo
from diffctrl.plants.common import RigidBodyModel, solve_spd


class HybridParams(NamedTuple):
    levant: levant.LevantParams
    ndo: ndo.NDOParams
    model: Any  # nominal model params (what the observer believes about the arm)


class HybridState(NamedTuple):
    levant: levant.LevantState
    ndo: ndo.NDOState


@dataclasses.dataclass(frozen=True)
class HybridConfig:
    dt: float
    smooth: bool = False  # tanh(x/eps) instead of sign(x) (gradient work)
    use_ndo: bool = True  # False: state observer only, d̂ = 0
    model_input: bool = True  # state observer driven by f + d̂ (False: the plain (52) form)
    sample_every: int = 1
    aligned: bool = False  # estimates for t_k, not the one-step prediction (see levant.py)


def make_hybrid_observer(cfg: HybridConfig, model: RigidBodyModel) -> Component:
    lcfg = levant.LevantConfig(dt=cfg.dt, smooth=cfg.smooth, sample_every=cfg.sample_every,
                               aligned=cfg.aligned)

    def init(params: HybridParams, y0) -> HybridState:
        ls = levant.init(params.levant, y0)
        return HybridState(levant=ls, ndo=ndo.init(params.ndo, ls.z1))

    def step(params: HybridParams, state: HybridState, inputs):
        q_hat, qd_hat = state.levant.z0, state.levant.z1
        M0, Cqd, G0 = model.terms(params.model, q_hat, qd_hat, qd_hat)
        f = solve_spd(M0, inputs.tau - Cqd - G0)
        if cfg.use_ndo:
            d_hat = ndo.estimate(params.ndo, state.ndo, qd_hat)
        else:
            d_hat = jnp.zeros_like(f)
        a = f + d_hat if cfg.model_input else jnp.zeros_like(f)
        ls, (q_new, qd_new, qdd_new) = levant.step(lcfg, params.levant, state.levant, inputs.y, a,
                                                    inputs.fresh)
        if cfg.use_ndo:
            ns, d_new = ndo.step(cfg.dt, params.ndo, state.ndo, qd_new, f)
        else:
            ns, d_new = state.ndo, d_hat
        out = ObserverOutput(q_hat=q_new, qd_hat=qd_new, qdd_hat=qdd_new, d_hat=d_new, f=f)
        return HybridState(levant=ls, ndo=ns), out

    return Component(init, step)
