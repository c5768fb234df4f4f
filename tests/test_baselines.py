"""Baseline controllers: regressor identity, physics of the classical laws, bounded and finite
adaptation under adversarial inputs, and that adaptation really lowers the error on the paper case."""
from __future__ import annotations

import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config, core, metrics as metrics_lib
from diffctrl.controllers import common as ccommon
from diffctrl.controllers import fuzzy_adaptive, nn_adaptive, robust_adaptive
from diffctrl import compare, runner
from diffctrl.plants import two_link

ADAPTIVE = ("nn_adaptive", "robust_adaptive", "fuzzy_adaptive")
KINDS = ADAPTIVE + ("pd_gravity", "computed_torque")
SHORT = ["run.horizon=0.02", "run.dt=1e-3", "run.steady_start=0.01", "run.save_every=1"]


def sim_for(kind: str, sets=(), controller=None) -> config.Sim:
    """The paper case with a baseline controller (its defaults unless ``controller`` is given)."""
    # the explicit observer: with the implicit one (a backward-difference velocity, docs/observer.md) the
    # stiff PD gains without saturation at dt = 1e-3 lose the loop
    raw = config.load_raw(None, ["observer.use_ndo=false", "task.constraint=100.0",
                                 "observer.discretization='explicit'", *sets])
    raw["controller"] = {"kind": kind, **(controller or {})}
    return config.build(config.validate(raw))


def compare_method(name: str, sets=()) -> compare.CompareMethod:
    """A method of the packaged compare config (its tuned gains)."""
    _, methods = compare.load_methods(config.load_raw(compare.default_config_path(), list(sets)))
    return {m.name: m for m in methods}[name]


# ----------------------------------------------------------------------------------------------
# Regressor.


def test_regressor_reproduces_the_inverse_dynamics():
    """Y(q, q̇, v, a) θ(p) = M(q) a + C(q, q̇) v + G(q) for random states and random arms."""
    key = jax.random.PRNGKey(1)
    ks = jax.random.split(key, 6)
    n = 64
    q, qd, v, a = (jax.random.uniform(k, (n, 2), minval=-3.0, maxval=3.0) for k in ks[:4])
    m = jax.random.uniform(ks[4], (n, 5), minval=0.2, maxval=3.0)
    p = two_link.TwoLinkParams(m1=m[:, 0], m2=m[:, 1], l1=m[:, 2] / 5, l2=m[:, 3] / 5, g=m[:, 4] * 4)

    def both(p, q, qd, v, a):
        M, Cv, G = two_link.MODEL.terms(p, q, qd, v)
        return two_link.regressor(q, qd, v, a) @ two_link.theta(p), M @ a + Cv + G

    lhs, rhs = jax.vmap(both)(p, q, qd, v, a)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(rhs))))


