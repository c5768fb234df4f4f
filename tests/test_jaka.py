"""JAKA Zu 7: MJCF kinematics vs the paper's Table 2, MJX dynamics vs plain MuJoCo, the MJX
plant (and reverse mode through its step), and the closed loop (tracking, vmap) on short horizons."""
import copy
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from diffctrl import config, core
from diffctrl.core import PlantInput
from diffctrl.disturbances import DisturbanceParams
from diffctrl.plants import mjx_arm

ROOT = Path(__file__).resolve().parents[1]
CONFIG_1KHZ = config.packaged_config("jaka_1khz.toml")
CONFIG_PAPER = config.packaged_config("jaka_paper.toml")
SEED = 20240611

# Table 2 (modified D-H, Craig): a_{i-1} (mm), alpha_{i-1} (deg), d_i (mm); theta_i = q_i.
TABLE_2 = [(0.0, 0.0, 143.4), (0.0, 90.0, 0.0), (360.0, 0.0, 0.0), (303.5, 0.0, -115.0),
           (0.0, 90.0, 113.5), (0.0, -90.0, 107.0)]
D1_SHIFT = 0.1434 - 0.12015  # the URDF's d1 is 23.25 mm shorter (a shift along the J1 axis)


def craig_fk(q):
    """Frames 1..6 of Table 2: T_i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(q_i) TransZ(d_i)."""
    T, frames = np.eye(4), []
    for (a, alpha, d), th in zip(TABLE_2, q):
        a, d, al = a / 1000.0, d / 1000.0, np.deg2rad(alpha)
        ca, sa, ct, st = np.cos(al), np.sin(al), np.cos(th), np.sin(th)
        T = T @ np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d],
                          [st * sa, ct * sa, ca, ca * d], [0, 0, 0, 1]])
        frames.append(T.copy())
    return frames


def random_states(n, rng):
    mj = mjx_arm.load_mj_model()
    lo, hi = mj.jnt_range[:, 0], mj.jnt_range[:, 1]
    return [(rng.uniform(lo, hi), rng.uniform(-2, 2, 6), rng.uniform(-2, 2, 6)) for _ in range(n)]


def full_m(mj, d, q):
    d.qpos[:] = q
    mujoco.mj_forward(mj, d)
    M = np.zeros((mj.nv, mj.nv))
    mujoco.mj_fullM(mj, d, M)
    return M


def christoffel_cv(mj, q, qd, v, h=1e-6):
    """C(q, q̇) v with C_ij = Σ_k ½(∂_k M_ij + ∂_j M_ik − ∂_i M_jk) q̇_k, from central
    differences of plain MuJoCo's mass matrix (float64)."""
    d = mujoco.MjData(mj)
    dM = np.stack([(full_m(mj, d, q + h * e) - full_m(mj, d, q - h * e)) / (2 * h) for e in np.eye(len(q))])
    # dM[k, i, j] = ∂M_ij / ∂q_k
    return 0.5 * (np.einsum("kij,k,j->i", dM, qd, v) + np.einsum("jik,k,j->i", dM, qd, v)
                  - np.einsum("ijk,j,k->i", dM, v, qd))


def scaled_mujoco(total_mass=22.0):
    """Plain MuJoCo with the same uniform scaling as the MJX model (derived constants redone)."""
    mj = copy.copy(mjx_arm.load_mj_model())
    p = mjx_arm.scaled_inertia(total_mass, jnp.float32)
    mj.body_mass[:] = np.asarray(p.mass, np.float64)
    mj.body_inertia[:] = np.asarray(p.inertia, np.float64)
    mujoco.mj_setConst(mj, mujoco.MjData(mj))
    return mj, p


@pytest.fixture(scope="module")
def nominal():
    return mjx_arm.make_model(*mjx_arm.put(mjx_arm.load_mj_model(), jnp.float32))


def test_model_data():
    mj = mjx_arm.load_mj_model()
    assert (mj.nq, mj.nv, mj.nu, mj.ngeom) == (6, 6, 6, 0)
    np.testing.assert_allclose(mj.body_mass.sum(), 91.9115, rtol=1e-6)  # the URDF's figures
    p = mjx_arm.scaled_inertia(22.0, jnp.float32)
    np.testing.assert_allclose(float(p.mass.sum()), 22.0, rtol=1e-6)
    assert np.all(mj.dof_armature == 0) and np.all(mj.dof_damping == 0) and np.all(mj.dof_frictionloss == 0)
    np.testing.assert_array_equal(mjx_arm.effort_limits(), [150, 150, 150, 28, 28, 28])


