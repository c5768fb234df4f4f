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


def _warm_chain(cfg, p, w):
    """The loop's use of the inverse: warm-started from the previous answer, step by step."""
    humps = actuators.paper_humps(cfg, p.b_r)
    step = lambda u_prev, wi: (lambda u: (u, u[0]))(actuators.deadzone_inverse(cfg, p, wi[None], humps, u_prev))
    return jax.lax.scan(step, jnp.zeros(1, w.dtype), w)[1]


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_inverse_meets_its_tolerance_on_the_warm_path_across_hump_peaks(x64, dtype):
    """Sweeping w slowly up and down through the first three hump peaks (1.349, 22.1, 46.9 N·m)
    and with random jumps, warm-started as in the loop: |D(D⁻¹(w)) − w| <= tol·max(1, |w|) at
    every step (the cold path too), and the root is the smallest one."""
    cfg = actuators.ActuatorConfig(deadzone="paper", inverse_humps=5)
    dt = jnp.dtype(dtype)
    v = lambda x: jnp.full((1,), x, dt)
    p = actuators.DeadzoneParams(v(2.5), v(-4.5), v(1.0), v(1.0))
    tol = actuators.INVERSE_TOL[dtype]
    peaks = np.asarray(actuators.paper_humps(cfg, p.b_r)[2])[0, :3]
    near = np.concatenate([pk + np.linspace(-2e-3, 2e-3, 401) for pk in peaks])  # slow crossings
    up = np.sort(np.concatenate([np.linspace(0.01, 55.0, 20001), near]))
    rng = np.random.default_rng(0)
    w = jnp.asarray(np.concatenate([up, up[::-1], rng.uniform(0.01, 55.0, 4000)]), dt)
    D = jax.vmap(lambda u: actuators.deadzone("paper", p, u[None])[0])
    for u in (_warm_chain(cfg, p, w), jax.vmap(lambda x: actuators.deadzone_inverse(cfg, p, x[None])[0])(w)):
        err = np.abs(np.asarray(D(u), np.float64) - np.asarray(w, np.float64))
        assert np.all(err <= tol * np.maximum(1.0, np.abs(np.asarray(w)))), (err.max(), np.asarray(w)[err.argmax()])
        # smallest root: D_r stays below w on [b_r, u) (it crosses w for the first time at u)
        uu = np.asarray(u, np.float64)[::50]
        ww = np.asarray(w, np.float64)[::50]
        s = np.linspace(0.0, 1.0, 2001)[None, :]
        grid = 2.5 + (uu[:, None] - 2.5) * s[:, :-10]  # up to 0.5 % below the root
        below = 2 * (grid - 2.5) * (np.sin(grid) + 1)
        assert np.all(below < ww[:, None] * (1 + 1e-9)), "a smaller root was skipped"


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_inverse_meets_its_tolerance_parked_at_hump_peaks_inside_a_scan(x64, dtype):
    """A demand parked within 1e-4 N·m below the peaks at 22.1 and 46.9 N·m, warm-started step
    by step inside a lax.scan as in the loop (issue 25, defect 11): the residual there is at the
    rounding floor and its sign, evaluated in several fusions of the compiled loop, need not agree;
    a converged root must not be thrown away.  |D(D⁻¹(w)) − w| <= tol·max(1, |w|) at every step."""
    cfg = actuators.ActuatorConfig(deadzone="paper", inverse_humps=5)
    dt = jnp.dtype(dtype)
    v = lambda x: jnp.full((1,), x, dt)
    p = actuators.DeadzoneParams(v(2.5), v(-4.5), v(1.0), v(1.0))
    peaks = np.asarray(actuators.paper_humps(cfg, p.b_r)[2], np.float64)[0, 1:3]
    rng = np.random.default_rng(0)
    w64 = peaks[rng.integers(0, 2, 20000)] - rng.uniform(0.0, 1e-4, 20000)
    w = jnp.asarray(w64, dt)
    humps = actuators.paper_humps(cfg, p.b_r)
    step = lambda c, wi: (lambda u: (u, u))(actuators.deadzone_inverse(cfg, p, wi[None], humps, c[None])[0])
    u = jax.jit(lambda w: jax.lax.scan(step, jnp.zeros((), dt), w)[1])(w)  # the carry is the answer
    D = jax.vmap(lambda u: actuators.deadzone("paper", p, u[None])[0])
    err = np.abs(np.asarray(D(u), np.float64) - np.asarray(w, np.float64))
    tol = actuators.INVERSE_TOL[dtype] * np.maximum(1.0, np.abs(w64))
    assert np.all(err <= tol), (int(np.sum(err > tol)), err.max())


