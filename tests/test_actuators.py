"""Actuator chain: deadzone (8)/(50), its inverse, hysteresis (9), saturation (7)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import actuators


def params(n=3, b_r=2.5, b_l=-4.5, m=1.5, tau_max=50.0):
    v = lambda x: jnp.full((n,), x, jnp.float64)
    dz = actuators.DeadzoneParams(v(b_r), v(b_l), v(m), v(m))
    return actuators.ActuatorParams(dz, dz, actuators.HysteresisParams(v(2.0), v(1.0), v(0.5)), v(tau_max))


@pytest.mark.parametrize("form", ["paper", "linear"])
def test_compensation_inverts_the_deadzone(x64, form):
    cfg = actuators.ActuatorConfig(deadzone=form)
    p = params(n=1)
    w = jnp.linspace(-60.0, 60.0, 2001)
    u = jax.vmap(lambda x: actuators.deadzone_inverse(cfg, p.deadzone, x[None]))(w)[:, 0]
    back = jax.vmap(lambda x: actuators.deadzone(form, p.deadzone, x[None]))(u)[:, 0]
    np.testing.assert_allclose(back, w, atol=1e-8)


def test_paper_inverse_takes_the_smallest_root(x64):
    """D_r(u) = 2(u − b_r)(sin u + 1) is not monotone: the inverse must be the smallest root."""
    cfg = actuators.ActuatorConfig(deadzone="paper")
    p = params(n=1)
    D = lambda u: 2 * (u - 2.5) * (np.sin(u) + 1)
    grid = np.linspace(2.5, 40.0, 400001)
    for w in (0.5, 1.2, 1.4, 5.0, 21.0, 30.0, 49.0):
        u = float(actuators.deadzone_inverse(cfg, p.deadzone, jnp.array([w]))[0])
        first = grid[np.argmax(D(grid) >= w)]
        assert abs(u - first) < 1e-3, (w, u, first)


def test_saturation_and_model_torque(x64):
    act = actuators.make_actuator(actuators.ActuatorConfig(deadzone="linear"))
    p = params()
    w = jnp.array([80.0, -3.0, 10.0])
    _, out = act.step(p, act.init(p), w)
    np.testing.assert_allclose(out.applied, [50.0, -3.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(out.model, [50.0, -3.0, 10.0])
    np.testing.assert_allclose(out.saturated, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(out.excess, [30.0, 0.0, 0.0])


def test_uncompensated_deadzone_swallows_small_commands(x64):
    act = actuators.make_actuator(actuators.ActuatorConfig(deadzone="linear", compensate=False))
    p = params()
    _, out = act.step(p, act.init(p), jnp.array([2.0, -4.0, 3.5]))
    np.testing.assert_allclose(out.applied, [0.0, 0.0, 1.5 * 1.0], atol=1e-12)


def test_hysteresis_loop_is_rate_independent_and_encloses_area(x64):
    """Duhem model (9): a periodic input gives a closed loop with positive area, the same at any
    sampling rate of the same input path."""
    cfg = actuators.ActuatorConfig(deadzone="none", hysteresis=True, saturation=False, compensate=False)
    act = actuators.make_actuator(cfg)
    p = params(n=1)

    def run(n_per_cycle):
        u = 10.0 * jnp.sin(jnp.linspace(0, 6 * np.pi, 3 * n_per_cycle + 1))[:, None]
        _, phi = jax.lax.scan(lambda s, x: (lambda r: (r[0], r[1].applied[0]))(act.step(p, s, x)), act.init(p), u)
        return np.asarray(u[:, 0]), np.asarray(phi)

    u, phi = run(4000)
    last = slice(2 * 4000, None)
    area = np.trapezoid(phi[last], u[last])
    assert abs(area) > 1.0  # a genuine hysteresis loop
    u2, phi2 = run(16000)
    np.testing.assert_allclose(phi2[::4][-4000:], phi[-4000:], atol=5e-3 * np.max(np.abs(phi)))
    assert np.all(np.isfinite(phi)) and np.max(np.abs(phi)) < 20.0


def test_warm_started_compensation_in_a_loop(x64):
    """Stepping a torque demand that crosses hump peaks: applied = demanded, exactly except for
    one or two steps at each switch to another hump of D_r (cold start, < 0.1 N·m)."""
    act = actuators.make_actuator(actuators.ActuatorConfig(deadzone="paper", inverse_humps=5))
    p = params(n=1)
    t = jnp.arange(0.0, 1.0, 1e-4)
    w = (30 * jnp.sin(2 * np.pi * t) + 20 * jnp.sin(7 * t))[:, None]
    _, applied = jax.lax.scan(lambda s, x: (lambda r: (r[0], r[1].applied))(act.step(p, s, x)), act.init(p), w)
    err = np.abs(np.asarray(applied - w))[:, 0]
    assert err.max() < 0.1
    bad = np.flatnonzero(err > 1e-6)
    assert len(bad) <= 8, bad  # 5 hump switches of this demand, at most 2 steps each
