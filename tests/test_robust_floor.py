"""diffctrl.feasibility (the measures of experiments/robust_floor.py) on the paper case: the
inverse dynamics is the plant's, the shipped chain's torque range (the compensator's clip of the
demand, the nominal deadzone against the true one), and the computed-torque oracle (tracks with
its true model; cannot with too little torque).  Short loops, float32."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffctrl
from diffctrl import feasibility

SHORT = ["run.horizon=1.0", "run.steady_start=0.5", "run.dt=2e-3"]


def test_inverse_dynamics_gives_the_reference_acceleration_back():
    sim = diffctrl.load_config(None, SHORT + ["plant.delta=0.3", "plant.err_m2=0.4", "plant.viscous=[0.2, 0.5]",
                                              "disturbance.amplitude=[15.0, 5.0]"])
    tau, resid = jax.jit(feasibility.requirement, static_argnums=0)(sim.loop, sim.params)
    assert tau.shape == (sim.loop.config.n_steps, 2)
    assert float(jnp.max(resid)) < 1e-3  # rad/s², float32 rounding of ~10 rad/s² terms
    assert 10.0 < float(jnp.max(jnp.abs(tau))) < 60.0  # the paper case needs ~27 N·m; this heavier one more


@pytest.mark.parametrize("b_l, lo_expected", [(-4.5, -50.0), (-5.5, (1.0 - 50.0 ** (1 / 3)) ** 3)])
def test_chain_range_is_the_saturation_or_the_mismatched_deadzone(b_l, lo_expected):
    # the compensator keeps the nominal b_l = -4.5; the demand is clipped to +-50 before its inverse, so a
    # wider true deadzone (-5.5) applies at most (-4.5 - 50^(1/3) + 5.5)^3 = -19.3 N.m
    sim = diffctrl.load_config(None, SHORT + [f"actuator.b_l={b_l}", "actuator.nominal_b_l=-4.5"])
    lo, hi = jax.jit(feasibility.chain_range, static_argnums=(0, 2))(sim.loop, sim.params, 2001)
    np.testing.assert_allclose(np.asarray(lo), [lo_expected] * 2, rtol=2e-3)
    np.testing.assert_allclose(np.asarray(hi), [50.0, 50.0], rtol=2e-3)


def test_oracle_tracks_with_its_true_model_and_fails_without_torque():
    # start on the reference (x_d(0) = (2, 2) rad) so the short window measures tracking, not the start
    sim = diffctrl.load_config(None, SHORT + ["plant.q0=[2.0, 2.0]", "plant.qd0=[0.5, 0.0]", "plant.delta=0.3"])
    run = jax.jit(feasibility.oracle, static_argnums=0)
    big = jnp.full((2,), 50.0)
    mae, finite = run(sim.loop, sim.params, 40.0, -big, big)
    assert bool(finite) and float(jnp.max(mae)) < 0.05  # deg: exact model, ZOH at dt = 2e-3
    mae, finite = run(sim.loop, sim.params, 40.0, -0.05 * big, 0.05 * big)  # 2.5 N.m cannot hold the arm up
    assert float(jnp.max(mae)) > 10.0