def test_warm_started_compensation_in_a_loop(x64):
    """Stepping a torque demand that crosses hump peaks through the actuator component:
    applied = demanded at every step, hump switches included (no tolerance for a switch)."""
    act = actuators.make_actuator(actuators.ActuatorConfig(deadzone="paper", inverse_humps=5))
    p = params(n=1)
    t = jnp.arange(0.0, 1.0, 1e-4)
    w = (30 * jnp.sin(2 * np.pi * t) + 20 * jnp.sin(7 * t))[:, None]
    _, applied = jax.lax.scan(lambda s, x: (lambda r: (r[0], r[1].applied))(act.step(p, s, x)), act.init(p), w)
    err = np.abs(np.asarray(applied - w))[:, 0]
    assert err.max() <= actuators.INVERSE_TOL["float64"] * 50.0, err.max()


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_paper_inverse_derivative_is_the_implicit_functions(x64, dtype):
    """The root search is not differentiated; the derivative of u = D_r⁻¹(w; b_r) is the
    implicit-function theorem's, du/dw = 1/D_r'(u) and du/db_r = −∂_b D_r/D_r'(u), and matches
    central differences (warm and cold start), in forward and reverse mode."""
    dt = jnp.dtype(dtype)
    cfg = actuators.ActuatorConfig(deadzone="paper")
    w = jnp.array([0.7, 3.0, 12.0, 27.0, 44.0], dt)  # on the first few humps' rising branches
    b_r = jnp.full((5,), 2.5, dt)

    def inv(w_, b_, warm=None):
        p = actuators.DeadzoneParams(b_, jnp.full_like(b_, -4.5), jnp.ones_like(b_), jnp.ones_like(b_))
        return actuators.deadzone_inverse(cfg, p, w_, u_warm=warm)

    u = inv(w, b_r)
    dD = 2.0 * (jnp.sin(u) + 1.0) + 2.0 * (u - b_r) * jnp.cos(u)
    dDb = -2.0 * (jnp.sin(u) + 1.0)
    jw = jnp.diag(jax.jacfwd(inv, 0)(w, b_r))
    jb = jnp.diag(jax.jacrev(inv, 1)(w, b_r))
    rtol = 1e-9 if dtype == "float64" else 1e-5
    np.testing.assert_allclose(jw, 1.0 / dD, rtol=rtol)
    np.testing.assert_allclose(jb, -dDb / dD, rtol=rtol)
    # against central differences (float64) and with a warm start from a nearby root
    w64, b64 = w.astype(jnp.float64), b_r.astype(jnp.float64)
    h = 1e-6
    fd_w = (inv(w64 + h, b64) - inv(w64 - h, b64)) / (2 * h)
    fd_b = (inv(w64, b64 + h) - inv(w64, b64 - h)) / (2 * h)
    np.testing.assert_allclose(jw, fd_w, rtol=1e-4 if dtype == "float32" else 1e-6)
    np.testing.assert_allclose(jb, fd_b, rtol=1e-4 if dtype == "float32" else 1e-6)
    warm = jnp.diag(jax.jacfwd(inv, 0)(w, b_r, u * 0.999))
    np.testing.assert_allclose(warm, jw, rtol=rtol)


@pytest.mark.parametrize("form", ["paper", "linear"])
def test_saturation_is_counted_alike_in_float32_and_float64(x64, form):
    """Issue 25, defect 5: a demand clipped to tau_max returns through the compensation as tau_max
    +- the inverse's round-off, so an exact |v| >= tau_max made sat_frac a matter of the dtype
    (0.0173 in float32, 0.0088 in float64 on the paper case).  At the limit means within
    SAT_RTOL of it: the flags agree across dtypes and match the demand."""
    w = np.array([-80.0, -50.0, -49.9, -10.0, 0.0, 10.0, 49.9, 50.0, 50.0 * (1 - 2e-6), 60.0, 1e3])
    expected = (np.abs(w) >= 50.0 * (1 - actuators.SAT_RTOL)).astype(float)
    assert expected.sum() == 6  # the rows at or beyond the limit, 2e-6 below it included
    act = actuators.make_actuator(actuators.ActuatorConfig(deadzone=form, inverse_humps=5))
    flags = {}
    for dtype in (jnp.float32, jnp.float64):
        p = jax.tree.map(lambda x: x.astype(dtype), params(n=1))
        step = jax.jit(jax.vmap(lambda x: act.step(p, act.init(p), x[None])[1].saturated[0]))
        flags[dtype] = np.asarray(step(jnp.asarray(w, dtype)))
        np.testing.assert_array_equal(flags[dtype], expected, err_msg=str(dtype))
