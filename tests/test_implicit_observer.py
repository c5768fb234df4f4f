"""The implicit state observer (Eq. (11)/(52) by implicit Euler, Eq. (I1)–(I4) of
diffctrl.observers.levant_implicit) and the exact/implicit NDO steps of Eq. (19)."""
import dataclasses

import jax
import jax.numpy as jnp
import jax.scipy.linalg
import numpy as np
import pytest

from diffctrl import config, core
from diffctrl.observers import levant, levant_implicit as li, ndo
from tests.conftest import short_sim

Y = lambda t: jnp.sin(2 * t) + 0.5 * jnp.cos(3 * t)  # |y'''| <= 21.5 < L = 30
YD = lambda t: 2 * jnp.cos(2 * t) - 1.5 * jnp.sin(3 * t)
YDD = lambda t: -4 * jnp.sin(2 * t) - 4.5 * jnp.cos(3 * t)


def params(L=30.0, dtype=jnp.float64):
    return levant.LevantParams(*(jnp.array([v], dtype) for v in (2.0, 1.5, 1.1, L)), eps=jnp.asarray(1e-4, dtype))


def run(disc, dt, T=4.0, sample_every=1, noise=0.0, y_junk=False):
    """Differentiate Y sampled every sample_every steps; errors of (q̂, q̂̇, q̂̈) at each step's instant."""
    p = params()
    rng = np.random.default_rng(0)
    n = int(round(T / dt))
    eta = jnp.asarray(noise * rng.uniform(-1, 1, n + 1))
    if disc == "implicit":
        cfg = li.ImplicitConfig(dt=dt, sample_every=sample_every)
        s0, stepper, shift = li.init(p, jnp.array([Y(0.0)]), sample_every), li.step, 1  # estimates at t_{k+1}
    else:
        cfg = levant.LevantConfig(dt=dt, sample_every=sample_every)
        s0, stepper, shift = levant.init(p, jnp.array([Y(0.0)])), levant.step, 1

    def body(s, k):
        t = (k + shift) * dt if disc == "implicit" else k * dt
        fresh = jnp.asarray(((k + shift) % sample_every == 0) if disc == "implicit" else (k % sample_every == 0), float)
        y = Y(t) + eta[k]
        if y_junk:  # what arrives between samples must not matter
            y = jnp.where(fresh > 0, y, 1e3)
        s, (q, qd, qdd) = stepper(cfg, p, s, jnp.array([y]), jnp.zeros(1), fresh)
        t1 = (k + 1) * dt
        return s, jnp.stack([q[0] - Y(t1), qd[0] - YD(t1), qdd[0] - YDD(t1)])

    _, errs = jax.lax.scan(body, s0, jnp.arange(n))
    return np.asarray(errs[n // 2:])  # after the finite-time transient


def test_implicit_matches_exact_derivatives_with_levants_orders(x64):
    """Against the analytic derivatives: errors O(h³), O(h²), O(h) (velocity −h² y'''/3 from (I4))."""
    coarse = np.abs(run("implicit", 1e-3)).max(0)
    fine = np.abs(run("implicit", 1e-4)).max(0)
    assert coarse[0] < 1e-12 and fine[0] < 1e-12  # on the sliding set z0 = y exactly
    assert fine[1] < 1e-7 and fine[2] < 3e-3, fine
    slopes = np.log10(coarse[1:] / fine[1:])
    assert slopes[0] > 1.9 and slopes[1] > 0.9, slopes
    assert coarse[1] <= 1.05 * 21.5 * 1e-6 / 3 + 1e-9, coarse  # the bound h² max|y'''|/3


def test_no_chattering_without_noise(x64):
    """Noise-free: the implicit estimate settles on a smooth error curve (second differences of
    the velocity error at the h³ level); explicit Euler keeps switching at every step."""
    dt = 1e-3
    hf = lambda e: np.abs(np.diff(e[:, 1], 2)).max()
    imp, exp_ = run("implicit", dt), run("explicit", dt)
    assert hf(imp) < 1e-7, hf(imp)
    assert hf(exp_) > 100 * hf(imp), (hf(exp_), hf(imp))


def test_noise_gives_levants_noise_orders(x64):
    """Bounded noise ε: velocity error grows like ε^(2/3) (ratio 100^(2/3) = 21.5 for ε x100)."""
    e1 = np.abs(run("implicit", 1e-3, noise=1e-7)).max(0)
    e2 = np.abs(run("implicit", 1e-3, noise=1e-5)).max(0)
    assert 5.0 < e2[1] / e1[1] < 100.0, (e1, e2)


def test_cubic_solve_residual_and_sliding_branch(x64):
    rng = np.random.default_rng(1)
    h = jnp.asarray(10 ** rng.uniform(-4, -2, 2000))
    k1, k2, k3 = (jnp.asarray(10 ** rng.uniform(0, 3.5, 2000)) for _ in range(3))
    r = jnp.asarray(rng.choice([-1, 1], 2000) * 10 ** rng.uniform(-14, 0, 2000))
    s, sigma = li.solve(h, k1, k2, k3, r)
    res = s ** 3 + h * k1 * s * jnp.abs(s) + h ** 2 * k2 * s + h ** 3 * k3 * sigma - r
    assert np.all(np.abs(res) <= 1e-12 * np.abs(r) + 1e-300), np.abs(res / r).max()
    slide = np.abs(r) <= h ** 3 * k3
    assert slide.any() and (~slide).any()
    assert np.all(s[slide] == 0) and np.all(np.abs(sigma) <= 1)
    assert np.all(sigma[~slide] == np.sign(r[~slide]))
    # continuous across the branch switch, and the IFT derivative equals finite differences
    f = lambda rr: li.solve(1e-3, 20.0, 300.0, 1500.0, rr)[0]
    thr = 1e-9 * 1500.0
    assert abs(f(thr * (1 + 1e-9))) < 1e-5 and f(thr * 0.999) == 0
    for rr in (2 * thr, 1e-4, -3e-2):
        d = 1e-6 * abs(rr)
        fd = (f(rr + d) - f(rr - d)) / (2 * d)
        np.testing.assert_allclose(jax.grad(f)(rr), fd, rtol=1e-6)
        np.testing.assert_allclose(jax.jacfwd(f)(rr), fd, rtol=1e-6)


def test_cubic_solve_float32_is_finite_and_accurate():
    r = jnp.asarray([1e-6, 3e-5, 1e-3, 0.5, -2.0], jnp.float32)
    s, sigma = li.solve(jnp.float32(1e-3), jnp.float32(21.5), jnp.float32(1000.0), jnp.float32(1500.0), r)
    res = s ** 3 + 1e-3 * 21.5 * s * jnp.abs(s) + 1e-6 * 1000.0 * s + 1.5e-6 * sigma - r
    assert np.all(np.abs(res) <= 1e-5 * np.abs(r))
    g = jax.grad(lambda rr: li.solve(1e-3, 21.5, 1000.0, 1500.0, rr)[0].sum())(r)
    assert np.all(np.isfinite(g))


def test_multirate_uses_only_fresh_samples(x64):
    """Sampled every 5th step: the estimate converges (errors of the sampling period's order),
    and values arriving between samples are ignored (prediction only)."""
    e = run("implicit", 2e-4, sample_every=5)
    junk = run("implicit", 2e-4, sample_every=5, y_junk=True)
    np.testing.assert_array_equal(e, junk)
    err = np.abs(e).max(0)
    assert err[1] < 2 * 21.5 * (1e-3) ** 2 and err[2] < 0.05, err  # O(H²), H = 1 ms, with the extrapolation between samples


def _sliding(S=5, h=0.01, periods=4, a_rng=None):
    """The implicit observer on samples of a cubic every S steps (gains large enough to stay on
    the sliding set), with model inputs a_j drawn at random: the states after each step."""
    p = li.LevantParams(*(jnp.array([v], jnp.float64) for v in (2.0, 1.5, 1.1, 1e6)), eps=jnp.asarray(1e-4))
    cfg = li.ImplicitConfig(dt=h, sample_every=S)
    Y = lambda t: 0.3 + 0.5 * t - 0.8 * t * t + 0.4 * t ** 3
    s = li.init(p, jnp.array([Y(0.0)]), S)
    rng = np.random.default_rng(0) if a_rng is None else a_rng
    out = []
    for k in range(periods * S + 1):
        fresh = float(k % S == 0)
        a = jnp.array([rng.normal(0.0, 50.0)])
        s, est = li.step(cfg, p, s, jnp.array([Y(k * h)]), a, fresh)
        out.append((k, s, est))
    return cfg, p, Y, out


def test_multirate_velocity_at_a_sample_is_the_samples_backward_difference(x64):
    """(I5): on the sliding set the velocity handed out at a sample is the second-order backward
    difference of the samples, (3 y_k − 4 y_{k−S} + y_{k−2S}) / (2H), whatever the model inputs a_j
    of the period were (issue 27: the offset (H/2)(z2 + a) took the latest a, which adds
    (H/2)(a_k − mean a) to it)."""
    cfg, p, Y, out = _sliding()
    S, h = cfg.sample_every, cfg.dt
    H = S * h
    for k, s, (q, qd, _) in out:
        if k % S or k < 2 * S + S:
            continue
        want = (3 * Y(k * h) - 4 * Y((k - S) * h) + Y((k - 2 * S) * h)) / (2 * H)
        np.testing.assert_allclose(qd[0], want, rtol=1e-9, err_msg=f"k = {k}")


def test_multirate_model_input_enters_the_velocity_through_the_prediction_only(x64):
    """Between samples a change δ of this step's model input a moves the velocity estimate by
    h δ (the model prediction over the step), not by a direct feedthrough: before the fix it
    was (h + H/2) δ, a loop gain (K/M + k1) H/2 = 3.6 per step on the JAKA's J6 at 20 Hz."""
    cfg, p, Y, out = _sliding(periods=3)
    S, h = cfg.sample_every, cfg.dt
    k, s, _ = out[2 * S + 1]  # the state after step k, a step between samples follows
    a, delta = jnp.array([3.0]), 1.0
    y = jnp.array([Y((k + 1) * h)])
    _, (_, v0, _) = li.step(cfg, p, s, y, a, 0.0)
    _, (_, v1, _) = li.step(cfg, p, s, y, a + delta, 0.0)
    np.testing.assert_allclose(v1 - v0, h * delta, rtol=1e-9)


@pytest.mark.parametrize("c1,c2", [(40.0, 400.0), (40.0, 1000.0), (300.0, 50.0)])
def test_ndo_exact_step_is_the_matrix_exponential(x64, c1, c2):
    p = ndo.NDOParams(c1=jnp.array([c1]), c2=jnp.array([c2]))
    s = ndo.NDOState(oa=jnp.array([0.3]), ob=jnp.array([-2.0]))
    x2, f, h = jnp.array([0.7]), jnp.array([-1.2]), 3e-3
    ua, ub = ndo.forcing(p, x2, f)
    A = jnp.array([[-c1, 1.0, ua[0]], [-c2, 0.0, ub[0]], [0.0, 0.0, 0.0]])  # augmented: u held
    ref = jax.scipy.linalg.expm(A * h) @ jnp.array([s.oa[0], s.ob[0], 1.0])
    got = ndo.step_exact(h, p, s, x2, f)
    np.testing.assert_allclose([got.oa[0], got.ob[0]], ref[:2], rtol=1e-10, atol=1e-12)
    # first-order hold: x2 linear from x2 to x2_next, u(t) = u0 + u1 t; augmented state (O2, 1, t)
    x2n = jnp.array([-0.4])
    u1a, u1b = (c2 - c1 * c1) * (x2n - x2)[0] / h, -c2 * c1 * (x2n - x2)[0] / h
    A4 = jnp.array([[-c1, 1.0, ua[0], u1a], [-c2, 0.0, ub[0], u1b], [0, 0, 0, 0], [0, 0, 1.0, 0]])
    ref = jax.scipy.linalg.expm(A4 * h) @ jnp.array([s.oa[0], s.ob[0], 1.0, 0.0])
    got = ndo.step_exact(h, p, s, x2, f, x2n)
    np.testing.assert_allclose([got.oa[0], got.ob[0]], ref[:2], rtol=1e-10, atol=1e-12)


def test_ndo_exact_and_implicit_are_stable_at_any_step(x64):
    """h c1 = 40: explicit Euler diverges, the exact and implicit steps converge to d̂ = −f."""
    p = ndo.NDOParams(c1=jnp.array([4000.0]), c2=jnp.array([4e6]))
    x2, f = jnp.array([0.0]), jnp.array([3.0])
    for kind, ok in (("euler", False), ("implicit", True), ("exact", True)):
        s = ndo.init(p, x2)
        for _ in range(200):
            s = ndo.make_step(kind)(1e-2, p, s, x2, f)
        d = float(ndo.estimate(p, s, x2)[0])
        assert (abs(d + 3.0) < 1e-6) == ok, (kind, d)
    # the double pole c1² = 4 c2 (the paper's gains): the series branch has a finite gradient
    g = jax.grad(lambda c: ndo.step_exact(1e-3, ndo.NDOParams(c1=c, c2=jnp.array([400.0])),
                                          ndo.NDOState(jnp.array([1.0]), jnp.array([1.0])), x2, f).oa.sum())
    assert np.isfinite(g(jnp.array([40.0])))


GAINS = ["observer.l1", "observer.l2", "observer.l3", "observer.ndo_c1", "observer.ndo_c2",
         "controller.k1", "controller.K"]


CLOSED_LOOP = ["run.horizon=0.4", "run.dt=1e-3", "run.steady_start=0.0", "run.save_every=1",
               "observer.discretization='implicit'", "observer.ndo_discretization='exact'", "plant.q0=[0.3, -0.2]"]


def closed_loop_mse(dt_name, checkpoint=False):
    """The exact implicit loop's mse as a jitted function of the gains (first entries), and their
    config values."""
    sim = short_sim(f"run.dtype='{dt_name}'", base=CLOSED_LOOP)
    loop = sim.loop._replace(config=dataclasses.replace(sim.loop.config, checkpoint=checkpoint))
    build = config.param_builder(sim.config, GAINS)
    x0 = np.array([float(np.ravel(config.get_field(sim.config, g))[0]) for g in GAINS])
    return jax.jit(lambda x: core.rollout(loop, build(dict(zip(GAINS, x)))).metrics["mse"]), x0


@pytest.fixture(scope="module")
def central_differences():
    """float64 central differences of the loop's mse in every gain, the mse, and the gains:
    the reference of both dtypes' test (computed once, not once per dtype)."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        f64, x0 = closed_loop_mse("float64")
        xd = jnp.asarray(x0, jnp.float64)
        fd = np.array([(f64(xd.at[i].mul(1 + 1e-5)) - f64(xd.at[i].mul(1 - 1e-5))) / (2e-5 * x0[i])
                       for i in range(len(GAINS))])
        return fd, float(f64(xd)), x0
    finally:
        jax.config.update("jax_enable_x64", old)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_closed_loop_gradient_matches_central_differences(x64, dtype, central_differences):
    """Exact (unsmoothed) implicit loop: d mse / d gain by reverse mode (checkpointed scan) and
    forward mode equals float64 central differences, for every observer/NDO/controller gain."""
    fd, mse, x0 = central_differences
    f, _ = closed_loop_mse(dtype, checkpoint=True)
    x = jnp.asarray(x0, jnp.float32 if dtype == "float32" else jnp.float64)
    rtol = 2e-2 if dtype == "float32" else 1e-4
    for g in (jax.grad(f)(x), jax.jacfwd(f)(x)):
        g = np.asarray(g, np.float64)
        assert np.all(np.isfinite(g)), g
        np.testing.assert_allclose(g, fd, rtol=rtol, err_msg=str(dict(zip(GAINS, g / fd))))
    assert np.all(np.abs(fd) > 1e-6 * mse)  # every gain really matters here


def test_explicit_path_is_unchanged_by_default():
    """The schema default stays the paper's explicit form (Table 3 is tests/test_loop.py's)."""
    raw = config.load_raw(None, ["run.horizon=0.5", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"])
    for key in ("discretization", "ndo_discretization"):  # the packaged paper case names both
        raw["observer"].pop(key)
    cfg = config.validate(raw)
    assert cfg["observer"]["discretization"] == "explicit"
    assert cfg["observer"]["ndo_discretization"] == "euler"
    with pytest.raises(config.ConfigError, match="observer.discretization"):
        short_sim("observer.discretization='backward'")


def test_multirate_closed_loop_still_tracks():
    """The implicit loop sampled every 5th step (200 Hz at dt = 1 ms) stays within a few times
    the every-step error (the explicit form needs 10 kHz for that, tests/test_loop.py)."""
    from diffctrl import runner as common
    imp = "observer.discretization='implicit'"
    smoke = "task.track_tol_deg=360"  # the window t >= 0.1 s lies in the start-up transient
    fast = common.run(short_sim(imp, smoke)).metrics
    slow = common.run(short_sim("run.sample_every=5", imp, smoke)).metrics
    assert int(slow["status"]) == 0 and int(fast["status"]) == 0
    assert np.all(np.asarray(slow["mae_steady_deg"]) < 3.0 * np.asarray(fast["mae_steady_deg"]))
