"""The loop's timing model (diffctrl.core, config run.delay / run.reference_time): when the torque
computed from y_k acts, and at which instant the controller's reference is taken."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config, core, runner, timebase
from diffctrl.config.build import reference_lead
from diffctrl.errors import ConfigError
from tests.conftest import short_sim

IDENTITY = ["actuator.deadzone='none'", "actuator.saturation=false"]  # applied torque = command


def test_the_default_timing_is_the_record():
    """No delay, x_d(t_k): the loop the 2-DOF paper case (Table 3) was measured with."""
    sim = config.load()
    assert sim.config["run"]["delay"] == 0 and sim.config["run"]["reference_time"] == "sample"
    assert sim.loop.config.delay == 0 and sim.loop.config.reference_lead == 0
    assert core.init_carry(sim.loop, sim.params).cmd_pending is None  # no state added to the loop


@pytest.mark.parametrize("delay", [0, 1])
def test_a_delay_of_one_period_applies_the_previous_command(delay):
    """delay = 1: the torque over [t_k, t_{k+1}] is the controller's output of step k-1 (0 at k = 0);
    delay = 0: its output of step k."""
    sim = short_sim(*IDENTITY, f"run.delay={delay}", "run.horizon=0.05", "run.steady_start=0.01")
    traj = runner.run(sim, trajectory=True).trajectory
    cmd, applied = np.asarray(traj.tau_cmd), np.asarray(traj.tau_applied)
    assert np.abs(cmd).max() > 1.0  # the controller is doing something
    if delay:
        np.testing.assert_array_equal(applied[0], 0.0)
        np.testing.assert_array_equal(applied[1:], cmd[:-1])
    else:
        np.testing.assert_array_equal(applied, cmd)


def _spy(controller):
    """The controller, its state extended by the time and x_d it was handed at its last step."""
    def init(params):
        return controller.init(params), jnp.zeros(()), jnp.zeros((2,))

    def step(params, state, inputs):
        inner, out = controller.step(params, state[0], inputs)
        return (inner, inputs.t, inputs.ref.xd), out

    return core.Component(init, step)


@pytest.mark.parametrize("aligned, reference_time, lead", [
    ("false", "estimate", 1),  # the one-step prediction for t_{k+1} against x_d(t_{k+1})
    ("true", "estimate", 0),  # the estimate for t_k against x_d(t_k)
    ("false", "sample", 0),  # the record of the JAKA configs: the prediction for t_{k+1} against x_d(t_k)
])
def test_the_controller_regulates_against_the_reference_at_the_estimates_time(aligned, reference_time, lead):
    sim = short_sim(f"observer.aligned={aligned}", f"run.reference_time='{reference_time}'")
    assert sim.loop.config.reference_lead == lead == reference_lead(sim.config)
    loop = sim.loop._replace(controller=_spy(sim.loop.controller))
    carry = core.init_carry(loop, sim.params)
    step = jax.jit(lambda c, k: core.step(loop, sim.params, c, k))
    dt = sim.loop.config.dt
    for k in range(4):
        carry, rec = step(carry, jnp.int32(k))
        _, t_c, xd_c = carry.controller
        want = loop.reference(sim.params.reference, timebase.at_step(k + lead, dt, jnp.float32))
        assert float(t_c) == pytest.approx((k + lead) * dt, abs=1e-9)
        np.testing.assert_array_equal(np.asarray(xd_c), np.asarray(want.xd))
        # the metrics' error stays the true one at t_k
        np.testing.assert_array_equal(np.asarray(rec.xd),
                                      np.asarray(loop.reference(sim.params.reference,
                                                                timebase.at_step(k, dt, jnp.float32)).xd))


def test_the_consistent_delayed_loop_tracks():
    """delay = 1 with the one-step prediction regulated against x_d(t_{k+1}) (the JAKA configs' timing):
    the 2-DOF case at dt = 1 ms still tracks, within 2x of the undelayed loop."""
    base = ["observer.aligned=false", "run.reference_time='estimate'", "run.horizon=2.0", "run.steady_start=1.0"]
    m0 = runner.run(short_sim(*base)).metrics
    m1 = runner.run(short_sim(*base, "run.delay=1")).metrics
    assert int(m0["status"]) == 0 and int(m1["status"]) == 0
    assert np.all(np.asarray(m1["mae_steady_deg"]) < 2.0 * np.asarray(m0["mae_steady_deg"]) + 1e-3)


@pytest.mark.parametrize("override, message", [
    ("run.delay=2", "run.delay must be in [0, 1], got 2"),
    ("run.delay=-1", "run.delay must be in [0, 1], got -1"),
    ("run.delay=0.5", "run.delay must be an integer, got 0.5"),
    ("run.reference_time='later'", "run.reference_time must be one of sample, estimate, got 'later'"),
    ("run.reference_time=1", "run.reference_time must be a string, got 1"),
])
def test_bad_timing_values_are_one_line_config_errors(override, message):
    with pytest.raises(ConfigError) as exc:
        config.load(overrides=[override])
    assert str(exc.value) == message


def test_the_loop_config_refuses_other_delays():
    with pytest.raises(ValueError, match="delay"):
        core.LoopConfig(n_joints=2, dt=1e-3, n_steps=10, save_every=1, delay=2)
    with pytest.raises(ValueError, match="reference_lead"):
        core.LoopConfig(n_joints=2, dt=1e-3, n_steps=10, save_every=1, reference_lead=-1)


def test_the_delayed_command_is_a_state_of_the_linearised_loop():
    """With delay = 1 the pending command joins the state vector (diffctrl.linear); without, nothing changes."""
    from diffctrl import linear

    names0 = linear.layout(short_sim().loop, short_sim().params).names
    sim1 = short_sim("run.delay=1")
    names1 = linear.layout(sim1.loop, sim1.params).names
    assert [n for n in names1 if n not in names0] == ["cmd_pending[0]", "cmd_pending[1]"]
