"""The multi-rate Kalman observer (``observer.discretization = "kalman"``, Eq. (K1)-(K8) of
diffctrl.observers.kalman): its discretization against Van Loan's integral, its gain against
scipy's DARE, convergence on a double integrator with a known disturbance, stability of a
linearised multi-rate arm loop, one-line errors for bad values, vmap, float32 and float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from diffctrl import cli, config, core, linear, stability
from diffctrl.core import ObserverInput
from diffctrl.errors import ConfigError
from diffctrl.observers import hybrid, kalman
from diffctrl.plants.common import RigidBodyModel
from tests.conftest import short_sim

pytestmark = pytest.mark.usefixtures("x64_module")  # float32 where a test says so (run.dtype, astype)
H = 0.05  # the JAKA's 20 Hz sampling period


def chain(dim):
    return np.diag(np.ones(dim - 1), 1)  # the continuous chain of integrators, x_i' = x_{i+1}


@pytest.mark.parametrize("dim", [3, 4])
def test_transition_and_noise_are_the_exact_discretization_of_the_chain(dim):
    A, h = chain(dim), 0.013
    np.testing.assert_allclose(np.asarray(kalman.transition(h, dim)), scipy.linalg.expm(A * h), rtol=1e-13, atol=1e-15)
    # Van Loan (1978): expm([[-A, E q E'], [0, A']] h) = [[., Phi^-1 Q], [0, Phi']]
    q = 3.7
    E = np.zeros((dim, 1)); E[-1] = 1.0
    M = scipy.linalg.expm(np.block([[-A, q * E @ E.T], [np.zeros((dim, dim)), A.T]]) * h)
    Phi = M[dim:, dim:].T
    Q = Phi @ M[:dim, dim:]
    np.testing.assert_allclose(q * h ** (2 * dim - 1) * np.diag(h ** -np.arange(dim)) @ kalman.unit_noise(dim)
                               @ np.diag(h ** -np.arange(dim)), Q, rtol=1e-10)


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("q,r", [(1.0, 1e-4), (1e3, 1e-4), (1e-2, 1e-3), (1e6, 1e-5)])
def test_steady_gain_solves_the_dare(order, q, r):
    """(K5)-(K8) in the state's units against scipy's DARE on the unscaled sampled system."""
    dim = order + 2
    p = kalman.KalmanParams(q=jnp.array([q], jnp.float64), r=jnp.array([r], jnp.float64), coulomb=0.0, coulomb_vel=0.01)
    K = np.asarray(kalman.steady_gain(p, H, dim))[0]
    Phi = scipy.linalg.expm(chain(dim) * H)
    S = np.diag(H ** -np.arange(dim))
    Q = q * H ** (2 * dim - 1) * S @ kalman.unit_noise(dim) @ S
    c = np.eye(dim)[:1]
    P = scipy.linalg.solve_discrete_are(Phi.T, c.T, Q, np.array([[r * r]]))
    K_ref = (P @ c.T / (c @ P @ c.T + r * r))[:, 0]
    np.testing.assert_allclose(K, K_ref, rtol=1e-8)
    # the filter it makes is stable over a sampling period: |eig(Phi (I - K c))| < 1
    assert np.abs(np.linalg.eigvals(Phi @ (np.eye(dim) - np.outer(K, c)))).max() < 1.0


def test_steady_gain_float32_matches_float64_and_has_gradients():
    p64 = kalman.KalmanParams(q=jnp.array([1.0, 100.0]), r=jnp.array([1e-4, 1e-4]), coulomb=0.0, coulomb_vel=0.01)
    p32 = p64._replace(q=p64.q.astype(jnp.float32), r=p64.r.astype(jnp.float32))
    for dim in (3, 4):
        K64, K32 = (np.asarray(kalman.steady_gain(p, H, dim)) for p in (p64, p32))
        np.testing.assert_allclose(K32, K64, rtol=2e-4)
        g = jax.grad(lambda q: kalman.steady_gain(p64._replace(q=q), H, dim)[:, 2].sum())(p64.q)
        assert np.all(np.isfinite(g)) and np.all(np.asarray(g) > 0)  # more process noise: a faster d correction


# -- the observer component on a unit-mass double integrator q'' = tau + d ---------------------

UNIT = RigidBodyModel(n=1, mass_matrix=None, coriolis=None, gravity=None,
                      terms=lambda p, q, qd, v: (jnp.eye(1, dtype=q.dtype), jnp.zeros_like(q), jnp.zeros_like(q)))


def observe(d, order=1, q=1e2, r=1e-4, h=0.01, S=5, T=6.0, aligned=True, dtype=jnp.float64, fc=0.0, fc_model=0.0,
            vc=0.05, u=lambda t: jnp.sin(3.0 * t)):
    """The observer on q'' = u(t) - fc tanh(q'/vc) + d(t) (exact, sampled every S steps of h, u known
    to the model, its Coulomb term fc_model): per step, the estimate errors (q̂ - q, q̂̇ - q̇, d̂ - d_a)
    at t_k, d_a = d - fc tanh(q'/vc) the lumped disturbance the controller compensates."""
    cfg = hybrid.HybridConfig(dt=h, sample_every=S, discretization="kalman", kf_order=order, aligned=aligned)
    obs = hybrid.make_hybrid_observer(cfg, UNIT)
    p = hybrid.HybridParams(levant=None, ndo=None, model=None,
                            kalman=kalman.KalmanParams(q=jnp.array([q], dtype), r=jnp.array([r], dtype),
                                                       coulomb=jnp.array([fc_model], dtype),
                                                       coulomb_vel=jnp.asarray(vc, dtype)))
    n = int(round(T / h))
    sub = 20  # the true arm integrated finer than the control step (RK-free: exact for u, d smooth enough)

    def body(c, k):
        x, v, s, tau = c  # true q, q', the observer state, the torque of the last step
        t = k * h
        fresh = (k % S == 0).astype(dtype)
        s, out = obs.step(p, s, ObserverInput(y=x, tau=tau, fresh=fresh))
        err = jnp.concatenate([out.q_hat - x, out.qd_hat - v, out.d_hat - d(t) + fc * jnp.tanh(v / vc)])
        tau = u(t)[None].astype(dtype)
        hs = h / sub
        for i in range(sub):  # midpoint rule on [t, t + h] with tau held
            tm = t + (i + 0.5) * hs
            a = tau + d(tm) - fc * jnp.tanh(v / vc)
            x, v = x + hs * v + 0.5 * hs * hs * a, v + hs * a
        return (x, v, s, tau), err

    x0 = jnp.array([0.3], dtype)
    c0 = (x0, jnp.zeros(1, dtype), obs.init(p, x0), jnp.zeros(1, dtype))
    return np.asarray(jax.lax.scan(body, c0, jnp.arange(n))[1])


def test_constant_disturbance_is_estimated_exactly_with_the_random_walk_model():
    e = observe(lambda t: 2.0 + 0.0 * t)
    assert np.abs(e[0, 2]) > 1.0  # d̂ starts at 0
    np.testing.assert_allclose(e[-50:], 0.0, atol=1e-6)  # the model is exact: the error decays to 0


def test_ramp_disturbance_needs_the_integrated_random_walk():
    ramp = lambda t: 0.5 * t
    e1, e2 = observe(ramp, order=1), observe(ramp, order=2)
    np.testing.assert_allclose(e2[-50:], 0.0, atol=1e-6)  # exact model: error -> 0
    assert np.abs(e1[-50:, 2]).min() > 1e-3  # a random walk lags a ramp by a constant


@pytest.mark.parametrize("order", [1, 2])
def test_sinusoidal_disturbance_error_is_the_models_extrapolation_error(order):
    """A fast design (bandwidth near Nyquist) on d = A sin(w t): d̂ is d's degree-(order - 1)
    extrapolation from the samples, held (order 1) or ramped (order 2) between them, so
    max|d̂ - d| / A = c (w H)^order with c of order 1: halving w divides it by 2^order
    (measured c = 1.46 and 1.64).  The random walk misses ~11 % at the JAKA's w H = 0.075;
    the integrated random walk 0.9 %: the issue's "right to ~10 % between samples" needs order 2."""
    rel = []
    for w in (1.5, 0.75):
        e = observe(lambda t: 1.5 * jnp.sin(w * t), order=order, q=1e6, T=12.0)
        rel.append(np.abs(e[-600:, 2]).max() / 1.5 / (w * H) ** order)
    assert 1.0 < rel[0] < 2.0 and abs(rel[1] / rel[0] - 1.0) < 0.02, rel


def test_an_identified_coulomb_friction_leaves_only_the_disturbance_to_estimate():
    """(K1'): with the friction in the filter's model (kf_coulomb = fc) the lumped d̂ it hands over
    (its d plus the friction term) follows d - fc tanh(q'/vc) through the velocity reversals
    (q' ~ sin 3t); without it each reversal is a step of 2 fc in d that the filter meets at the
    next samples.  What is left with it: a reversal inside a control step, where the friction is
    evaluated at the step's start and held (measured: mean |d̂ - d_a| 0.017 against 0.10, q̂ 8x better)."""
    d, u = lambda t: 0.2 * jnp.sin(t), lambda t: 3.0 * jnp.cos(3.0 * t)
    known = observe(d, order=2, q=1e4, fc=0.5, fc_model=0.5, T=4.0, u=u)[-200:]
    unknown = observe(d, order=2, q=1e4, fc=0.5, fc_model=0.0, T=4.0, u=u)[-200:]
    mean = lambda e, i: np.abs(e[:, i]).mean()
    assert mean(known, 2) < mean(unknown, 2) / 4 and mean(known, 0) < mean(unknown, 0) / 5
    assert mean(known, 2) < 0.05 * 0.5


def test_aligned_false_is_the_one_step_model_prediction():
    d = lambda t: 2.0 + 0.0 * t
    e_a, e_p = observe(d, T=2.0), observe(d, T=2.0, aligned=False)
    # once converged the prediction for t_{k+1}, compared with the state at t_k, is off by h q̇ + ...
    assert np.abs(e_a[-20:, :2]).max() < 1e-6 and np.abs(e_p[-20:, 0]).max() > 1e-4


# -- in the loop -------------------------------------------------------------------------------

MULTI = ["observer.discretization='kalman'", "observer.aligned=true", "run.dt=0.01", "run.sample_every=5",
         "run.substeps=10", "run.horizon=2.0", "run.steady_start=1.0", "observer.kf_q=1e4"]


def period_multipliers(sim, settle: int, S: int = 5):
    """|mu| of the S-step period map of a loop at rest on a held reference (its Jacobian by
    diffctrl.stability.period_jacobian on diffctrl.linear's state vector, as
    experiments/jaka_stability.py), the rest state found by Newton on G(x) - x from the state
    after ``settle`` steps; and the residual."""
    loop, params = sim.loop, sim.params
    lay = linear.layout(loop, params)
    c0 = linear.run_to(loop, params, settle)

    @jax.jit
    def period(x):  # (Phi, G(x)): the period map's Jacobian and value at x, one compile for both
        phi, end = stability.period_jacobian(loop, params, lay.unpack(x, c0), settle, S, lay=lay)
        return phi, lay.pack(end)

    x0 = lay.pack(c0)
    for _ in range(2):  # Newton (the slowest mode is still ~1e-7 off after the settling)
        phi, g = period(x0)
        x0 = x0 - jnp.linalg.solve(phi - jnp.eye(x0.size), g - x0)
    phi, g = period(x0)
    return np.abs(np.linalg.eigvals(np.asarray(phi))), float(np.abs(np.asarray(g - x0)).max())


HELD = ["disturbance.amplitude=0.0", "actuator.deadzone='none'", "reference.kind='sum_of_sines'",
        "reference.preset='custom'", "run.dtype='float64'"]


def test_linearised_two_link_loop_at_100hz_control_20hz_sampling_is_stable():
    """The 2-DOF loop at 100 Hz / 20 Hz linearised at rest (disturbance and deadzone off): every
    multiplier per sampling period inside the unit circle."""
    sim = short_sim(*MULTI, *HELD, "reference.offset=[0.3, -0.2]",
                    "reference.amplitude=[[0.0], [0.0]]", "reference.omega=[[0.0], [0.0]]",
                    "reference.phase=[[0.0], [0.0]]", "plant.q0=[0.3, -0.2]", "controller.k1=10.0",
                    "controller.K=2.0")  # gains for a 100 Hz loop (the paper's k1 = 100 is for 2 kHz)
    mu, res = period_multipliers(sim, 400)
    assert res < 1e-10 and mu.max() < 1.0, (res, mu.max())


def test_a_bad_value_of_each_new_field_is_one_line_naming_it(capsys, tmp_path):
    for field, value in (("kf_q", "-1.0"), ("kf_r", "0.0"), ("kf_order", "3"), ("kf_coulomb", "-0.1"),
                         ("kf_coulomb_vel", "0.0"), ("discretization", "'kalmann'")):
        with pytest.raises(ConfigError, match=f"observer.{field}"):
            short_sim("observer.discretization='kalman'", f"observer.{field}={value}")
        rc = cli.main(["simulate", "--no-plots", "--set", "run.horizon=0.1", "--set", "run.steady_start=0.05",
                       "--set", "observer.discretization='kalman'", "--set", f"observer.{field}={value}",
                       "--out", str(tmp_path / "o")])
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and f"observer.{field}" in err[0], err


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_vmap_over_kf_q_matches_a_loop_in_each_dtype(dtype):
    sim = short_sim(*MULTI, f"run.dtype='{dtype}'")
    build = config.param_builder(sim.config, ["observer.kf_q"])
    run = jax.jit(lambda q: core.rollout(sim.loop, build({"observer.kf_q": q})).metrics["mae_steady_deg"])
    qs = jnp.asarray([1e2, 1e4, 1e6], jnp.dtype(dtype))
    batched = np.asarray(jax.vmap(run)(qs))
    looped = np.stack([np.asarray(run(q)) for q in qs])
    tol = 1e-3 if dtype == "float32" else 1e-10  # float32: a closed loop of 200 steps rounds differently batched
    np.testing.assert_allclose(batched, looped, rtol=tol)
    assert np.all(np.isfinite(batched)) and batched.max() < 1.0  # tracks (deg), no divergence at 20 Hz
    assert batched.dtype == np.dtype(dtype)


def test_jaka_kf_config_is_the_paper_config_but_its_observer():
    import tomllib

    from diffctrl.jobs import reproduce

    assert reproduce.CASES["jaka_kf"] == "jaka_paper_kf.toml"
    paper, kf = (tomllib.loads(config.packaged_config(n).read_text()) for n in ("jaka_paper.toml", "jaka_paper_kf.toml"))
    assert {k: v for k, v in paper.items() if k != "observer"} == {k: v for k, v in kf.items() if k != "observer"}
    assert kf["observer"]["discretization"] == "kalman" and kf["observer"]["aligned"] is True
    assert {k: v for k, v in kf["observer"].items() if not k.startswith("kf_")} == {
        **paper["observer"], "discretization": "kalman", "aligned": True}