def test_forward_kinematics_matches_table_2():
    mj = mjx_arm.load_mj_model()
    d = mujoco.MjData(mj)
    for q, _, _ in random_states(20, np.random.default_rng(SEED)):
        d.qpos[:] = q
        mujoco.mj_kinematics(mj, d)
        for i, T in enumerate(craig_fk(q)):
            body = i + 2  # world, Link_0, then Link_1..Link_6
            # positions to 0.1 mm: the URDF writes a3 = 303.53 mm, d4 = -115.01 mm
            np.testing.assert_allclose(d.xpos[body] + [0, 0, D1_SHIFT], T[:3, 3], atol=1e-4)
            np.testing.assert_allclose(d.xmat[body].reshape(3, 3), T[:3, :3], atol=1e-9)


def test_mass_matrix_and_bias_match_mujoco(nominal):
    mj, p = scaled_mujoco()
    d = mujoco.MjData(mj)
    terms = jax.jit(nominal.terms)
    for q, qd, v in random_states(5, np.random.default_rng(SEED)):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(mj, d)
        M_ref = full_m(mj, d, q)
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        M, Cqd, G = terms(p, f32(q), f32(qd), f32(qd))
        np.testing.assert_allclose(M, M_ref, rtol=1e-4, atol=1e-5 * np.abs(M_ref).max())
        bias = np.asarray(Cqd + G)
        np.testing.assert_allclose(bias, d.qfrc_bias, atol=1e-4 * np.abs(d.qfrc_bias).max())
        # the polarised C v is the Christoffel C (the one with M' - 2C skew-symmetric)
        _, Cv, _ = terms(p, f32(q), f32(qd), f32(v))
        Cv_ref = christoffel_cv(mj, q, qd, v)
        np.testing.assert_allclose(Cv, Cv_ref, atol=2e-4 * np.abs(Cv_ref).max())
        assert np.abs(Cv).max() > 1e-2  # not trivially zero
        np.testing.assert_allclose(nominal.gravity(p, f32(q)), G, rtol=1e-6, atol=1e-6)


def test_observer_call_of_terms_matches_the_general_path_and_mujoco(nominal):
    """terms(p, q, q̇, q̇) with v the very array q̇ takes the two-pass path (C q̇ = bias(q̇) − G);
    it must agree with the three-pass polarisation (same values, another array) and with plain
    MuJoCo's bias force."""
    mj, p = scaled_mujoco()
    d = mujoco.MjData(mj)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    fast = jax.jit(lambda p_, q, qd: nominal.terms(p_, q, qd, qd))
    general = jax.jit(lambda p_, q, qd: nominal.terms(p_, q, qd, qd * 1.0 + 0.0 * q))
    for q, qd, _ in random_states(5, np.random.default_rng(SEED + 1)):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(mj, d)
        M, Cqd, G = fast(p, f32(q), f32(qd))
        M2, Cqd2, G2 = general(p, f32(q), f32(qd))
        scale = np.abs(d.qfrc_bias).max()
        np.testing.assert_allclose(M, M2, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(G, G2, rtol=1e-6, atol=1e-6 * scale)
        np.testing.assert_allclose(Cqd, Cqd2, atol=1e-5 * scale)
        np.testing.assert_allclose(np.asarray(Cqd + G), d.qfrc_bias, atol=1e-4 * scale)
        np.testing.assert_allclose(G, d.qfrc_bias - christoffel_cv(mj, q, qd, qd), atol=2e-4 * scale)


def test_physics_solver_flags_leave_the_step_unchanged():
    """The plant's solver settings (springs and dampers off) against MuJoCo's defaults: one
    mjx.step, as the plant steps it (mjx.Data rebuilt from the template), from every state of an
    arm falling open loop for 1 s onto its joint limits (limits active in many of them) agrees
    to float32 round-off (the zero passive force is no longer added; the limit solve amplifies
    the last bits to ~1e-5 relative)."""
    from mujoco import mjx

    new = mjx_arm.physics_mj_model(mjx_arm.PlantConfig(dt=1e-3, substeps=1))
    old = copy.copy(new)
    old.opt.disableflags = mjx_arm.load_mj_model().opt.disableflags
    assert new.opt.disableflags != old.opt.disableflags
    m_new, d0 = mjx_arm.put(new, jnp.float32)
    m_old, _ = mjx_arm.put(old, jnp.float32)

    def one(m, q, qd):
        d = mjx.step(m, d0.replace(qpos=q, qvel=qd, ctrl=jnp.zeros(6)))
        return d.qpos, d.qvel, d._impl.efc_force

    def step(x, _):
        q, qd, f = one(m_new, *x)
        return (q, qd), (x[0], x[1], f)

    x0 = (jnp.asarray([0.3, 0.5, -0.4, 0.2, 0.6, 0.1], jnp.float32), jnp.zeros(6, jnp.float32))
    Q, QD, F = jax.jit(lambda: jax.lax.scan(step, x0, None, length=1000)[1])()
    assert np.sum(np.abs(np.asarray(F)).max(axis=1) > 0) > 100  # many steps with a limit active
    a = jax.jit(jax.vmap(lambda q, qd: one(m_new, q, qd)))(Q, QD)
    b = jax.jit(jax.vmap(lambda q, qd: one(m_old, q, qd)))(Q, QD)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5 * float(np.abs(np.asarray(y)).max()))


