"""The closed loop as a whole: the paper's target, batching, gradients, precision, compiles."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config, core, references
from diffctrl import runner
from tests.conftest import short_sim

GAINS = ["observer.l1", "observer.l2", "observer.l3", "observer.lipschitz", "observer.ndo_c1",
         "observer.ndo_c2", "controller.k_a", "controller.k1", "controller.K"]


def test_paper_case_meets_table3():
    """The paper's record: the explicit (Livne-Levant) observer at dt = 1e-4 reaches Table 3's
    Proposed row (steady-state MAE at or below it)."""
    sim = config.load(overrides=["observer.discretization='explicit'", "run.dt=1e-4", "run.save_every=100"])
    m = runner.run(sim).metrics
    assert int(m["status"]) == 0 and not bool(m["constraint_violated"])
    mae = np.asarray(m["mae_steady_deg"])
    assert mae[0] <= 0.0114 and mae[1] <= 0.0087, mae
    assert np.all(np.asarray(m["tau_peak"]) <= 50.0 + 1e-4)
    assert np.all(np.asarray(m["max_abs_q"]) < 100.0)


def test_float32_matches_float64(x64):
    """float32 (the default) stays within 5% of float64 on the metrics and 5e-4 rad on q."""
    runs = {}
    for dtype in ("float32", "float64"):
        sim = config.load(overrides=[f"run.dtype='{dtype}'", "run.horizon=8.0"])
        runs[dtype] = runner.run(sim, trajectory=True)
    m32, m64 = runs["float32"].metrics, runs["float64"].metrics
    assert runs["float32"].trajectory.q.dtype == jnp.float32
    np.testing.assert_allclose(m32["mae_steady_deg"], m64["mae_steady_deg"], rtol=0.05)
    np.testing.assert_allclose(m32["mae_deg"], m64["mae_deg"], rtol=0.01)
    np.testing.assert_allclose(runs["float32"].trajectory.q, runs["float64"].trajectory.q, atol=5e-4)


def test_vmap_equals_python_loop():
    sim = short_sim()
    build = config.param_builder(sim.config, ["controller.k1", "disturbance.amplitude", "plant.err_m2"])
    values = {"controller.k1": jnp.array([30.0, 100.0, 300.0]),
              "disturbance.amplitude": jnp.array([[10.0, 10.0], [5.0, 12.0], [0.0, 3.0]]),
              "plant.err_m2": jnp.array([0.0, 0.1, -0.2])}
    batched = jax.vmap(build)(values)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    out = runner.jitted_batch(sim.loop)(batched, keys).metrics
    one = runner.jitted_rollout(sim.loop, False)
    for i in range(3):
        m = one(build({k: v[i] for k, v in values.items()}), keys[i]).metrics
        for key in ("mae_deg", "rmse_deg", "tau_peak", "d_err_rms", "status"):
            np.testing.assert_allclose(out[key][i], m[key], rtol=2e-5, atol=1e-7, err_msg=key)
    assert len({float(x) for x in out["mae_deg"][:, 0]}) == 3  # the scenarios really differ


def test_a_bad_rollout_does_not_poison_the_batch():
    # L = 1e12 breaks the explicit form only; the short window lies in the start-up transient, so the
    # smoke-test threshold task.track_tol_deg = 360 (status "not tracking" at the default 1 deg)
    sim = short_sim("observer.discretization='explicit'", "task.track_tol_deg=360")
    build = config.param_builder(sim.config, ["observer.lipschitz"])
    batched = jax.vmap(build)({"observer.lipschitz": jnp.array([100.0, 1e12])})
    m = runner.jitted_batch(sim.loop)(batched, jax.random.split(jax.random.PRNGKey(0), 2)).metrics
    assert int(m["status"][1]) != 0
    good = runner.jitted_rollout(sim.loop, False)(build({"observer.lipschitz": 100.0}), jax.random.PRNGKey(0))
    assert int(m["status"][0]) == 0
    np.testing.assert_allclose(m["mae_deg"][0], good.metrics["mae_deg"], rtol=1e-6)


def test_second_call_does_not_recompile():
    sim = short_sim()
    fn = runner.jitted_rollout(sim.loop, False)
    build = config.param_builder(sim.config, ["controller.K"])
    key = jax.random.PRNGKey(0)
    fn(build({"controller.K": 5.0}), key)
    n0 = fn._cache_size()
    fn(build({"controller.K": 7.0}), key)
    fn(sim.params, key)
    assert fn._cache_size() == n0 == 1


@pytest.fixture(scope="module")
def grads_and_differences():
    """d(tracking MSE)/d(gain) of every gain in GAINS by reverse mode and by central differences
    (float64, smooth sign), from one loop traced with all the gains: one forward and one reverse
    compile for the nine gains instead of two per gain (the values are the config's either way)."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        sim = short_sim("run.dtype='float64'", "observer.smooth=true", "observer.eps=0.05",  # time scale: h l/eps = 0.3
                        "actuator.deadzone='linear'", "actuator.tau_max=1e4", "plant.q0=[1.9, 2.1]",
                        "controller.k_a=[2.6, 2.4]",  # close enough to bind, so d/dk_a is not ~0
                        base=["run.horizon=0.3", "run.dt=1e-3", "run.steady_start=0.0", "run.save_every=1"])
        build = config.param_builder(sim.config, GAINS)
        x0 = {f: jnp.asarray(config.get_field(sim.config, f), jnp.float64) for f in GAINS}
        loss = jax.jit(lambda x: core.rollout(sim.loop, build(x)).metrics["mse"])
        g = jax.grad(loss)(x0)
        out = {"loss": float(loss(x0))}
        for field in GAINS:
            fd = []
            for j in range(x0[field].shape[0]):
                h = 1e-5 * float(x0[field][j])
                e = jnp.zeros_like(x0[field]).at[j].set(h)
                fd.append(float(loss({**x0, field: x0[field] + e}) - loss({**x0, field: x0[field] - e})) / (2 * h))
            out[field] = (np.asarray(g[field]), np.asarray(fd))
        return out
    finally:
        jax.config.update("jax_enable_x64", old)


