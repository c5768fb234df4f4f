"""The JAKA Zu 7 (paper section 4.2, Table 2) as an MJX plant, and its nominal rigid-body model.

The arm is ``diffctrl/models/jaka_zu7.xml`` (the URDF's kinematic and inertial data, see the
XML's header and docs/paper-notes.md (section "JAKA Zu 7")).  Its masses and inertias are the URDF's steel-density CAD
figures (91.9 kg in all); both the nominal model and the true plant scale them uniformly so the
arm weighs ``total_mass`` (22 kg by default), keeping the centres of mass.  The scale and every
other number enter as traced params: the mjx.Model is closed over and its ``body_mass`` /
``body_inertia`` fields are replaced inside the functions.

Nominal model (what the observer and controller see), M(q) q̈ + C(q, q̇) q̇ + G(q) = τ (Eq. (1)):

* M(q) is MJX's composite-rigid-body mass matrix (``kinematics``, ``com_pos``, ``crb``, ``full_m``);
* G(q) is MJX's bias force (recursive Newton–Euler) at q̇ = 0;
* C(q, q̇) v with the Christoffel C (the choice that makes Ṁ − 2C skew-symmetric): the
  velocity part of the bias, c(q, a) = C(q, a) a = Σ_jk Γ_ijk a_j a_k, is a quadratic form with
  Γ symmetric in (j, k), so by polarisation C(q, q̇) v = ¼ [c(q, q̇ + v) − c(q, q̇ − v)].  G and
  the two velocity passes (q̇ ± v) share one kinematics pass.  For v = q̇ (the observer's C q̇)
  one velocity pass suffices: C q̇ = bias(q̇) − G.  G alone needs no velocity pass.

True plant (what the controller acts on): the same arm with link masses and inertias
(1 + error) × nominal, joint friction τ_f = b q̇ + f_c tanh(q̇ / v_c) (viscous and smoothed
Coulomb) and the external disturbance τ_d(t) of Eq. (48), stepped by ``mjx.step`` (MuJoCo's
semi-implicit Euler) ``substeps`` times per control period with the torque held.  The torque
enters through the model's motors (gear 1), friction and τ_d through ``qfrc_applied``, both
evaluated at the start of each physics step.
"""
from __future__ import annotations

import contextlib
import copy
import functools
import importlib.resources
import io
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()) as _printed:  # mujoco.mjx prints "Failed to import warp: ..."
    from mujoco import mjx                                 # when the optional Warp backend is absent
