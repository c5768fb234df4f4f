"""The hybrid state/disturbance observer (section 3.1): the state observer of Eq. (11)/(52)
and the disturbance observer of Eq. (14)–(19)/(53), coupled online.

The paper's two-step iteration ("estimate the states under the given disturbance, then the
disturbance under the given states, repeat") is realised once per control step:

1. f = M0⁻¹(τ_{k−1} − C0(q̂, q̂̇) q̂̇ − G0(q̂)) from the nominal model and the estimates at t_k;
2. the state observer advances with the latest d̂ (model input a = f + d̂) and y_k;
3. the NDO advances over the same step with q̂̇ and f at t_k.

The output (``aligned=True``, the default) is the estimate *at t_k* (q̂, q̂̇, q̂̈ = z2 + a, d̂);
the state after the step is the estimate at t_{k+1}.  ``aligned=False`` hands over that
one-step prediction instead: compared with x_d(t_k) it is a systematic dt·q̇ error (0.01° on
the paper case at dt = 1e-4), but at coarse rates (100 Hz control, 20 Hz sampling) its phase
lead is what keeps the loop stable with the gains of ``diffctrl/configs/jaka_paper.toml``.

``discretization="implicit"`` (:mod:`diffctrl.observers.levant_implicit`, Eq. (I1)–(I4)) shifts
the step by one: the state is the estimate at t_{k−1}, and step k

1. f_{k−1} = M0⁻¹(τ_{k−1} − C0 q̂̇ − G0) at the estimates of t_{k−1}: τ_{k−1} is the torque that
   acted over [t_{k−1}, t_k], so model and torque refer to the same interval (no one-step lag);
2. advances the implicit differentiator over [t_{k−1}, t_k] with a = f_{k−1} + d̂_{k−1} and the
   sample y_k, and the NDO with q̂̇ and f at t_{k−1};
3. outputs the estimates at t_k, which already use y_k (``aligned=False``: their one-step
   Taylor prediction for t_{k+1}).

``discretization="kalman"`` (:mod:`diffctrl.observers.kalman`, Eq. (K1)–(K8)) replaces both the
differentiator and the NDO by one multi-rate Kalman filter on [q, q̇, d] per joint, its gain the
steady-state gain of the *sampled* system (designed for the sampling period), with the implicit
form's timing (state at t_{k−1}; the estimate at t_k uses y_k); it reads ``kf_order``, ``kf_q``,
``kf_r``, ``aligned``, ``model_input``, ``use_ndo`` (false: d̂ = 0 to the controller) and none of
the Levant/NDO gains.

``ndo_discretization`` picks the NDO step of Eq. (19): "euler", "implicit" or "exact"
(:mod:`diffctrl.observers.ndo`).  ``smooth`` applies to the explicit form only.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from diffctrl.core import Component, ObserverOutput
from diffctrl.observers import kalman, levant, levant_implicit, ndo
from diffctrl.plants.common import RigidBodyModel, solve_spd
from diffctrl.spec import Field, Kind, config_class


DISCRETIZATIONS = ("explicit", "implicit", "kalman")  # the state observer's time stepping


class HybridParams(NamedTuple):
    levant: levant.LevantParams
    ndo: ndo.NDOParams
    kalman: kalman.KalmanParams  # read by discretization = "kalman" only
    model: Any  # nominal model params (what the observer believes about the arm)


class HybridState(NamedTuple):
    levant: levant.LevantState
    ndo: ndo.NDOState


# ----------------------------------------------------------------------------------------------
# Config section ``[observer]`` (registered in diffctrl.config.kinds): each field declared once, here;
# the static ones are also the attributes of HybridConfig.

FIELDS = {
    "l1": Field("vec", 10.0, gt=0, tunable=True, param="levant.l1", doc="Eq. (52)"),
    "l2": Field("vec", 15.0, gt=0, tunable=True, param="levant.l2"),
    "l3": Field("vec", 15.0, gt=0, tunable=True, param="levant.l3"),
    "lipschitz": Field("vec", 100.0, gt=0, param="levant.lipschitz", unit="rad/s³",
                       doc="L of the Lipschitz scaling"),
    "ndo_c1": Field("vec", 40.0, gt=0, tunable=True, param="ndo.c1", doc="Eq. (53)"),
    "ndo_c2": Field("vec", 400.0, gt=0, tunable=True, param="ndo.c2"),
    "use_ndo": Field("bool", True, doc="false: state observer only, d̂ = 0"),
    "model_input": Field("bool", True, doc="state observer driven by f + d̂ (false: the plain (52) form)"),
    "smooth": levant.FIELDS["smooth"],  # the explicit differentiator's (LevantConfig's), declared there
    "eps": Field("float", 1e-2, gt=0, param="levant.eps", unit="s", doc="smoothing time scale, smooth = true only"),
    "aligned": Field("bool", True, doc="controller gets the estimate at t_k (false: the prediction for t_k+1)"),
    "discretization": Field("str", "explicit", choices=DISCRETIZATIONS,
                            doc="state observer: explicit (Livne-Levant Euler), implicit (chattering-free; smooth "
                                "ignored) or kalman (multi-rate Kalman filter on [q, qd, d], gain designed for the "
                                "sampling period; replaces the NDO too)"),
    "ndo_discretization": Field("str", "euler", choices=ndo.DISCRETIZATIONS, doc="NDO Eq. (19) step"),
    # discretization = "kalman" (diffctrl/observers/kalman.py); bandwidth ~ (kf_q / kf_r^2)^(1/(2 kf_order + 4)) rad/s
    "kf_order": Field("int", 1, ge=1, le=2, doc="kalman: disturbance model (K2), 1 random walk (d' = w) or "
                                                "2 integrated random walk (d'' = w)"),
    "kf_q": Field("vec", 1.0, gt=0, le=1e12, param="kalman.q", unit="rad^2/s^(2 kf_order + 3)",
                  doc="kalman: intensity of the disturbance's driving noise w (K2)"),
    "kf_r": Field("vec", 1e-4, gt=0, le=1.0, param="kalman.r", unit="rad",
                  doc="kalman: standard deviation of the position measurement noise (K3)"),
    "kf_coulomb": Field("vec", 0.0, ge=0, param="kalman.coulomb", unit="N·m",
                        doc="kalman: Coulomb friction in the filter's model, kf_coulomb tanh(qd / kf_coulomb_vel) "
                            "(K1'; 0: none, the paper's nominal model)"),
    "kf_coulomb_vel": Field("float", 0.01, gt=0, param="kalman.coulomb_vel", unit="rad/s",
                            doc="kalman: the tanh width of kf_coulomb"),
}


@config_class(FIELDS)
class HybridConfig:
    """The observer's static config: the loop's rates (no defaults: ``run.dt`` and
    ``run.sample_every`` from the BuildContext, or what a hand-built one states) plus the static
    fields of FIELDS (smooth, use_ndo, model_input, aligned, discretization, ndo_discretization,
    kf_order), declared there once."""

    dt: float
    sample_every: int


def make_hybrid_observer(cfg: HybridConfig, model: RigidBodyModel) -> Component:
    if cfg.discretization == "implicit":
        return _make_implicit(cfg, model)
    if cfg.discretization == "kalman":
        return _make_kalman(cfg, model)
    ndo_step = ndo.make_step(cfg.ndo_discretization)
    lcfg = levant.LevantConfig(dt=cfg.dt, smooth=cfg.smooth, sample_every=cfg.sample_every)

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
        ls, pred = levant.step(lcfg, params.levant, state.levant, inputs.y, a, inputs.fresh)
        ns = ndo_step(cfg.dt, params.ndo, state.ndo, qd_hat, f) if cfg.use_ndo else state.ndo
        if cfg.aligned:  # the estimates at t_k; the state has advanced to t_{k+1}
            out = ObserverOutput(q_hat=q_hat, qd_hat=qd_hat, qdd_hat=state.levant.z2 + a, d_hat=d_hat, f=f)
        else:  # the one-step prediction for t_{k+1} (a phase lead at coarse rates)
            d_next = ndo.estimate(params.ndo, ns, pred[1]) if cfg.use_ndo else d_hat
            out = ObserverOutput(q_hat=pred[0], qd_hat=pred[1], qdd_hat=pred[2], d_hat=d_next, f=f)
        return HybridState(levant=ls, ndo=ns), out

    return Component(init, step)


def _make_implicit(cfg: HybridConfig, model: RigidBodyModel) -> Component:
    """The hybrid observer around the implicit differentiator (module docstring, steps 1–3)."""
    icfg = levant_implicit.ImplicitConfig(dt=cfg.dt, sample_every=cfg.sample_every)
    ndo_step = ndo.make_step(cfg.ndo_discretization)

    def init(params: HybridParams, y0) -> HybridState:
        ls = levant_implicit.init(params.levant, y0, cfg.sample_every)
        return HybridState(levant=ls, ndo=ndo.init(params.ndo, levant_implicit.outputs(icfg, ls)[1]))

    def step(params: HybridParams, state: HybridState, inputs):
        q_hat, qd_hat, _ = levant_implicit.outputs(icfg, state.levant)  # at t_{k-1}
        M0, Cqd, G0 = model.terms(params.model, q_hat, qd_hat, qd_hat)
        f = solve_spd(M0, inputs.tau - Cqd - G0)
        d_hat = ndo.estimate(params.ndo, state.ndo, qd_hat) if cfg.use_ndo else jnp.zeros_like(f)
        a = f + d_hat if cfg.model_input else jnp.zeros_like(f)
        ls, (q1, qd1, qdd1) = levant_implicit.step(icfg, params.levant, state.levant, inputs.y, a, inputs.fresh)
        ns = ndo_step(cfg.dt, params.ndo, state.ndo, qd_hat, f, qd1) if cfg.use_ndo else state.ndo
        d1 = ndo.estimate(params.ndo, ns, qd1) if cfg.use_ndo else d_hat
        if cfg.aligned:  # the estimates at t_k
            out = ObserverOutput(q_hat=q1, qd_hat=qd1, qdd_hat=qdd1, d_hat=d1, f=f)
        else:  # their one-step prediction for t_{k+1}
            h = cfg.dt
            out = ObserverOutput(q_hat=q1 + h * qd1 + 0.5 * h * h * qdd1, qd_hat=qd1 + h * qdd1,
                                 qdd_hat=qdd1, d_hat=d1, f=f)
        return HybridState(levant=ls, ndo=ns), out

    return Component(init, step)


def _make_kalman(cfg: HybridConfig, model: RigidBodyModel) -> Component:
    """The multi-rate Kalman observer (:mod:`diffctrl.observers.kalman`, timing in its docstring)."""
    h, S, dim = cfg.dt, cfg.sample_every, cfg.kf_order + 2

    def init(params: HybridParams, y0) -> kalman.KalmanState:
        return kalman.init(y0, cfg.kf_order)

    def step(params: HybridParams, state: kalman.KalmanState, inputs):
        x = state.x  # the estimate at t_{k-1}
        q_hat, qd_hat = x[:, 0], x[:, 1]
        M0, Cqd, G0 = model.terms(params.model, q_hat, qd_hat, qd_hat)
        f = solve_spd(M0, inputs.tau - Cqd - G0) if cfg.model_input else jnp.zeros_like(q_hat)  # (K1), τ_{k-1}
        kp = params.kalman
        fric = (-solve_spd(M0, kp.coulomb * jnp.tanh(qd_hat / kp.coulomb_vel)) if cfg.model_input
                else jnp.zeros_like(f))  # (K1'), 0 with kf_coulomb = 0
        fm = f + fric
        K = kalman.steady_gain(kp, S * h, dim)  # (K5)-(K8), for the sampling period
        x = kalman.correct(K, kalman.predict(h, x, fm), inputs.y, inputs.fresh)  # (K4), (K5): the estimate at t_k
        out_x = x if cfg.aligned else kalman.predict(h, x, fm)  # aligned = false: the prediction for t_{k+1}
        d = out_x[:, 2] + fric if cfg.use_ndo else jnp.zeros_like(f)
        out = ObserverOutput(q_hat=out_x[:, 0], qd_hat=out_x[:, 1], qdd_hat=fm + out_x[:, 2], d_hat=d, f=f)
        return kalman.KalmanState(x=x), out

    return Component(init, step)


KIND = Kind(fields=FIELDS, params_type=HybridParams, derive=lambda v, ctx: {"model": ctx.nominal}, config=HybridConfig,
            make=lambda sec, ctx: make_hybrid_observer(HybridConfig.from_section(sec, ctx), ctx.model))
