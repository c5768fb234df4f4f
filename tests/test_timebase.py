"""Exact loop time (diffctrl.timebase): t_k = k dt and the phases ω t + φ stay accurate in
float32 at large t, under jit / vmap / grad, without jax_enable_x64."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import core, references, timebase
from tests.conftest import short_sim


def test_time_from_the_step_count_is_exact_in_float32():
    k = np.array([0, 1, 4095, 4096, 123456789, 160_000_000, 2 ** 31 - 1], np.int64)
    for dt in (1e-4, 1e-3, 0.3):
        t = jax.jit(jax.vmap(lambda k: timebase.at_step(k, dt, jnp.float32)))(jnp.asarray(k, jnp.int32))
        got = np.asarray(t.hi, np.float64) + np.asarray(t.lo, np.float64)
        np.testing.assert_allclose(got, k * dt, rtol=1e-12, atol=1e-12)
        # the plant's stage offsets: t + c keeps the precision
        t2 = t + 0.5 * dt
        got2 = np.asarray(t2.hi, np.float64) + np.asarray(t2.lo, np.float64)
        np.testing.assert_allclose(got2, (k + 0.5) * dt, rtol=1e-12, atol=1e-12)


def test_phase_is_reduced_exactly_at_large_t():
    """sin(ω t + φ) at t = 16 000 s in float32 matches float64 to float32 rounding of the small
    argument, where plain float32 ω t is off by ~1e-3 rad."""
    k = jnp.arange(160_000_000, 160_000_000 + 20_000, 37, dtype=jnp.int32)
    omega = jnp.array([0.5, 1.0, np.pi / 2], jnp.float32)
    phi = jnp.array([0.0, np.pi / 2, 0.3], jnp.float32)
    f = jax.jit(jax.vmap(lambda k: jnp.sin(timebase.phase(omega, timebase.at_step(k, 1e-4, jnp.float32), phi))))
    exact = np.sin(np.asarray(omega, np.float64) * (np.asarray(k, np.float64) * 1e-4)[:, None]
                   + np.asarray(phi, np.float64))
    np.testing.assert_allclose(np.asarray(f(k)), exact, atol=2e-6)
    naive = np.sin(np.asarray(omega)[None] * (np.asarray(k) * np.float32(1e-4)).astype(np.float32)[:, None]
                   + np.asarray(phi))
    assert np.max(np.abs(naive - exact)) > 1e-4  # what the test guards against


def test_phase_gradient_and_vmap():
    t = timebase.at_step(jnp.int32(123_456_789), 1e-4, jnp.float32)
    p = references.SumOfSinesParams(offset=jnp.zeros(2), amplitude=jnp.ones((2, 2)),
                                    omega=jnp.array([[0.5, 1.0], [0.25, 2.0]]), phase=jnp.zeros((2, 2)))
    f = lambda w: jnp.sum(references.sum_of_sines(p._replace(omega=w), t).xd)
    g = jax.grad(f)(p.omega)
    # d/dω sin(ω t) = t cos(ω t), evaluated exactly in float64
    tt = 123_456_789 * 1e-4
    want = tt * np.cos(np.asarray(p.omega, np.float64) * tt)
    np.testing.assert_allclose(np.asarray(g), want, rtol=2e-5, atol=2e-5 * tt)
    ts = jax.vmap(lambda k: timebase.at_step(k, 1e-4, jnp.float32))(jnp.arange(3, dtype=jnp.int32) + 10_000)
    xs = jax.vmap(lambda t: references.sum_of_sines(p, t).xd)(ts)
    one = jnp.stack([references.sum_of_sines(p, timebase.at_step(jnp.int32(10_000 + i), 1e-4, jnp.float32)).xd
                     for i in range(3)])
    np.testing.assert_allclose(np.asarray(xs), np.asarray(one), rtol=1e-6)


def _late_mae(dtype, k0):
    sim = short_sim("run.horizon=10", "run.steady_start=5", f"run.dtype='{dtype}'")
    loop = sim.loop._replace(config=dataclasses.replace(sim.loop.config, k0=k0))
    m = jax.jit(lambda p: core.rollout(loop, p).metrics)(sim.params)
    assert int(m["status"]) == 0
    return np.asarray(m["mae_steady_deg"])


def test_float32_tracks_as_well_as_float64_late_in_time(x64):
    """Paper case over [16005, 16010] s (the run starts at t0 = 16 000 s, dt = 1e-3): float32
    within 12 % of float64 per joint (float32's own floor at t0 = 0 is 4–7 %; with the old
    float32 clock, (k dt).astype(float32), it was +140 % / +80 %)."""
    k0 = 16_000_000
    f32, f64 = _late_mae("float32", k0), _late_mae("float64", k0)
    np.testing.assert_allclose(f32, f64, rtol=0.12)


def test_k0_shifts_the_clock_not_the_numbers_at_zero():
    sim = short_sim()
    m0 = jax.jit(lambda p: core.rollout(sim.loop, p).metrics)(sim.params)
    loop = sim.loop._replace(config=dataclasses.replace(sim.loop.config, k0=0))
    m1 = jax.jit(lambda p: core.rollout(loop, p).metrics)(sim.params)
    np.testing.assert_array_equal(np.asarray(m0["mae_deg"]), np.asarray(m1["mae_deg"]))
    with pytest.raises(ValueError, match="k0"):
        dataclasses.replace(sim.loop.config, k0=2 ** 31)
