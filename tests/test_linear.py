"""diffctrl.linear: the step hook of core changes nothing, the state vector holds the dynamic
states only, and the step Jacobians equal central differences of the step (float64)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import core, linear
from tests.conftest import short_sim

F64 = ["run.dtype=float64", "run.horizon=2.0", "run.steady_start=1.0", "run.save_every=1"]
INSTANTS = [5, 150, 400, 700, 999]  # start-up (saturated), transient, steady


def test_the_step_hook_leaves_the_rollout_bit_identical():
    """core.step with no extra input is the rollout's step, and zero extra inputs change no bit."""
    sim = short_sim()
    loop, params = sim.loop, sim.params
    traj = jax.jit(lambda p: core.rollout(loop, p, trajectory=True).trajectory)(params)
    n = loop.config.n_joints
    zero = core.ExtraInput(torque=jnp.zeros((n,), jnp.float32), xd=jnp.zeros((n,), jnp.float32))

    def manual(p, extra):
        def body(c, k):
            c, rec = core.step(loop, p, c, k, extra=extra)
            return c, rec
        return jax.lax.scan(body, core.init_carry(loop, p), jnp.arange(loop.config.n_steps, dtype=jnp.int32))[1]

    for extra in (None, zero):
        recs = jax.jit(manual)(params, extra)
        for name in ("q", "qd", "q_hat", "d_hat", "tau_cmd", "tau_applied"):
            assert np.array_equal(np.asarray(getattr(recs, name)), np.asarray(getattr(traj, name))), name


@pytest.fixture(scope="module")
def paper64(x64_module):
    sim = short_sim(base=F64)
    lin = linear.linearize(sim.loop, sim.params, INSTANTS, inputs=("torque", "reference"))
    return sim, lin


def test_the_state_vector_of_the_paper_case(paper64):
    sim, lin = paper64
    lay = linear.layout(sim.loop, sim.params)
    leaves = [n.split("[")[0] for n in lay.names]
    assert list(dict.fromkeys(leaves)) == [
        "plant.q", "plant.qd", "actuator.u_prev", "observer.levant.z0", "observer.levant.z1",
        "observer.levant.z2", "observer.levant.z0c", "observer.levant.a", "observer.ndo.oa", "observer.ndo.ob",
        "tau_model"]
    assert lay.dim == 22 and lin.A.shape == (5, 22, 22) and lin.B.shape == (5, 22, 4)
    reasons = dict(lay.excluded)
    assert "clock" in reasons["observer.levant.tau"] and "constant" in reasons["actuator.humps.0"]
    assert "metrics" in reasons["tau_prev"] and "sample_every" in reasons["y_held"]
    # no constant is left in: no state has a unit row of A at every instant (it would add a
    # multiplier 1; off the sliding set z2's row is a unit row at one instant, k = 5)
    eye = np.eye(lay.dim)
    unit = np.array([[np.array_equal(A[i], eye[i]) for i in range(lay.dim)] for A in lin.A])
    assert not unit.all(axis=0).any(), [lay.names[i] for i in np.flatnonzero(unit.all(axis=0))]
    # and x round-trips through the carry
    c = core.init_carry(sim.loop, sim.params)
    assert np.array_equal(np.asarray(lay.pack(lay.unpack(lay.pack(c) + 1.0, c))), np.asarray(lay.pack(c)) + 1.0)


def test_the_error_output_and_its_input_matrices(paper64):
    """e_k = q_k − x_d(t_k) − δx_d: C picks plant.q, D is −I on the reference offset, 0 on the torque."""
    _, lin = paper64
    n = 2
    C = np.zeros((n, lin.A.shape[1]))
    C[:, :n] = np.eye(n)
    for Ck, Dk in zip(lin.C, lin.D):
        assert np.array_equal(Ck, C)
        assert np.array_equal(Dk, np.concatenate([np.zeros((n, n)), -np.eye(n)], axis=1))


def test_step_jacobian_matches_central_differences(paper64):
    """[A_k B_k] against central differences of the step at 5 instants: relative error <= 1e-6."""
    sim, lin = paper64
    lay = linear.layout(sim.loop, sim.params)
    f = linear.step_map(sim.loop, sim.params, lay, ("torque", "reference"))
    c0 = core.init_carry(sim.loop, sim.params)  # the leaves outside x are the same at every step here
    d, p = lin.A.shape[1], lin.B.shape[2]
    F = jax.jit(jax.vmap(lambda k, x, w: f(c0, k, x, w)[0], in_axes=(None, 0, 0)))
    for i, k in enumerate(lin.k):
        z = np.concatenate([lin.x[i], np.zeros(p)])
        eps = 1e-7 * np.maximum(1.0, np.abs(z))  # small: the implicit observer is piecewise smooth
        Z = np.concatenate([z + np.diag(eps), z - np.diag(eps)])
        out = np.asarray(F(jnp.int32(k), jnp.asarray(Z[:, :d]), jnp.asarray(Z[:, d:])))
        fd = ((out[:d + p] - out[d + p:]) / (2 * eps[:, None])).T
        ad = np.concatenate([lin.A[i], lin.B[i]], axis=1)
        assert np.linalg.norm(ad - fd) <= 1e-6 * np.linalg.norm(fd), (k, np.linalg.norm(ad - fd) / np.linalg.norm(fd))


def test_bad_arguments_name_the_value():
    sim = short_sim()
    with pytest.raises(ValueError, match="inputs = \\['force'\\]"):
        linear.linearize(sim.loop, sim.params, [0], inputs=("force",))
    with pytest.raises(ValueError, match="steps must lie in \\[0, n_steps = 500\\)"):
        linear.linearize(sim.loop, sim.params, [500])
