"""What every rigid-body plant shares: the model interface, a small SPD solve, RK4.

A :class:`RigidBodyModel` is the arm's dynamics M(q) q̈ + C(q, q̇) q̇ + G(q) = τ (Eq. (1)) as pure
functions of (params, ...).  Controllers and observers receive a model plus *nominal* params;
plants use the same model with the *true* params.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp


class RigidBodyModel(NamedTuple):
    """Arm dynamics as pure functions; ``n`` joints (static).

    ``coriolis(params, q, qd, v)`` returns C(q, q̇) v for any v (the BLF needs C(x1, x2) α).
    ``terms(params, q, qd, v)`` returns (M, C v, G) at once so implementations can share work
    (sin/cos, kinematics) between them.
    """

    n: int
    mass_matrix: Callable[[Any, jax.Array], jax.Array]
    coriolis: Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]
    gravity: Callable[[Any, jax.Array], jax.Array]
    terms: Callable[[Any, jax.Array, jax.Array, jax.Array], tuple]


def solve_spd(M: jax.Array, b: jax.Array) -> jax.Array:
    """Solve M x = b for a small symmetric positive-definite M (last two axes).

    2×2 is written out (Cramer's rule): on CPU and GPU it is far cheaper than
    ``jnp.linalg.solve`` for such tiny systems.  Larger systems use a Cholesky solve.
    """
    n = M.shape[-1]
    if n == 1:
        return b / M[..., 0, :]
    if n == 2:
        a, c, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 1]
        inv_det = 1.0 / (a * d - c * c)
        x0 = (d * b[..., 0] - c * b[..., 1]) * inv_det
        x1 = (a * b[..., 1] - c * b[..., 0]) * inv_det
        return jnp.stack([x0, x1], axis=-1)
    L = jnp.linalg.cholesky(M)
    return jax.scipy.linalg.cho_solve((L, True), b)


def christoffel_coriolis(mass_matrix: Callable) -> Callable:
    """C(q, q̇) v from the Christoffel symbols of M, computed with JVPs of ``mass_matrix``.

    C_ij = Σ_k Γ_ijk q̇_k with Γ_ijk = ½(∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i), which is the
    choice that makes Ṁ − 2C skew-symmetric.  For any v:
    (C v)_i = ½[(∂_q̇ M) v]_i + ½[(∂_v M) q̇]_i − ½ ∂/∂q_i (vᵀ M(q) q̇).
    """

    def coriolis(params, q, qd, v):
        M = lambda q_: mass_matrix(params, q_)
        _, dM_qd = jax.jvp(M, (q,), (qd,))
        _, dM_v = jax.jvp(M, (q,), (v,))
        grad_term = jax.grad(lambda q_: v @ M(q_) @ qd)(q)
        return 0.5 * (dM_qd @ v + dM_v @ qd - grad_term)

    return coriolis


def rk4_step(f: Callable, t, x, h):
    """One classical Runge–Kutta step of ẋ = f(t, x) (x a pytree). Returns (x_next, f(t, x))."""
    k1 = f(t, x)
    add = lambda x_, k, s: jax.tree.map(lambda a, b: a + s * b, x_, k)
    k2 = f(t + 0.5 * h, add(x, k1, 0.5 * h))
    k3 = f(t + 0.5 * h, add(x, k2, 0.5 * h))
    k4 = f(t + h, add(x, k3, h))
    x_next = jax.tree.map(lambda x_, a, b, c, d: x_ + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d),
                          x, k1, k2, k3, k4)
    return x_next, k1
