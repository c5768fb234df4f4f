"""BLF backstepping controller, Eq. (25)-(40)."""
import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import core
from diffctrl.controllers import blf
from diffctrl.plants import two_link
from tests.conftest import short_sim


def rho_log(k, x1, xd):
    """Eq. (30) as printed (log form), valid away from e = 0."""
    e = x1 - xd
    return k / (2 * e) * np.log((k + e + xd) * (k - xd) / ((k - e - xd) * (k + xd)))


def test_rho_stable_form_equals_eq30_and_eq31_limit(x64):
    k = 2.5
    rng = np.random.default_rng(0)
    xd = rng.uniform(-2.0, 2.0, 500)
    x1 = np.clip(xd + rng.uniform(-0.4, 0.4, 500), -2.45, 2.45)
    got = np.asarray(blf.rho(jnp.asarray(k), jnp.asarray(x1), jnp.asarray(xd)))
    np.testing.assert_allclose(got, rho_log(k, x1, xd), rtol=1e-9)
    # Eq. (31): the limit at e = 0
    np.testing.assert_allclose(blf.rho(jnp.asarray(k), jnp.asarray(xd), jnp.asarray(xd)), k**2 / (k**2 - xd**2),
                               rtol=1e-14)


def test_rho_float32_accurate_near_zero_error(x64):
    """float32 keeps ~1e-6 relative accuracy for tiny e, where Eq. (30) is 0/0."""
    k, xd = 3.0, 1.7
    for e in (1e-9, 1e-7, 1e-5, 1e-3, 1e-1):
        exact = float(blf.rho(jnp.float64(k), jnp.float64(xd + e), jnp.float64(xd)))
        f32 = float(blf.rho(jnp.float32(k), jnp.float32(xd) + jnp.float32(e), jnp.float32(xd)))
        assert abs(f32 - exact) / exact < 2e-6, (e, f32, exact)


def test_rho_gradient_finite_at_zero_error():
    g = jax.grad(lambda x1: blf.rho(jnp.float32(2.0), x1, jnp.float32(0.5)))(jnp.float32(0.5))
    assert np.isfinite(g)


def test_alpha_dot_by_jvp_matches_finite_difference(x64):
    """α̇ along a trajectory: the JVP used by the controller equals d/dt α(x1(t), x_d(t), ẋ_d(t))."""
    sim = short_sim("run.dtype='float64'")
    p = sim.params.controller
    ref = lambda t: sim.loop.reference(sim.params.reference, t)
    x1 = lambda t: jnp.array([0.3 * jnp.sin(2 * t) + 1.0, -0.2 * t])
    a = lambda t: blf.alpha(p, x1(t), ref(t).xd, ref(t).xd_dot)
    t, h = 0.7, 1e-5
    fd = (a(t + h) - a(t - h)) / (2 * h)
    r = ref(t)
    x1dot = jax.jacfwd(x1)(t)
    _, jvp = jax.jvp(lambda u, v, w: blf.alpha(p, u, v, w), (x1(t), r.xd, r.xd_dot), (x1dot, r.xd_dot, r.xd_ddot))
    np.testing.assert_allclose(jvp, fd, rtol=1e-7)


def test_lyapunov_derivative_is_negative_for_nominal_plant(x64):
    """With the nominal plant, exact states and d̂ = d = 0, V2 of Eq. (34) decreases: Eq. (41)."""
    sim = short_sim("run.dtype='float64'")
    p = sim.params.controller
    model = two_link.MODEL
    ctrl = blf.make_blf_controller(blf.BLFConfig(), model)
    rng = np.random.default_rng(1)
    for _ in range(20):
        t = rng.uniform(0, 10)
        r = sim.loop.reference(sim.params.reference, t)
        q = r.xd + rng.uniform(-0.5, 0.5, 2)
        qd = rng.normal(size=2)
        obs = core.ObserverOutput(q_hat=q, qd_hat=qd, qdd_hat=q * 0, d_hat=q * 0, f=q * 0)
        _, tau = ctrl.step(p, (), core.ControllerInput(t=t, y=q, obs=obs, ref=r))
        M, Cqd, G = model.terms(p.model, q, qd, qd)
        qdd = jnp.linalg.solve(M, tau - Cqd - G)

        def V2(q_, qd_, t_):
            r_ = sim.loop.reference(sim.params.reference, t_)
            e = q_ - r_.xd
            k2 = p.k_a**2
            # ∫0^e σ k²/(k² − (σ + x_d)²) dσ in closed form
            s = lambda u: -0.5 * k2 * jnp.log(k2 - (u + r_.xd) ** 2) - 0.5 * p.k_a * r_.xd * jnp.log(
                (p.k_a + u + r_.xd) / (p.k_a - u - r_.xd))
            V1 = jnp.sum(s(e) - s(0.0))
            z = qd_ - blf.alpha(p, q_, r_.xd, r_.xd_dot)
            return V1 + 0.5 * z @ model.mass_matrix(p.model, q_) @ z

        _, dV = jax.jvp(V2, (q, qd, jnp.asarray(t)), (qd, qdd, jnp.asarray(1.0)))
        e = q - r.xd
        z = qd - blf.alpha(p, q, r.xd, r.xd_dot)
        k2 = p.k_a**2
        predicted = -jnp.sum(p.k1 * k2 * e**2 / (k2 - q**2)) - jnp.sum(p.K * z**2)
        np.testing.assert_allclose(dV, predicted, rtol=1e-7, atol=1e-9)
        assert dV < 0


def _pd_controller(kp, kd):
    """Plain PD + gravity compensation (test reference for the barrier test)."""
    def step(params, state, inputs):
        r, obs = inputs.ref, inputs.obs
        G = two_link.gravity(params.model, obs.q_hat)
        return state, kp * (r.xd - obs.q_hat) + kd * (r.xd_dot - obs.qd_hat) + G

    return core.Component(lambda p: (), step)


def test_blf_keeps_output_inside_tight_bound_where_pd_breaches():
    """Tight barrier k_a just above max |x_d| over the start-up transient (2 rad initial error)."""
    sim = short_sim("controller.k_a=[2.75, 2.2]", "controller.k1=20.0", base=[
        "run.horizon=4.0", "run.dt=1e-4", "run.steady_start=1.0", "run.save_every=1"])
    blf_m = jax.jit(lambda p: core.rollout(sim.loop, p).metrics)(sim.params)
    assert int(blf_m["status"]) == 0
    assert np.all(np.asarray(blf_m["max_abs_q"]) < np.array([2.75, 2.2]))
    pd_loop = sim.loop._replace(controller=_pd_controller(400.0, 10.0))
    pd_m = jax.jit(lambda p: core.rollout(pd_loop, p).metrics)(sim.params)
    assert bool(pd_m["constraint_violated"]) and int(pd_m["status"]) == 2
    # the PD is not a strawman: once settled it tracks to within a degree
    assert np.all(np.asarray(pd_m["mae_steady_deg"]) < 1.0)