def test_true_plant_parameters_are_the_scaled_nominal():
    """Eq. (47) scales M, C, G by 1 + δ, so the true θ is (1 + δ) θ0: Y (1.2 θ0) is the true torque."""
    p = two_link.default_params()
    q, qd, v, a = (jnp.asarray(x) for x in ([0.3, -1.1], [0.7, 0.2], [-0.4, 1.5], [2.0, -0.5]))
    M, Cv, G = two_link.MODEL.terms(p, q, qd, v)
    np.testing.assert_allclose(two_link.regressor(q, qd, v, a) @ (1.2 * two_link.theta(p)),
                               1.2 * (M @ a + Cv + G), rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# Physics of the classical laws on an ideal plant (exact model, no disturbance, ideal actuator).

IDEAL = ["plant.delta=0.0", "disturbance.amplitude=0.0", 'actuator.deadzone="none"', "actuator.saturation=false",
         "run.dt=1e-4", "run.save_every=10"]


def test_computed_torque_gives_the_linear_error_dynamics():
    """With the exact model, ë + K_d ė + K_p e = 0: critically damped at ω = 10 rad/s the error is
    e(t) = (e0 + (ė0 + ω e0) t) e^(−ωt) (Spong et al. 2006, Ch. 8)."""
    w = 10.0
    sim = sim_for("computed_torque", IDEAL + ["run.horizon=1.0", "run.steady_start=0.5"],
                  {"Kp": w * w, "Kd": 2 * w})
    tr = runner.run(sim, trajectory=True).trajectory
    t = np.asarray(tr.t)[:, None]
    e0 = -np.asarray(tr.xd)[0]
    ed0 = -np.asarray(tr.xd_dot)[0]
    expected = (e0 + (ed0 + w * e0) * t) * np.exp(-w * t)
    err = np.asarray(tr.q) - np.asarray(tr.xd)
    assert np.max(np.abs(err - expected)) < 2e-3 * np.max(np.abs(e0))


def test_pd_with_gravity_compensation_regulates_a_set_point():
    """Takegaki–Arimoto: with exact gravity, PD + G(q) drives any set point error to zero."""
    ref = ['reference.preset="custom"', "reference.offset=[0.6, -0.4]", "reference.amplitude=[[0.0], [0.0]]",
           "reference.omega=[[0.0], [0.0]]", "reference.phase=[[0.0], [0.0]]"]
    sim = sim_for("pd_gravity", IDEAL + ref + ["run.horizon=3.0", "run.steady_start=2.5"], {"Kp": 100.0, "Kd": 10.0})
    m = runner.run(sim).metrics
    assert float(m["status"]) == 0
    assert np.all(np.asarray(m["mae_steady_deg"]) < 1e-2)  # from 34° and 23° initial error


# ----------------------------------------------------------------------------------------------
# Bounded, finite adaptation under adversarial inputs.


def _adversarial_inputs(key, n_steps, n=2):
    """Random, huge and fast-switching estimates and references: the worst a run could feed in."""
    k = jax.random.split(key, 5)
    big = lambda kk, s: s * jax.random.normal(kk, (n_steps, n)) * jax.random.choice(kk, jnp.asarray([1e-3, 1.0, 1e3]),
                                                                                   (n_steps, 1))
    obs = core.ObserverOutput(q_hat=big(k[0], 3.0), qd_hat=big(k[1], 30.0), qdd_hat=jnp.zeros((n_steps, n)),
                              d_hat=jnp.zeros((n_steps, n)), f=jnp.zeros((n_steps, n)))
    ref = core.Reference(xd=big(k[2], 2.0), xd_dot=big(k[3], 2.0), xd_ddot=big(k[4], 2.0))
    return core.ControllerInput(t=jnp.zeros(n_steps), y=obs.q_hat, obs=obs, ref=ref)


def _bound_excess(kind, params, state):
    """How far the adapted parameters are outside their projection set (<= 0 inside)."""
    if kind == "nn_adaptive":
        return jnp.sqrt(jnp.sum(state.W ** 2)) - params.w_max
    if kind == "fuzzy_adaptive":
        return jnp.max(jnp.abs(state.theta)) - params.theta_max
    lo, hi = robust_adaptive.bounds(params)
    return jnp.max(jnp.maximum(lo - state.theta_hat, state.theta_hat - hi))


@pytest.mark.parametrize("kind", KINDS)
def test_torque_finite_and_adaptation_bounded_under_adversarial_inputs(kind):
    sim = sim_for(kind, SHORT, {"gamma": 1e6} if kind in ADAPTIVE else None)
    ctrl, params = sim.loop.controller, sim.params.controller
    inputs = _adversarial_inputs(jax.random.PRNGKey(7), 3000)

    def body(state, inp):
        state, tau = ctrl.step(params, state, inp)
        excess = _bound_excess(kind, params, state) if kind in ADAPTIVE else jnp.zeros(())
        return state, (tau, excess)

    state, (tau, excess) = jax.jit(lambda s: jax.lax.scan(body, s, inputs))(ctrl.init(params))
    assert np.all(np.isfinite(np.asarray(tau)))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(state))
    if kind == "nn_adaptive":  # radial scaling: exact up to rounding
        assert float(jnp.max(excess)) <= 1e-5 * float(params.w_max)
    elif kind in ADAPTIVE:  # clipping: exact
        assert float(jnp.max(excess)) <= 0.0


def test_fuzzy_basis_is_a_partition_of_unity_even_far_from_every_centre():
    sim = sim_for("fuzzy_adaptive", SHORT)
    p = sim.params.controller
    for q, qd in [([0.1, -0.2], [0.5, 0.0]), ([1e3, -1e4], [1e5, 3.0])]:
        xi = fuzzy_adaptive.fuzzy_basis(p, jnp.asarray(q), jnp.asarray(qd))
        assert np.all(np.isfinite(np.asarray(xi)))
        np.testing.assert_allclose(np.asarray(jnp.sum(xi, axis=-1)), 1.0, rtol=1e-6)


def test_leakage_step_never_overshoots():
    """w⁺ = (w + dt r)/(1 + dt leak): with r = 0 the weight shrinks monotonically towards 0 for any
    leak·dt (explicit Euler flips its sign once leak·dt > 1 and diverges past 2)."""
    w = jnp.asarray([3.0, -2.0])
    for leak_dt in (0.1, 1.5, 10.0, 1e6):
        w1 = ccommon.leaky_step(w, jnp.zeros(2), leak_dt, 1.0)
        assert np.all(np.sign(w1) == np.sign(w)) and np.all(np.abs(w1) < np.abs(w))


def test_projection_onto_the_ball():
    w = jnp.asarray([[3.0, 4.0], [0.0, 0.0]])
    np.testing.assert_allclose(ccommon.project_ball(w, 2.5), w / 2.0)  # ‖w‖ = 5 -> 2.5
    np.testing.assert_allclose(ccommon.project_ball(w, 10.0), w)  # inside: unchanged
    g = jax.grad(lambda x: jnp.sum(ccommon.project_ball(x, 1.0)))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))