def _plant(**overrides):
    """A 1 kHz true plant (masses +10 %, inertias -10 %) without friction or disturbance."""
    plant = mjx_arm.make_plant(mjx_arm.PlantConfig(dt=1e-3, substeps=1), jnp.float32)
    sec = config.validate_section("plant", {"kind": "jaka", "mass_error": 0.1, "inertia_error": -0.1,
                                            "q0": [0.3, 0.5, -0.4, 0.2, 0.6, 0.1], **overrides},
                                  mjx_arm.FIELDS, 6)
    z = jnp.zeros(6)
    dist = DisturbanceParams(amplitude=z, rise_rate=jnp.float32(0.0), omega=z, phase=z)
    ctx = config.BuildContext(n=6, dtype=jnp.float32, dt=1e-3, substeps=1, sample_every=1,
                              model=None, nominal=None, regressor=None, disturbance=dist, cfg={})
    v = {k: jnp.asarray(sec[k], jnp.float32) for k, f in mjx_arm.FIELDS.items() if not f.static}
    params, _ = mjx_arm.KIND.params(v, ctx)
    return plant, params


def test_gravity_compensated_true_plant_holds_still(nominal):
    plant, params = _plant()
    gravity = jax.jit(nominal.gravity)  # the true arm's G: the nominal model with the true inertia

    def run(compensate, n=200):
        step = jax.jit(plant.step)
        s = plant.init(params)
        for k in range(n):
            tau = gravity(params.inertia, s.q) if compensate else jnp.zeros(6)
            s, out = step(params, s, PlantInput(tau=tau, t=jnp.float32(k * 1e-3)))
        return s, out

    s, out = run(True)
    np.testing.assert_allclose(s.q, params.q0, atol=2e-5)
    assert np.abs(s.qd).max() < 2e-4 and np.abs(out.qdd).max() < 2e-3
    s_free, _ = run(False)
    assert np.abs(s_free.q - params.q0).max() > 1e-2  # without it the arm falls


def test_plant_friction_and_disturbance_enter_the_acceleration(nominal):
    """qdd at the start of the step = M^-1 (tau + tau_d - tau_f - C qd - G) of the true arm."""
    plant, params = _plant(coulomb=[2.0, 1.0, 0.5, 0.1, 0.05, 0.01], viscous=[1.0] * 6,
                           qd0=[0.2, -0.1, 0.3, -0.2, 0.1, 0.05])
    amp = jnp.asarray([3.0, -2.0, 1.0, 0.5, 0.2, 0.1])
    params = params._replace(disturbance=params.disturbance._replace(amplitude=amp, rise_rate=jnp.float32(1.0),
                                                                     omega=jnp.ones(6), phase=jnp.ones(6)))
    tau, t = jnp.asarray([1.0, 40.0, 10.0, 0.5, 0.1, 0.01]), jnp.float32(0.7)
    _, out = jax.jit(plant.step)(params, plant.init(params), PlantInput(tau=tau, t=t))
    M, Cqd, G = nominal.terms(params.inertia, params.q0, params.qd0, params.qd0)
    tau_d = amp * (1 - jnp.exp(-t)) * jnp.sin(t + 1.0)
    rhs = tau + tau_d - mjx_arm.friction(params, params.qd0) - Cqd - G
    np.testing.assert_allclose(M @ out.qdd, rhs, atol=1e-3 * float(jnp.abs(rhs).max()))


TRACK = ["run.horizon=0.5", "run.steady_start=0.2", "run.save_every=1"]
SCENARIO = ["plant.mass_error", "controller.k1"]  # the fields the vmap test varies


@functools.cache
def closed_loop(path):
    """The closed loop of ``path`` on 0.5 s as a function of (plant.mass_error, controller.k1),
    and that function compiled: the tracking test runs the config's own values through it and
    the vmap test's single run is the same call, so the MJX loop of 1 kHz compiles once for
    both (each compile of it costs ~20-40 s on the 2 shared cores)."""
    cfg = config.validate(config.load_raw(path, TRACK))
    loop, make = config.build_loop(cfg), config.param_builder(cfg, SCENARIO)
    run = lambda v: core.rollout(loop, make(v)).metrics
    start = {k: jnp.float32(config.get_field(cfg, k)[0]) for k in SCENARIO}  # per joint, one value for all
    return run, jax.jit(run), start


