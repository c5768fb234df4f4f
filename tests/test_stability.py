"""diffctrl.stability: multipliers of a loop with known poles, the monodromy against the step
Jacobian's powers, and the LTI model at an equilibrium against the simulated small-signal
response of the nonlinear loop (float64)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config, stability
from diffctrl.plants import two_link

pytestmark = pytest.mark.usefixtures("x64_module")

Q_STAR = [0.3, 0.2]  # rad: gravity torques of both joints > 0 (off the deadzone's break), unsaturated
CONSTANT = ["reference.preset='custom'", f"reference.offset={Q_STAR}", "reference.amplitude=[[0.0], [0.0]]",
            "reference.omega=[[0.0], [0.0]]", "reference.phase=[[0.0], [0.0]]", "disturbance.amplitude=[0.0, 0.0]",
            f"plant.q0={Q_STAR}"]
RUN = ["run.dtype=float64", "run.save_every=1"]
SETTLE = 1500  # steps (3 s) to the equilibrium: the slowest modes are |λ| <= 0.99 per step


def pd_sim(Kp, Kd):
    """PD + gravity on the exact model (delta 0), no deadzone, no saturation, constant reference."""
    raw = config.load_raw(None, RUN + CONSTANT + [
        "run.horizon=4.0", "run.steady_start=1.0", "plant.delta=0.0", "actuator.deadzone='none'",
        "actuator.saturation=false", "observer.ndo_discretization='exact'"])
    raw["controller"] = {"kind": "pd_gravity", "Kp": Kp, "Kd": Kd}
    raw["task"] = {"constraint": [100.0, 100.0]}
    return config.build(config.validate(raw))


def pd_closed_form(Kp, Kd, c1, c2, h):
    """The discretised linear loop by hand.  On the sliding set at rest the implicit observer is
    an exact finite-difference filter (diffctrl.observers.levant_implicit, (I2)/(I4)): q̂_k = q_k,
    q̂̇_k = (3 q_k − 4 q_{k−1} + q_{k−2}) / 2h, independent of its gains and of the model input, so
    the NDO (which the PD law does not read) contributes its own modes e^{h s}, s² + c1 s + c2 = 0
    (exact step), and the plant δq̈ = M*⁻¹(δτ − G_q δq) under RK4 with the torque held gives
    x⁺ = T4(hA) x + h S4(hA) B τ (T4, S4 the degree-4 and degree-3 Taylor sums)."""
    p = two_link.default_params(jnp.float64)
    q = jnp.asarray(Q_STAR)
    M = np.asarray(two_link.mass_matrix(p, q))
    Gq = np.asarray(jax.jacfwd(lambda q_: two_link.gravity(p, q_))(q))
    I, Z, Mi = np.eye(2), np.zeros((2, 2)), np.linalg.inv(M)
    hA = h * np.block([[Z, I], [-Mi @ Gq, Z]])
    P = [np.linalg.matrix_power(hA, i) for i in range(5)]
    T4 = P[0] + P[1] + P[2] / 2 + P[3] / 6 + P[4] / 24
    Bd = h * (P[0] + P[1] / 2 + P[2] / 6 + P[3] / 24) @ np.vstack([Z, Mi])
    Kp, Kd = np.diag(Kp), np.diag(Kd)
    K0, K1, K2 = -Kp - 1.5 * Kd / h + Gq, 2 * Kd / h, -0.5 * Kd / h  # τ = K0 q_k + K1 q_{k−1} + K2 q_{k−2}
    Phi = np.zeros((8, 8))  # state (q_k, q̇_k, q_{k−1}, q_{k−2}) − equilibrium
    Phi[:4, :4] = T4
    Phi[:4, :2] += Bd @ K0
    Phi[:4, 4:6], Phi[:4, 6:8] = Bd @ K1, Bd @ K2
    Phi[4:6, 0:2], Phi[6:8, 4:6] = I, I
    ndo = np.exp(h * np.repeat(np.roots([1.0, c1, c2]), 2))
    return np.concatenate([np.linalg.eigvals(Phi), ndo])


@pytest.fixture(scope="module")
def pd_case():
    Kp, Kd = [400.0, 300.0], [20.0, 10.0]
    sim = pd_sim(Kp, Kd)
    return sim, stability.equilibrium(sim.loop, sim.params, SETTLE), pd_closed_form(Kp, Kd, 40.0, 400.0, sim.loop.config.dt)


def test_multipliers_of_pd_gravity_match_the_closed_form(pd_case):
    _, eq, expected = pd_case
    assert eq.residual < 1e-12
    lam = list(eq.eigenvalues)
    for mu in sorted(expected, key=abs, reverse=True):  # each expected mode is a multiplier of the loop
        j = int(np.argmin([abs(mu - x) for x in lam]))
        assert abs(lam[j] - mu) <= 1e-6, (mu, lam[j])
        lam.pop(j)
    assert max(abs(x) for x in lam) <= 1e-6, lam  # the other states add no mode (a delay line: 0)
    assert eq.margin == pytest.approx(1 - max(abs(expected)), abs=1e-6)


def test_monodromy_over_a_constant_reference_is_the_power_of_the_step(pd_case):
    """With F time-invariant Φ = A^N: ln|μ_i| = N ln|λ_i| for the largest mode."""
    sim, eq, _ = pd_case
    fl = stability.monodromy(sim.loop, sim.params, SETTLE, 20)
    assert fl.log_abs[0] == pytest.approx(20 * np.log(abs(eq.eigenvalues[0])), abs=1e-6)
    assert fl.radius_step == pytest.approx(abs(eq.eigenvalues[0]), abs=1e-8)
    assert fl.margin_step == pytest.approx(eq.margin, abs=1e-8)


OMEGA = np.array([1.0, 3.0, 10.0, 30.0, 100.0])  # rad/s


def test_lti_model_matches_the_small_signal_response_of_the_paper_loop():
    """A sine of 0.01 N·m on joint 1's torque at 5 frequencies: the simulated gain and phase of
    e = q − x_d on both joints match C (zI − A)⁻¹ B + D (the issue asks 2 % / 2°; the model is
    exact to first order, so 1e-4 / 0.01° here)."""
    sim = config.load(None, RUN + CONSTANT + ["run.horizon=4.0", "run.steady_start=1.0"])
    settle = SETTLE
    eq = stability.equilibrium(sim.loop, sim.params, settle)
    assert eq.margin > 0 and eq.residual < 1e-10
    H = eq.frequency_response(OMEGA)[:, :, 0]  # (5, n): e per N·m on joint 1
    dt, amp = sim.loop.config.dt, 1e-2
    n_settle, n_fit = 1000, 3200  # 2 s for the transient, then 6.4 s (>= one period of 1 rad/s)
    t = dt * np.arange(n_settle + n_fit)
    for i, w in enumerate(OMEGA):
        u = np.zeros((t.size, 2))
        u[:, 0] = amp * np.sin(w * t)
        e = stability.input_response(sim.loop, sim.params, settle, u)[n_settle:] - eq.C @ eq.x
        tt = t[n_settle:]
        basis = np.stack([np.sin(w * tt), np.cos(w * tt), np.ones_like(tt)], axis=1)
        coef = np.linalg.lstsq(basis, e, rcond=None)[0]  # e_j = a sin + b cos + c = |G| sin(ωt + φ)
        G = (coef[0] + 1j * coef[1]) / amp
        for j in range(2):  # the target is 2 % / 2°; measured: <= 1.4e-6 and < 0.001°
            assert abs(abs(G[j]) / abs(H[i, j]) - 1) <= 1e-4, (w, j, abs(G[j]), abs(H[i, j]))
            assert abs(np.degrees(np.angle(G[j] / H[i, j]))) <= 0.01, (w, j, np.angle(G[j]), np.angle(H[i, j]))


def test_state_space_is_a_python_control_model(pd_case):
    control = pytest.importorskip("control")
    _, eq, _ = pd_case
    ss = stability.state_space(eq)
    assert isinstance(ss, control.StateSpace) and ss.dt == eq.dt
    z = np.exp(1j * 7.0 * eq.dt)
    assert np.allclose(ss(z), eq.frequency_response([7.0])[0], rtol=1e-10, atol=1e-14)
    assert np.allclose(np.sort_complex(ss.poles()), np.sort_complex(np.linalg.eigvals(eq.A)), atol=1e-8)


def test_lyapunov_exponent_is_the_floquet_exponent_and_differentiable():
    """On the paper's periodic orbit (reference alone, dt 5e-3 here) the one-tangent estimate
    equals the monodromy's slowest exponent ln max|μ| / T within 1 %, and its forward-mode
    derivative in controller.K equals central differences within 1 %."""
    from diffctrl import analysis

    sim, start, N = analysis.periodic_case(config.load_raw(None, ["run.dt=5e-3", "run.steady_start=2.0"]))
    fl = stability.monodromy(sim.loop, sim.params, start, N)
    build = config.param_builder(sim.config, ["controller.K"])
    lyap = lambda K: stability.lyapunov_exponent(sim.loop, build({"controller.K": K}), start, N)
    dlyap = jax.jit(lambda K, dK: jax.jvp(lyap, (K,), (dK,)))  # one compile: values and derivative
    K, h = jnp.asarray(5.0), 1e-4
    value, slope = dlyap(K, jnp.asarray(1.0))
    assert abs(float(value) / fl.exponents[0] - 1) <= 0.01, (float(value), fl.exponents[0])
    fd = (float(dlyap(K + h, 0.0)[0]) - float(dlyap(K - h, 0.0)[0])) / (2 * h)
    assert abs(float(slope) / fd - 1) <= 0.01, (float(slope), fd)


def test_period_jacobian_of_a_multi_rate_loop_is_the_product_of_its_step_jacobians():
    """The paper loop sampled every 4th step (implicit observer, float64): the Jacobian of the
    4-step map from a sample step is A_{k+3} A_{k+2} A_{k+1} A_k of diffctrl.linear (each step's
    own jacfwd), its carry is the rollout's, and vmap over a gain gives each gain's own Jacobian."""
    from diffctrl import linear

    S, k = 4, 40
    sim = config.load(None, RUN + ["run.sample_every=4", "run.horizon=0.2", "run.steady_start=0.1"])
    loop, lay = sim.loop, linear.layout(sim.loop, sim.params)
    carry = linear.run_to(loop, sim.params, k)
    phi, end = jax.jit(lambda p, c: stability.period_jacobian(loop, p, c, k, S, lay=lay))(sim.params, carry)
    lin = linear.linearize(loop, sim.params, list(range(k, k + S)), inputs=())
    prod = lin.A[3] @ lin.A[2] @ lin.A[1] @ lin.A[0]
    assert np.linalg.norm(prod) > 1.0  # a real product, not a zero matrix
    np.testing.assert_allclose(np.asarray(phi), prod, rtol=0, atol=1e-9 * np.abs(prod).max())
    np.testing.assert_allclose(np.asarray(lay.pack(end)), np.asarray(lay.pack(linear.run_to(loop, sim.params, k + S))),
                               rtol=1e-12, atol=1e-12)
    build = config.param_builder(sim.config, ["controller.K"])
    Ks = jnp.asarray([[5.0, 5.0], [20.0, 10.0]])
    batch = jax.jit(jax.vmap(lambda K: stability.period_jacobian(
        loop, build({"controller.K": K}), linear.run_to(loop, build({"controller.K": K}), k), k, S, lay=lay)[0]))(Ks)
    for K, phi_K in zip(Ks, np.asarray(batch)):
        p = build({"controller.K": K})
        one = stability.period_jacobian(loop, p, linear.run_to(loop, p, k), k, S, lay=lay)[0]
        np.testing.assert_allclose(phi_K, np.asarray(one), rtol=1e-10, atol=1e-12)
    assert not np.allclose(np.asarray(batch[0]), np.asarray(batch[1]))  # the gain moves the map
    fl = stability.Floquet.from_matrix(phi, start=k, n_steps=S, dt=loop.config.dt, names=lay.names)
    assert np.exp(fl.log_abs[0]) == pytest.approx(np.abs(np.linalg.eigvals(prod)).max(), rel=1e-8)


def test_monodromy_is_the_product_of_the_step_jacobians_along_the_moving_loop():
    """The paper loop (moving reference, disturbance, implicit observer; float64) over 40 steps of
    its transient: monodromy's rescaled product (one jacfwd per step, the carry its primal) has
    the multipliers of the product of linearize's A_k (each step's own jacfwd from the rollout's
    carries)."""
    from diffctrl import linear

    k, n = 300, 40
    sim = config.load(None, RUN + ["run.horizon=1.0", "run.steady_start=0.5"])
    fl = stability.monodromy(sim.loop, sim.params, k, n)
    A = linear.linearize(sim.loop, sim.params, list(range(k, k + n)), inputs=()).A
    prod = np.eye(A.shape[1])
    for a in A:
        prod = a @ prod
    lam = np.linalg.eigvals(prod)
    lam = lam[np.argsort(-np.abs(lam), kind="stable")]
    assert 1e-3 < abs(lam[0]) < 1  # a contracting, non-trivial product
    np.testing.assert_allclose(fl.log_abs[:4], np.log(np.abs(lam[:4])), rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.abs(fl.angle[:4]), np.abs(np.angle(lam[:4])), rtol=0, atol=1e-6)