# ----------------------------------------------------------------------------------------------
# Adaptation is real: on the paper case, parameters move and switching adaptation off is worse.


def _final_state_and_metrics(loop, params, key):
    """A rollout that also returns the final controller state (``core.rollout`` keeps only metrics)."""
    carry = core.init_carry(loop, params)
    carry, _ = jax.lax.scan(lambda c, k: (core.step(loop, params, c, k, key=key)[0], None), carry,
                            jnp.arange(loop.config.n_steps))
    cfg = loop.config
    m = metrics_lib.finalize(carry.acc, n_steps=cfg.n_steps, dt=cfg.dt, steady_start=cfg.steady_start,
                             constraint=params.constraint)
    return carry.controller, m


def _moved(kind, params, state):
    """How far the adapted parameters are from their initial values."""
    if kind == "robust_adaptive":
        return jnp.max(jnp.abs(state.theta_hat / params.theta0 - 1.0))
    return jnp.max(jnp.abs(jax.tree.leaves(state)[0]))


@pytest.mark.parametrize("kind", ADAPTIVE)
def test_adaptation_moves_parameters_and_lowers_the_error(kind):
    """Tuned gains of the compare config, paper case (plant, Eq. (47)-(48) disturbance, deadzone)
    at dt = 2e-4 over 3 s (steady window t >= 1.5 s): adaptation on vs gamma = 0, one vmapped batch."""
    m = compare_method(kind, ["run.dt=2e-4", "run.horizon=3.0", "run.steady_start=1.5", "run.save_every=1"])
    cfg = m.sim.config
    build = config.param_builder(cfg, ["controller.gamma"])
    params = jax.vmap(lambda g: build({"controller.gamma": g}))(jnp.asarray([cfg["controller"]["gamma"], 0.0]))
    key = jax.random.PRNGKey(0)
    states, met = jax.jit(jax.vmap(lambda p: _final_state_and_metrics(m.sim.loop, p, key)))(params)
    moved = np.asarray(jax.vmap(lambda p, s: _moved(kind, p, s))(params.controller, states))
    assert moved[1] == 0.0  # gamma = 0: nothing adapts
    assert moved[0] > (0.05 if kind == "robust_adaptive" else 0.1)  # relative θ̂ change / N·m of weights
    # adapting, the loop tracks; without adaptation it may not (steady mean error above 1 deg)
    assert int(met["status"][0]) == 0 and int(met["status"][1]) in (0, metrics_lib.STATUS_NOT_TRACKING)
    on, off = np.asarray(met["mae_steady_deg"])
    if kind == "robust_adaptive":
        # The regressor adapts the 20 % model error, which matters most in joint 1's gravity
        # torque; joint 2's error is dominated by the non-parametric τ_d of Eq. (48).
        assert off[0] > 2.0 * on[0] and off[1] > on[1]
    else:
        assert np.all(off > 2.0 * on)


@pytest.mark.parametrize("kind", KINDS)
def test_gradient_through_a_rollout_is_finite(kind):
    """Gain tuning differentiates through the adaptation laws and projections.  Ideal actuator: in
    the first 20 ms every method saturates, and a clipped torque has no gradient."""
    sim = sim_for(kind, SHORT + ["actuator.saturation=false", 'actuator.deadzone="none"'])
    field = "controller.lam" if kind in ADAPTIVE else "controller.Kp"
    build = config.param_builder(sim.config, [field])
    loss = lambda v: core.rollout(sim.loop, build({field: v}), jax.random.PRNGKey(0)).metrics["mse"]
    g = jax.jit(jax.grad(loss))(jnp.asarray(sim.config["controller"][field.split(".")[1]]))
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.max(jnp.abs(g))) > 0.0


def test_robust_adaptive_rejects_a_plant_without_regressor():
    ctx = types.SimpleNamespace(regressor=None, cfg={"plant": {"kind": "no_such_arm"}})
    with pytest.raises(config.ConfigError, match="needs a regressor for plant.kind = 'no_such_arm'"):
        robust_adaptive.regressor_pair(ctx)


def test_nn_basis_size_follows_the_config():
    sim = sim_for("nn_adaptive", SHORT, {"centers": 3})
    state = sim.loop.controller.init(sim.params.controller)
    assert state.W.shape == (3 ** 4, 2)
    phi = nn_adaptive.basis(sim.params.controller, jnp.zeros(2), jnp.zeros(2))
    assert float(jnp.max(phi)) == pytest.approx(1.0)  # the centre grid contains the origin
    assert math.isclose(float(sim.params.controller.widths[0]), 3.0, rel_tol=1e-6)  # spacing 2·3/(3−1)
