"""The paper's 2-DOF planar arm, Eq. (46) with Table 1, and its plant component.

Point masses m1, m2 at the tips of links of length l1, l2; q measured from the horizontal.
The paper prints two typos in (46), corrected here (docs/paper-notes.md):

* C21 = **+** m2 l1 l2 q̇1 sin q2 (the printed minus makes Ṁ − 2C non-skew and the free arm
  gain energy);
* G1 = (m1 + m2) l1 g cos q1 + m2 l2 g cos(q1 + q2) (the printed (m1 l2 + m2 l1) does not fit
  the point-mass M).

The true plant (Eq. (47)–(49)) is (1 + δ)·(M q̈ + C q̇ + G) + b q̇ = τ + τ_d(t), with δ = 0.2 in
the paper, an optional viscous friction b and the external disturbance τ_d of Eq. (48).
Controllers and observers only see the nominal model (δ = 0, no τ_d, no friction).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.core import Component, PlantOutput
from diffctrl.disturbances import DisturbanceParams, external_torque
from diffctrl.plants.common import RigidBodyModel, rk4_step, solve_spd
from diffctrl.spec import BuildContext, Field, PlantKind, config_class

N_JOINTS = 2


class TwoLinkParams(NamedTuple):
    """Table 1 of the paper (SI units)."""

    m1: jax.Array
    m2: jax.Array
    l1: jax.Array
    l2: jax.Array
    g: jax.Array


def default_params(dtype=None) -> TwoLinkParams:
    """The arm of Table 1: m1 = 1.950 kg, m2 = 1.835 kg, l1 = 303.5 mm, l2 = 208 mm; g = 9.81 m/s².

    Parameters
    ----------
    dtype : jax dtype, optional
        Of the returned scalars (default: jax's default float).

    Returns
    -------
    TwoLinkParams
        Masses in kg, lengths in m, g in m/s², each a () array.
    """
    f = lambda x: jnp.asarray(x, dtype)
    return TwoLinkParams(m1=f(1.950), m2=f(1.835), l1=f(0.3035), l2=f(0.208), g=f(9.81))


def _terms(p: TwoLinkParams, q, qd, v):
    """(M(q), C(q, q̇) v, G(q)) of Eq. (46), sharing the trigonometry."""
    c1, c2, s2 = jnp.cos(q[0]), jnp.cos(q[1]), jnp.sin(q[1])
    c12 = jnp.cos(q[0] + q[1])
    l1l2 = p.l1 * p.l2
    m22 = p.m2 * p.l2 * p.l2
    m12 = m22 + p.m2 * l1l2 * c2
    m11 = p.m1 * p.l1 * p.l1 + p.m2 * (p.l1 * p.l1 + p.l2 * p.l2 + 2.0 * l1l2 * c2)
    M = jnp.stack([jnp.stack([m11, m12]), jnp.stack([m12, m22])])
    h = p.m2 * l1l2 * s2
    # C = h [[-q̇2, -(q̇1 + q̇2)], [q̇1, 0]]
    Cv = jnp.stack([-h * (qd[1] * v[0] + (qd[0] + qd[1]) * v[1]), h * qd[0] * v[0]])
    g2 = p.m2 * p.l2 * p.g * c12
    G = jnp.stack([(p.m1 + p.m2) * p.l1 * p.g * c1 + g2, g2])
    return M, Cv, G


def mass_matrix(params: TwoLinkParams, q) -> jax.Array:
    """The inertia matrix M(q) of Eq. (46).

    Parameters
    ----------
    params : TwoLinkParams
        Masses (kg), lengths (m), g (m/s²).
    q : array, (2,)
        Joint angles (rad), measured from the horizontal.

    Returns
    -------
    jax.Array, (2, 2)
        M(q) in kg·m², symmetric positive definite.
    """
    return _terms(params, q, jnp.zeros_like(q), jnp.zeros_like(q))[0]


def coriolis_matrix(params: TwoLinkParams, q, qd) -> jax.Array:
    """The Coriolis/centrifugal matrix C(q, q̇) of Eq. (46), with the corrected sign of C21
    (Ṁ − 2C is skew-symmetric).

    Parameters
    ----------
    params : TwoLinkParams
        Masses (kg), lengths (m), g (m/s²).
    q, qd : array, (2,)
        Joint angles (rad) and velocities (rad/s).

    Returns
    -------
    jax.Array, (2, 2)
        C(q, q̇) in kg·m²/s; C(q, q̇) q̇ is a torque (N·m).
    """
    h = params.m2 * params.l1 * params.l2 * jnp.sin(q[1])
    return jnp.stack([jnp.stack([-h * qd[1], -h * (qd[0] + qd[1])]),
                      jnp.stack([h * qd[0], jnp.zeros_like(h)])])


def gravity(params: TwoLinkParams, q) -> jax.Array:
    """The gravity torque G(q) of Eq. (46), with the corrected G1 = (m1 + m2) l1 g cos q1 + m2 l2 g cos(q1 + q2).

    Parameters
    ----------
    params : TwoLinkParams
        Masses (kg), lengths (m), g (m/s²).
    q : array, (2,)
        Joint angles (rad).

    Returns
    -------
    jax.Array, (2,)
        G(q) in N·m (= ∂V/∂q, see :func:`potential_energy`).
    """
    return _terms(params, q, jnp.zeros_like(q), jnp.zeros_like(q))[2]


def potential_energy(params: TwoLinkParams, q) -> jax.Array:
    """V(q) with ∂V/∂q = G(q): (m1 + m2) g l1 sin q1 + m2 g l2 sin(q1 + q2), in J; q (2,) in rad."""
    return ((params.m1 + params.m2) * params.g * params.l1 * jnp.sin(q[0])
            + params.m2 * params.g * params.l2 * jnp.sin(q[0] + q[1]))


def energy(params: TwoLinkParams, q, qd) -> jax.Array:
    """Total mechanical energy ½ q̇ᵀ M q̇ + V(q), in J; q (2,) in rad, qd (2,) in rad/s."""
    return 0.5 * qd @ mass_matrix(params, q) @ qd + potential_energy(params, q)


MODEL = RigidBodyModel(
    n=N_JOINTS,
    mass_matrix=mass_matrix,
    coriolis=lambda p, q, qd, v: _terms(p, q, qd, v)[1],
    gravity=gravity,
    terms=_terms,
)


# ----------------------------------------------------------------------------------------------
# Config section ``[plant]`` with kind = "two_link" (registered in diffctrl.config.kinds): each field
# declared once, here.

FIELDS = {
    "kind": Field("str", "two_link"),
    "m1": Field("float", 1.950, gt=0, unit="kg", doc="Table 1"), "m2": Field("float", 1.835, gt=0, unit="kg"),
    "l1": Field("float", 0.3035, gt=0, unit="m"), "l2": Field("float", 0.208, gt=0, unit="m"),
    "g": Field("float", 9.81, ge=0, unit="m/s²"),
    "delta": Field("float", 0.2, gt=-1, doc="true = (1 + delta) nominal, Eq. (47)"),
    "err_m1": Field("float", 0.0, gt=-1, doc="relative error of the true m1 against the nominal"),
    "err_m2": Field("float", 0.0, gt=-1), "err_l1": Field("float", 0.0, gt=-1), "err_l2": Field("float", 0.0, gt=-1),
    "viscous": Field("vec", 0.0, ge=0, unit="N·m·s/rad"),
    "q0": Field("vec", 0.0, unit="rad"), "qd0": Field("vec", 0.0, unit="rad/s"),
}


# ----------------------------------------------------------------------------------------------
# The plant component.


@config_class(FIELDS)
class PlantConfig:
    """The plant's static config: the loop's rates (the section has no static field of its own)."""

    dt: float  # control period: the plant advances this much per step
    substeps: int  # RK4 steps per control period


class PlantParams(NamedTuple):
    model: TwoLinkParams  # the true arm's Table-1 parameters
    delta: jax.Array  # () relative model error of Eq. (47): true = (1 + delta) × nominal
    viscous: jax.Array  # (2,) viscous joint friction, N·m·s/rad
    disturbance: DisturbanceParams  # Eq. (48)
    q0: jax.Array  # (2,) initial position
    qd0: jax.Array  # (2,) initial velocity


class PlantState(NamedTuple):
    q: jax.Array
    qd: jax.Array


def acceleration(p: PlantParams, q, qd, tau, t) -> jax.Array:
    """q̈ of the true plant, (1 + δ)(M q̈ + C q̇ + G) + b q̇ = τ + τ_d(t) (Eq. (46)–(49)).

    Parameters
    ----------
    p : PlantParams
        The true arm, δ, viscous friction b (N·m·s/rad) and the disturbance of Eq. (48).
    q, qd : array, (2,)
        Joint angles (rad) and velocities (rad/s).
    tau : array, (2,)
        Applied joint torque (N·m).
    t : scalar
        Time (s), for τ_d(t).

    Returns
    -------
    jax.Array, (2,)
        q̈ in rad/s².
    """
    M, Cqd, G = _terms(p.model, q, qd, qd)
    ext = external_torque(p.disturbance, t)
    rhs = (tau + ext - p.viscous * qd) / (1.0 + p.delta) - Cqd - G
    return solve_spd(M, rhs)


def make_plant(config: PlantConfig) -> Component:
    """The true plant as a loop component: fixed-step RK4, ``config.substeps`` steps per control
    period ``config.dt`` (s), the torque held (zero-order hold).

    Returns
    -------
    Component
        ``init(PlantParams) -> PlantState`` (q, q̇ from q0, qd0) and
        ``step(PlantParams, PlantState, PlantInput) -> (PlantState, PlantOutput)`` (q, q̇ and q̈
        at the start of the step, rad, rad/s, rad/s²).
    """
    h = config.dt / config.substeps

    def init(params: PlantParams) -> PlantState:
        return PlantState(q=params.q0, qd=params.qd0)

    def step(params: PlantParams, state: PlantState, inputs):
        def f(t, x):
            q, qd = x
            return (qd, acceleration(params, q, qd, inputs.tau, t))

        x = (state.q, state.qd)
        qdd0 = None
        for i in range(config.substeps):
            x, k1 = rk4_step(f, inputs.t + i * h, x, h)
            if qdd0 is None:
                qdd0 = k1[1]
        out = PlantOutput(q=state.q, qd=state.qd, qdd=qdd0)
        return PlantState(q=x[0], qd=x[1]), out

    return Component(init, step)


# ----------------------------------------------------------------------------------------------
# Linear parameterisation (for adaptive controllers).


def theta(p: TwoLinkParams) -> jax.Array:
    """The arm's dynamics are linear in θ = [(m1 + m2) l1², m2 l2², m2 l1 l2, (m1 + m2) l1 g, m2 l2 g].

    (M11 contains (m1 + m2) l1², so m1 l1² alone does not parameterise Eq. (46).)  The true plant
    of Eq. (47) is (1 + δ) θ.
    """
    return jnp.stack([(p.m1 + p.m2) * p.l1 * p.l1, p.m2 * p.l2 * p.l2, p.m2 * p.l1 * p.l2,
                      (p.m1 + p.m2) * p.l1 * p.g, p.m2 * p.l2 * p.g])


def regressor(q, qd, v, a) -> jax.Array:
    """Y(q, q̇, v, a), (2, 5), with Y θ = M(q) a + C(q, q̇) v + G(q) for Eq. (46) (Slotine–Li form,
    v = q̇_r, a = q̈_r)."""
    c1, c2, s2 = jnp.cos(q[0]), jnp.cos(q[1]), jnp.sin(q[1])
    c12 = jnp.cos(q[0] + q[1])
    a12 = a[0] + a[1]
    zero = jnp.zeros_like(c1)
    y13 = c2 * (2.0 * a[0] + a[1]) - s2 * (qd[1] * v[0] + (qd[0] + qd[1]) * v[1])
    y23 = c2 * a[0] + s2 * qd[0] * v[0]
    return jnp.stack([jnp.stack([a[0], a12, y13, c1, c12]),
                      jnp.stack([zero, a12, y23, zero, c12])])


def kind_params(v: dict, ctx: BuildContext) -> tuple[PlantParams, TwoLinkParams]:
    """(true plant params, nominal model params) from the section's values (traceable)."""
    nominal = TwoLinkParams(m1=v["m1"], m2=v["m2"], l1=v["l1"], l2=v["l2"], g=v["g"])
    true = TwoLinkParams(m1=nominal.m1 * (1 + v["err_m1"]), m2=nominal.m2 * (1 + v["err_m2"]),
                         l1=nominal.l1 * (1 + v["err_l1"]), l2=nominal.l2 * (1 + v["err_l2"]), g=nominal.g)
    params = PlantParams(model=true, delta=v["delta"], viscous=v["viscous"], disturbance=ctx.disturbance,
                         q0=v["q0"], qd0=v["qd0"])
    return params, nominal


KIND = PlantKind(fields=FIELDS, n_joints=lambda sec: N_JOINTS, params=kind_params, regressor=(theta, regressor),
                 config=PlantConfig, make=lambda sec, ctx: (make_plant(PlantConfig.from_section(sec, ctx)), MODEL))