@pytest.mark.parametrize("path, tol_deg", [(CONFIG_1KHZ, 0.03), (CONFIG_PAPER, 0.6)], ids=["1kHz", "100Hz-20Hz"])
def test_closed_loop_tracks_reference(path, tol_deg):
    _, jitted, start = closed_loop(path)
    cfg = config.load(path, TRACK).config
    for k, v in start.items():
        assert config.get_field(cfg, k) == pytest.approx([float(v)] * 6, rel=1e-7)
    m = jitted(start)  # the config's own case
    assert int(m["status"]) == 0
    assert np.all(np.asarray(m["mae_steady_deg"]) < tol_deg), m["mae_steady_deg"]
    assert np.all(np.asarray(m["constraint_ratio"]) < 1.0)
    assert np.all(np.asarray(m["tau_peak"]) <= mjx_arm.effort_limits() + 1e-3)


SHORT = ["run.horizon=0.2", "run.steady_start=0.05", "run.save_every=1"]


def test_vmap_over_scenarios_matches_single_runs():
    """Three scenarios vmapped on the 1 kHz loop against the middle one run alone (the config's
    own case: the tracking test's compiled call, shared)."""
    run, jitted, start = closed_loop(CONFIG_1KHZ)
    values = {"plant.mass_error": jnp.asarray([0.0, 0.1, 0.2]), "controller.k1": jnp.asarray([30.0, 50.0, 80.0])}
    assert {k: float(v[1]) for k, v in values.items()} == {k: float(v) for k, v in start.items()}  # the config's case
    batch = np.asarray(jax.jit(jax.vmap(lambda v: run(v)["mae_steady_deg"]))(values))
    assert batch.shape == (3, 6) and np.all(np.isfinite(batch))
    assert np.abs(batch[0] - batch[2]).max() > 1e-6  # the scenarios differ
    single = np.asarray(jitted({k: v[1] for k, v in values.items()})["mae_steady_deg"])
    # the sign-driven observer turns float32 round-off (different fusion under vmap) into
    # differences of ~1e-4 deg, an order below the errors themselves
    np.testing.assert_allclose(batch[1], single, atol=3e-4)


def test_reverse_mode_through_the_mjx_step_is_the_adjoint_of_forward_mode():
    """Reverse mode through the MJX plant's step (what jax.grad of a JAKA rollout transposes at
    every step): <u, J v> = <J^T u, v> for the Jacobian of (q, qd) after one step with respect to
    (tau, q, qd), on random tangents, and both nonzero.  The closed-loop rollout's reverse mode
    is core.rollout's (tested on the 2-DOF loop); forward mode through the JAKA loop is checked
    against central differences in test_jaka_tune.  (One step: the whole loop's reverse-mode
    compile costs ~110 s on 2 cores, this one ~15 s.)"""
    plant, params = _plant(coulomb=[2.0, 1.0, 0.5, 0.1, 0.05, 0.01], viscous=[1.0] * 6,
                           qd0=[0.2, -0.1, 0.3, -0.2, 0.1, 0.05])
    s0 = plant.init(params)

    def f(x):
        tau, q, qd = x[:6], x[6:12], x[12:]
        s, _ = plant.step(params, s0._replace(q=q, qd=qd), PlantInput(tau=tau, t=jnp.float32(0.3)))
        return jnp.concatenate([s.q, s.qd])

    x0 = jnp.concatenate([jnp.asarray([5.0, -20.0, 8.0, 1.0, 0.5, 0.1]), s0.q, s0.qd])
    rng = np.random.default_rng(SEED)
    u, v = (jnp.asarray(rng.standard_normal(n), jnp.float32) for n in (12, 18))
    jvp = jax.jit(lambda v: jax.jvp(f, (x0,), (v,))[1])
    Jv = jvp(v)
    JTu = jax.jit(lambda u: jax.vjp(f, x0)[1](u)[0])(u)
    lhs, rhs = float(u @ Jv), float(JTu @ v)
    assert abs(lhs) > 1e-3 and np.all(np.isfinite(np.asarray(JTu)))
    scale = float(np.abs(np.asarray(u)) @ np.abs(np.asarray(Jv)))
    assert abs(lhs - rhs) <= 1e-5 * scale, (lhs, rhs)
    # a torque alone changes the velocity within the step (qd_{k+1} - qd_k = h M^-1 dtau)
    dtau = jvp(jnp.concatenate([jnp.ones(6), jnp.zeros(12)]))
    assert float(jnp.abs(dtau[6:]).min()) > 0


@pytest.mark.parametrize("override, field", [
    ("plant.mass_error=-1.5", "plant.mass_error"),
    ("actuator.tau_max=200.0", "actuator.tau_max"),
    ("actuator.saturation=false", "actuator.saturation"),
    ("plant.coulomb=-1.0", "plant.coulomb"),
])
def test_bad_config_is_a_config_error(override, field):
    with pytest.raises(config.ConfigError, match=field):
        config.load(CONFIG_1KHZ, SHORT + [override])
