"""What the baseline controllers share: the filtered tracking error, the nominal model torque,
Gaussian bases and the bounded discrete adaptation step.

Sign conventions follow the package: e = q − x_d, and the lumped disturbance d enters on the
torque side, M q̈ + C q̇ + G = τ + d (Eq. (4)).  Baselines read q̂ and q̂̇ from the same state
observer as the proposed method (``ControllerInput.obs``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffctrl.spec import Field

# Fields the Slotine–Li family shares: the error filter Λ and the gain on s.
LAM = Field("vec", 10.0, gt=0, unit="1/s", doc="Λ of s = ė + Λ e")
GAIN_ON_S = Field("vec", 10.0, ge=0, unit="N·m·s/rad", doc="gain on s")


def nominal_model(v, ctx) -> dict:
    """``derive`` of a controller whose params hold nothing but its fields and the nominal model."""
    return {"model": ctx.nominal}


class Tracking(NamedTuple):
    """Errors and the Slotine–Li reference signals, each (n,)."""

    e: jax.Array  # q̂ − x_d
    e_dot: jax.Array  # q̂̇ − ẋ_d
    qd_r: jax.Array  # q̇_r = ẋ_d − Λ e
    qdd_r: jax.Array  # q̈_r = ẍ_d − Λ ė
    s: jax.Array  # filtered error s = q̂̇ − q̇_r = ė + Λ e


def tracking(inputs, lam) -> Tracking:
    """Filtered tracking error of Slotine & Li (1987): s = ė + Λ e, q̇_r = ẋ_d − Λ e.

    With s → 0 the error obeys ė = −Λ e, so e → 0 at rate Λ (Λ = diag(lam), (n,)).
    """
    obs, ref = inputs.obs, inputs.ref
    e = obs.q_hat - ref.xd
    e_dot = obs.qd_hat - ref.xd_dot
    return Tracking(e=e, e_dot=e_dot, qd_r=ref.xd_dot - lam * e, qdd_r=ref.xd_ddot - lam * e_dot,
                    s=e_dot + lam * e)


def model_torque(model, params, q, qd, v, a):
    """M(q) a + C(q, q̇) v + G(q) of Eq. (1) for the model params given (nominal for controllers)."""
    M, Cv, G = model.terms(params, q, qd, v)
    return M @ a + Cv + G


def grid_centers(spans, count: int):
    """Centres on a regular grid: ``count`` points in [−span_j, span_j] per input j; (count^m, m).

    ``count`` is static (the basis size is config); ``spans`` may be traced.
    """
    axes = [jnp.linspace(-s, s, count) for s in spans]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(spans))


def grid_spacing(spans, count: int):
    """Distance between neighbouring centres of :func:`grid_centers` per input, (m,)."""
    return 2.0 * jnp.stack([jnp.asarray(s) for s in spans]) / max(count - 1, 1)


def gaussian(z, centers, widths):
    """φ_j(z) = exp(−½ Σ_i ((z_i − c_ji) / b_i)²), (N,) for z (m,), centres (N, m), widths (m,)."""
    u = (z[None, :] - centers) / widths
    return jnp.exp(-0.5 * jnp.sum(u * u, axis=-1))


def project_ball(w, radius):
    """Euclidean projection of w onto the ball ‖w‖ ≤ radius (Frobenius norm over all entries).

    Written so that the gradient is finite at w = 0.
    """
    sq = jnp.sum(w * w)
    norm = jnp.sqrt(jnp.where(sq > 0, sq, 1.0))
    return w * jnp.minimum(1.0, radius / norm)


def leaky_step(w, rate, leak, dt):
    """One step of ẇ = rate − leak · w, explicit in ``rate`` and implicit in the leakage:

        w⁺ = (w + dt · rate) / (1 + dt · leak),   leak >= 0.

    The σ-/e-modification term then never overshoots (any dt, any leak), unlike explicit Euler.
    """
    return (w + dt * rate) / (1.0 + dt * leak)


def sat(x):
    """Unit saturation clip(x, −1, 1) (the boundary-layer sign, Slotine & Li 1991, Ch. 7)."""
    return jnp.clip(x, -1.0, 1.0)

