"""Physics of the 2-DOF model, Eq. (46) with the corrected C21 and G1."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config
from diffctrl.plants import common, two_link
from diffctrl.plants.two_link import coriolis_matrix, default_params, gravity, mass_matrix


def random_states(n, seed=0, dtype=jnp.float64):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    q = jax.random.uniform(k1, (n, 2), dtype, -np.pi, np.pi)
    qd = jax.random.normal(k2, (n, 2), dtype) * 3.0
    return q, qd


def test_mass_matrix_symmetric_positive_definite(x64):
    p = default_params(jnp.float64)
    q, _ = random_states(200)
    M = jax.vmap(lambda q_: mass_matrix(p, q_))(q)
    np.testing.assert_allclose(M, jnp.swapaxes(M, 1, 2), atol=1e-14)
    assert np.all(np.linalg.eigvalsh(np.asarray(M)) > 1e-4)


def test_mdot_minus_2c_is_skew_symmetric(x64):
    p = default_params(jnp.float64)
    q, qd = random_states(200, seed=1)

    def N(q_, qd_):
        _, Mdot = jax.jvp(lambda x: mass_matrix(p, x), (q_,), (qd_,))
        return Mdot - 2.0 * coriolis_matrix(p, q_, qd_)

    S = jax.vmap(N)(q, qd)
    np.testing.assert_allclose(S, -jnp.swapaxes(S, 1, 2), atol=1e-12)
    assert np.max(np.abs(S)) > 1e-3  # not trivially zero


def test_printed_c21_sign_would_break_skew_symmetry(x64):
    """The paper's printed −m2 l1 l2 q̇1 sin q2 is the typo: it makes Ṁ − 2C non-skew."""
    p = default_params(jnp.float64)
    q, qd = jnp.array([0.3, 0.9]), jnp.array([1.0, -0.5])
    C = coriolis_matrix(p, q, qd).at[1, 0].multiply(-1.0)
    _, Mdot = jax.jvp(lambda x: mass_matrix(p, x), (q,), (qd,))
    S = Mdot - 2.0 * C
    assert abs(S[0, 1] + S[1, 0]) > 1e-2


def test_gravity_is_gradient_of_potential(x64):
    p = default_params(jnp.float64)
    q, _ = random_states(50, seed=2)
    G = jax.vmap(lambda q_: gravity(p, q_))(q)
    dV = jax.vmap(jax.grad(lambda q_: two_link.potential_energy(p, q_)))(q)
    np.testing.assert_allclose(G, dV, rtol=1e-12, atol=1e-12)


def test_christoffel_coriolis_matches_analytic(x64):
    """The generic C(q, q̇) v from JVPs of M (used for MJX) equals Eq. (46)'s C."""
    p = default_params(jnp.float64)
    cv = common.christoffel_coriolis(mass_matrix)
    q, qd = random_states(20, seed=3)
    v = jax.random.normal(jax.random.PRNGKey(9), (20, 2), jnp.float64)
    got = jax.vmap(lambda a, b, c: cv(p, a, b, c))(q, qd, v)
    want = jax.vmap(lambda a, b, c: coriolis_matrix(p, a, b) @ c)(q, qd, v)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def test_terms_match_public_functions(x64):
    p = default_params(jnp.float64)
    q, qd = random_states(5, seed=4)
    for a, b in zip(q, qd):
        M, Cv, G = two_link.MODEL.terms(p, a, b, b)
        np.testing.assert_allclose(M, mass_matrix(p, a))
        np.testing.assert_allclose(Cv, coriolis_matrix(p, a, b) @ b)
        np.testing.assert_allclose(G, gravity(p, a))


@pytest.mark.parametrize("delta", [0.0, 0.2])
def test_free_arm_conserves_energy(x64, delta):
    """No torque, no disturbance, no friction: RK4 keeps the energy to ~1e-8 over 2 s."""
    sim = config.load(overrides=["run.dtype='float64'", "disturbance.amplitude=0.0"])
    pp = sim.params.plant._replace(delta=jnp.asarray(delta), q0=jnp.array([0.4, -1.0]),
                                   qd0=jnp.array([2.0, -1.5]))
    dt = 1e-3
    plant = two_link.make_plant(two_link.PlantConfig(dt=dt, substeps=1))
    from diffctrl.core import PlantInput

    def body(s, k):
        s, _ = plant.step(pp, s, PlantInput(tau=jnp.zeros(2), t=k * dt))
        return s, two_link.energy(pp.model, s.q, s.qd)

    _, E = jax.lax.scan(body, plant.init(pp), jnp.arange(2000))
    E0 = two_link.energy(pp.model, pp.q0, pp.qd0)
    assert np.max(np.abs(np.asarray(E) - E0)) / abs(float(E0)) < 1e-7


def test_solve_spd_matches_numpy(x64):
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 6):
        A = rng.normal(size=(n, n))
        M = A @ A.T + n * np.eye(n)
        b = rng.normal(size=n)
        np.testing.assert_allclose(common.solve_spd(jnp.asarray(M), jnp.asarray(b)), np.linalg.solve(M, b),
                                   rtol=1e-10)