sys.stdout.write("".join(line for line in _printed.getvalue().splitlines(keepends=True)
                         if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp"))))

from diffctrl.core import Component, PlantOutput
from diffctrl.disturbances import DisturbanceParams, external_torque
from diffctrl.errors import ConfigError
from diffctrl.plants.common import RigidBodyModel
from diffctrl.spec import BuildContext, Field, PlantKind, config_class

N_JOINTS = 6
MODEL_FILE = "jaka_zu7.xml"
PHYSICS_DT = 1e-3  # s: the MuJoCo timestep of the packaged JAKA configs (run.dt / run.substeps)


@functools.cache
def load_mj_model() -> mujoco.MjModel:
    """The packaged JAKA Zu 7 MJCF with the URDF's (unscaled) inertial figures."""
    with importlib.resources.as_file(importlib.resources.files("diffctrl.models") / MODEL_FILE) as path:
        return mujoco.MjModel.from_xml_path(str(path))


def effort_limits() -> np.ndarray:
    """The motors' torque limits (N·m), the upper end of the model's ctrlrange, (6,)."""
    return load_mj_model().actuator_ctrlrange[:, 1].copy()


class ArmInertia(NamedTuple):
    """The arm's inertial parameters, the params of :func:`make_model`; principal axes and
    centres of mass stay those of the MJCF."""

    mass: jax.Array  # (nbody,) body masses, kg (world and fixed base included)
    inertia: jax.Array  # (nbody, 3) principal moments of inertia, kg·m²


def scaled_inertia(total_mass, dtype) -> ArmInertia:
    """The MJCF's inertial figures scaled uniformly so that all bodies weigh ``total_mass``."""
    mj = load_mj_model()
    s = jnp.asarray(total_mass, dtype) / float(mj.body_mass.sum())
    return ArmInertia(mass=s * jnp.asarray(mj.body_mass, dtype), inertia=s * jnp.asarray(mj.body_inertia, dtype))


def _cast(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def put(mj: mujoco.MjModel, dtype) -> tuple[mjx.Model, mjx.Data]:
    """mjx.Model and a template mjx.Data with float leaves in ``dtype``."""
    m = mjx.put_model(mj)
    return _cast(m, dtype), _cast(mjx.make_data(m), dtype)


def with_inertia(m: mjx.Model, p: ArmInertia) -> mjx.Model:
    """``m`` with the link masses and inertias of ``p`` (what every model pass starts from)."""
    return m.replace(body_mass=p.mass, body_inertia=p.inertia)


def make_model(m: mjx.Model, d0: mjx.Data) -> RigidBodyModel:
    """The nominal rigid-body model of ``m`` (no friction, no disturbance) as a RigidBodyModel.

    Params: :class:`ArmInertia`.  ``terms`` shares one kinematics pass between M, C v and G.
    """

    def position_pass(p: ArmInertia, q):
        mp = with_inertia(m, p)
        d = mjx.com_pos(mp, mjx.kinematics(mp, d0.replace(qpos=q)))
        return mp, d

    def gravity_of(mp, d):
        """G(q): Newton–Euler at q̇ = 0.  ``d`` has qvel = cvel = cdof_dot = 0 (d0's zeros), so
        no velocity pass (com_vel) is needed."""
        return mjx.rne(mp, d).qfrc_bias

    def bias(mp, d, qvel):
        """qfrc_bias = C(q, q̇) q̇ + G(q) at velocity qvel (batched over leading axes of qvel)."""
        f = lambda v: mjx.rne(mp, mjx.com_vel(mp, d.replace(qvel=v))).qfrc_bias
        return jax.vmap(f)(qvel)

    def velocity_terms(mp, d, qd, v):
        """(C(q, q̇) v, G(q)) from one batched Newton–Euler call.  v is q̇ (the observer's call):
        velocities (0, q̇), C q̇ = c(q, q̇) = bias(q̇) − G.  Otherwise velocities (0, q̇ + v,
        q̇ − v) and the polarisation.  ``v is qd`` is a trace-time identity test: equal values
        in different arrays take the general path, which gives the same result.  (One batched
        call beats G apart from the velocity passes: experiments/profile_jaka.py.)"""
        if v is qd:
            b = bias(mp, d, jnp.stack([jnp.zeros_like(qd), qd]))
            return b[1] - b[0], b[0]
        b = bias(mp, d, jnp.stack([jnp.zeros_like(qd), qd + v, qd - v]))
        return 0.25 * (b[1] - b[2]), b[0]

    def mass_matrix(p, q):
        mp, d = position_pass(p, q)
        return mjx.full_m(mp, mjx.crb(mp, d))

    def gravity(p, q):
        return gravity_of(*position_pass(p, q))

    def coriolis(p, q, qd, v):
        mp, d = position_pass(p, q)
        b = bias(mp, d, jnp.stack([qd + v, qd - v]))
        return 0.25 * (b[0] - b[1])

    def terms(p, q, qd, v):
        mp, d = position_pass(p, q)
        M = mjx.full_m(mp, mjx.crb(mp, d))
        Cv, G = velocity_terms(mp, d, qd, v)
        return M, Cv, G

    return RigidBodyModel(n=m.nv, mass_matrix=mass_matrix, coriolis=coriolis, gravity=gravity, terms=terms)


# ----------------------------------------------------------------------------------------------
# Config section ``[plant]`` with kind = "jaka" (registered, imported lazily, in diffctrl.config.kinds): each field
# declared once, here; the static one (joint_limits) is also PlantConfig's attribute.

FIELDS = {
    "kind": Field("str", "jaka"),
    "total_mass": Field("float", 22.0, gt=0, unit="kg", doc="the URDF's masses and inertias are scaled uniformly to this total"),
    "mass_error": Field("vec", 0.0, gt=-1, doc="true link masses = (1 + mass_error) nominal, per moving link"),
    "inertia_error": Field("vec", 0.0, gt=-1, doc="true link inertias = (1 + inertia_error) nominal"),
    "viscous": Field("vec", 0.0, ge=0, unit="N·m·s/rad"),
    "coulomb": Field("vec", 0.0, ge=0, unit="N·m"),
    "coulomb_vel": Field("float", 0.01, gt=0, unit="rad/s", doc="width of the tanh Coulomb term"),
    "joint_limits": Field("bool", True, doc="MuJoCo joint-limit constraints in the true plant"),
    "q0": Field("vec", 0.0, unit="rad"), "qd0": Field("vec", 0.0, unit="rad/s"),
}


# ----------------------------------------------------------------------------------------------
# The plant component.


@config_class(FIELDS)
class PlantConfig:
    """The plant's static config: the loop's rates plus joint_limits (FIELDS: MuJoCo joint-limit
    constraints, one Newton solver iteration), declared there once."""

    dt: float  # control period: the plant advances this much per step
    substeps: int  # physics steps per control period (timestep dt / substeps)


class PlantParams(NamedTuple):
    inertia: ArmInertia  # the true arm's masses and inertias
    viscous: jax.Array  # (6,) viscous joint friction b, N·m·s/rad
    coulomb: jax.Array  # (6,) Coulomb joint friction f_c, N·m
    coulomb_vel: jax.Array  # () velocity scale v_c of the tanh, rad/s
    disturbance: DisturbanceParams  # Eq. (48)
    q0: jax.Array  # (6,) initial position
    qd0: jax.Array  # (6,) initial velocity


class PlantState(NamedTuple):
    q: jax.Array
    qd: jax.Array


def physics_model(cfg: PlantConfig, dtype) -> tuple[mjx.Model, mjx.Data]:
    """The true plant's mjx.Model (see :func:`physics_mj_model`) and template mjx.Data."""
    return put(physics_mj_model(cfg), dtype)


def physics_mj_model(cfg: PlantConfig) -> mujoco.MjModel:
    """The true plant's MjModel (unscaled inertia): timestep dt / substeps; joint limits solved by
    one Newton iteration (``while_loop``-free, so reverse-mode differentiable) or switched off."""
    mj = copy.copy(load_mj_model())
    mj.opt.timestep = cfg.dt / cfg.substeps
    mj.opt.iterations = 1
    mj.opt.ls_iterations = 4
    # Springs and dampers: the model has none (stiffness and damping 0), so their pass is skipped
    # (the step is bit-identical, tests/test_jaka.py); contacts and Euler's implicit damping are
    # already off in the MJCF (no geoms, no damping).  The warm start stays: each control step
    # rebuilds mjx.Data from the template (qacc_warmstart = 0), and with a joint limit active the
    # solver's one Newton iteration from q̈ = 0 or from the unconstrained q̈ differ (up to 1 rad/s
    # in one step when the arm hits a limit at speed), so switching it off would change results.
    if not np.any(mj.jnt_stiffness) and not np.any(mj.dof_damping):
        mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SPRING | mujoco.mjtDisableBit.mjDSBL_DAMPER
    if not cfg.joint_limits:
        mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_LIMIT
    return mj


def friction(p: PlantParams, qd) -> jax.Array:
    """τ_f = b q̇ + f_c tanh(q̇ / v_c), (6,)."""
    return p.viscous * qd + p.coulomb * jnp.tanh(qd / p.coulomb_vel)


def make_plant(cfg: PlantConfig, dtype) -> Component:
    """Plant component: ``substeps`` ``mjx.step`` calls per control period, torque held."""
    m, d0 = physics_model(cfg, dtype)
    h = cfg.dt / cfg.substeps

    def init(params: PlantParams) -> PlantState:
        return PlantState(q=params.q0, qd=params.qd0)

    def step(params: PlantParams, state: PlantState, inputs):
        mp = with_inertia(m, params.inertia)

        def physics_step(x, i):
            q, qd = x
            t = inputs.t + i.astype(q.dtype) * h
            qfrc = external_torque(params.disturbance, t) - friction(params, qd)
            d = mjx.step(mp, d0.replace(qpos=q, qvel=qd, ctrl=inputs.tau, qfrc_applied=qfrc))
            return (d.qpos, d.qvel), d.qacc

        (q, qd), qacc = jax.lax.scan(physics_step, (state.q, state.qd), jnp.arange(cfg.substeps))
        return PlantState(q=q, qd=qd), PlantOutput(q=state.q, qd=state.qd, qdd=qacc[0])

    return Component(init, step)


def _make(sec: dict, ctx: BuildContext):
    act, limit = ctx.cfg["actuator"], effort_limits()  # the model's motors clamp at these limits
    if not act["saturation"]:
        raise ConfigError(f"actuator.saturation must be true for plant.kind = 'jaka' "
                          f"(its motors clamp at {limit.tolist()} N·m), got false")
    if np.any(np.asarray(act["tau_max"]) > limit):
        raise ConfigError(f"actuator.tau_max must not exceed the JAKA motors' effort limits "
                          f"{limit.tolist()} N·m, got {act['tau_max']}")
    plant = make_plant(PlantConfig.from_section(sec, ctx), ctx.dtype)
    return plant, make_model(*put(load_mj_model(), ctx.dtype))


def kind_params(v: dict, ctx: BuildContext):
    """(true plant params, nominal ArmInertia) from the section's values (traceable)."""
    nominal = scaled_inertia(v["total_mass"], ctx.dtype)
    one = jnp.ones((2,), ctx.dtype)  # world and fixed base: no error (they do not move)
    true = ArmInertia(mass=nominal.mass * jnp.concatenate([one, 1.0 + v["mass_error"]]),
                      inertia=nominal.inertia * jnp.concatenate([one, 1.0 + v["inertia_error"]])[:, None])
    params = PlantParams(inertia=true, viscous=v["viscous"], coulomb=v["coulomb"], coulomb_vel=v["coulomb_vel"],
                         disturbance=ctx.disturbance, q0=v["q0"], qd0=v["qd0"])
    return params, nominal


KIND = PlantKind(fields=FIELDS, n_joints=lambda sec: N_JOINTS, make=_make, params=kind_params, config=PlantConfig)


def rate_overrides(f_ctrl: int, f_samp: int, physics_dt: float = PHYSICS_DT) -> list[str]:
    """The ``run.*`` overrides that put the arm at control rate ``f_ctrl`` and position sampling
    ``f_samp`` (Hz; f_ctrl a multiple of f_samp) with the physics step kept at ``physics_dt``
    (experiments/jaka_rates.py's rate sweep)."""
    every, sub = f_ctrl // f_samp, int(round(1.0 / (f_ctrl * physics_dt)))
    if every * f_samp != f_ctrl or sub < 1:
        raise ValueError(f"control rate {f_ctrl} Hz must be a multiple of the sampling rate {f_samp} Hz "
                         f"and at most 1/physics_dt = {1.0 / physics_dt:g} Hz")
    save = max(f_ctrl // 100, 1)
    return [f"run.dt={1.0 / f_ctrl!r}", f"run.sample_every={every}", f"run.substeps={sub}", f"run.save_every={save}"]