@pytest.mark.parametrize("field", GAINS)
def test_grad_matches_central_differences(grads_and_differences, field):
    """d(tracking MSE)/d(gain) by reverse mode equals central differences (float64, smooth sign)."""
    g, fd = grads_and_differences[field]
    loss0 = grads_and_differences["loss"]
    assert g.shape == fd.shape and fd.size > 0
    for j in range(fd.size):
        assert np.isfinite(g[j])
        np.testing.assert_allclose(g[j], fd[j], rtol=2e-4, atol=1e-12 * abs(loss0), err_msg=f"{field}[{j}]")


def test_noise_is_reproducible_and_keyed():
    sim = short_sim("noise.enabled=true", "noise.position_std=1e-4")
    fn = runner.jitted_rollout(sim.loop, False)
    a = fn(sim.params, jax.random.PRNGKey(1)).metrics["mae_deg"]
    b = fn(sim.params, jax.random.PRNGKey(1)).metrics["mae_deg"]
    c = fn(sim.params, jax.random.PRNGKey(2)).metrics["mae_deg"]
    np.testing.assert_array_equal(a, b)
    assert np.all(a != c)


def test_reference_derivatives_are_exact(x64):
    p = config.build_params(config.validate({"run": {"dtype": "float64"}})).reference
    for t in np.linspace(0.0, 20.0, 7):
        r = references.sum_of_sines(p, t)
        d1 = jax.jacfwd(lambda s: references.sum_of_sines(p, s).xd)(jnp.asarray(t))
        d2 = jax.jacfwd(lambda s: references.sum_of_sines(p, s).xd_dot)(jnp.asarray(t))
        np.testing.assert_allclose(r.xd_dot, d1, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(r.xd_ddot, d2, rtol=1e-12, atol=1e-12)
    # Eq. (51) itself, including the corrected second derivative of joint 2
    t = 1.3
    r = references.sum_of_sines(p, t)
    np.testing.assert_allclose(r.xd, [np.sin(0.5 * t) + 2 * np.cos(t), 2 * np.cos(0.5 * t)], rtol=1e-12)
    np.testing.assert_allclose(r.xd_ddot, [-0.25 * np.sin(0.5 * t) - 2 * np.cos(t), -0.5 * np.cos(0.5 * t)],
                               rtol=1e-12)


def test_blended_start_begins_at_the_arm_and_joins_the_reference(x64):
    """reference.blend_time = T: x_d(0) = q0 and ẋ_d(0) = q̇0 (the arm's state), exact derivatives
    throughout, x_d bit for bit the sum of sines from t = T on, and within max(|q0|, |x_s|) while
    q̇0 = 0 (a convex combination); max_abs sees the blend."""
    T = 0.8
    base = {"run": {"dtype": "float64"}, "reference": {"blend_time": T}}
    for qd0 in ([0.0, 0.0], [0.3, -0.2]):
        cfg = config.validate({**base, "plant": {"q0": [0.1, -0.2], "qd0": qd0}})
        p = config.build_params(cfg).reference
        f = lambda s: references.blended(p, s, T)
        r0 = f(0.0)
        np.testing.assert_allclose(r0.xd, [0.1, -0.2], rtol=0, atol=1e-15)
        np.testing.assert_allclose(r0.xd_dot, qd0, rtol=0, atol=1e-15)
        for t in np.linspace(0.0, 1.2, 9):
            r = f(t)
            np.testing.assert_allclose(r.xd_dot, jax.jacfwd(lambda s: f(s).xd)(jnp.asarray(t)), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(r.xd_ddot, jax.jacfwd(lambda s: f(s).xd_dot)(jnp.asarray(t)), rtol=1e-12,
                                       atol=1e-12)
        for t in (T, 1.0, 7.3):
            for a, b in zip(f(t), references.sum_of_sines(p, t)):
                np.testing.assert_array_equal(a, b)
    cfg = config.validate({**base, "plant": {"q0": [0.1, -0.2]}})
    p = config.build_params(cfg).reference
    ts = np.linspace(0.0, T, 401)
    xd = np.stack([np.asarray(references.blended(p, t, T).xd) for t in ts])
    xs = np.stack([np.asarray(references.sum_of_sines(p, t).xd) for t in ts])
    assert np.all(np.abs(xd) <= np.maximum(np.abs(xs), [0.1, 0.2]) + 1e-12)
    np.testing.assert_allclose(config.reference_max_abs(cfg["reference"], 20.0, cfg["plant"]),
                               config.reference_max_abs(cfg["reference"], 20.0), rtol=1e-6)


def test_blended_start_takes_no_step_and_tracks_the_same_in_the_steady_window():
    """The paper's loop from rest at q0 with the reference blended in over 1 s: the start-up step
    (errors > 100°, the torque saturated, the observer's velocity error ~5 rad/s) is gone — the
    error stays below 0.1° and the torque inside its limit — and the steady-window error is the
    paper start's to 1 % (the blend ends long before the window)."""
    over = ["run.horizon=6.0", "run.steady_start=5.0", "plant.q0=[0.1, -0.1]", "run.save_every=1"]
    out = {}
    for T in (0.0, 1.0):
        sim = config.load(overrides=over + [f"reference.blend_time={T}"])
        res = core.rollout(sim.loop, sim.params, jax.random.PRNGKey(0), trajectory=True)
        tr = res.trajectory
        tau_max = np.asarray(sim.params.actuator.tau_max)
        out[T] = dict(e=np.degrees(np.abs(np.asarray(tr.q - tr.xd)).max(0)), mae=np.asarray(res.metrics["mae_steady_deg"]),
                      sat=np.mean(np.abs(np.asarray(tr.tau_applied)) >= 0.999 * tau_max),
                      obs=np.abs(np.asarray(tr.qd - tr.qd_hat)).max())
    assert np.all(out[0.0]["e"] > 100.0) and out[0.0]["sat"] > 0.01 and out[0.0]["obs"] > 1.0
    assert np.all(out[1.0]["e"] < 0.1) and out[1.0]["sat"] == 0.0 and out[1.0]["obs"] < 0.1
    np.testing.assert_allclose(out[1.0]["mae"], out[0.0]["mae"], rtol=0.01)


def test_multirate_sampling_holds_the_measurement():
    """Position sampled every 5th control step: still tracks, and worse than every step."""
    exp_ = "observer.discretization='explicit'"  # the implicit form: tests/test_implicit_observer.py
    # past the 2 rad start-up (t >= 2 s of 3 s: within it, saturation decides and 5x sampling can come out
    # ahead on a joint); the 5x-sampled loop is then 0.35-1.7 deg off, not tracking at 1 deg
    smoke = ["task.track_tol_deg=360", "run.horizon=3.0", "run.steady_start=2.0"]
    fast = runner.run(short_sim(exp_, *smoke)).metrics
    slow = runner.run(short_sim("run.sample_every=5", exp_, *smoke)).metrics
    assert int(slow["status"]) == 0
    assert np.all(np.asarray(slow["mae_steady_deg"]) > np.asarray(fast["mae_steady_deg"]))
