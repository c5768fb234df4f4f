"""A multi-rate Kalman state/disturbance observer designed for the sampling period (issue 27, item 3):
``observer.discretization = "kalman"``, the alternative to the paper's Levant differentiator and NDO.

Model, per joint i (acceleration space; docs/paper-notes.md, "A Kalman observer for 20 Hz"):

    q̈ = f + d,   f = M0(q)⁻¹ (τ − C0(q, q̇) q̇ − G0(q))   (the nominal model, as the paper's f)      (K1)
    f ← f − M0(q)⁻¹ f̂_c tanh(q̇ / v̂_c)   (``kf_coulomb`` > 0: an identified Coulomb friction, K1')
    d^(m) = w,   w white with intensity ``kf_q`` (m = ``kf_order``: 1 random walk, 2 integrated
                 random walk; d lumps disturbance, friction and model error, as the NDO's d_a)   (K2)
    y = q(t_s) + v at the samples t_s = s H, v white with standard deviation ``kf_r``         (K3)

State x = [q, q̇, d] (m = 1) or [q, q̇, d, ḋ] (m = 2), a chain of integrators with f entering at
the q̈ level.  Between samples the estimate is the model's own prediction, every control step h
with f held over the step (zero-order hold, exact for the chain):

    x̂⁺ = Φ(h) x̂ + Γ(h) f,   Φ(h)_ij = h^(j−i)/(j−i)! (j ≥ i),   Γ(h) = [h²/2, h, 0, ...]ᵀ   (K4)

and at a sample the measurement update with the *steady-state* Kalman gain of the sampled
system (period H = ``sample_every`` · h; Φ(h)^S = Φ(H), and the noise of S control steps adds up
to that of one period, so this is the exact periodic steady-state filter):

    x̂ ← x̂ + K (y − q̂),   K = P cᵀ (c P cᵀ + r²)⁻¹,   c = [1, 0, ...]                          (K5)
    P = Φ P Φᵀ − Φ P cᵀ (c P cᵀ + r²)⁻¹ c P Φᵀ + Q,   Φ = Φ(H),                                (K6)
    Q_ij = q H^(2n−1−i−j) / ((n−1−i)! (n−1−j)! (2n−1−i−j)),   n = m + 2                        (K7)

(K6) is the filter DARE (P the a-priori covariance at a sample; Anderson & Moore, *Optimal
Filtering*, 1979, eq. 4.4.8); (K7) is Van Loan's integral ∫₀^H e^{As} E q Eᵀ e^{Aᵀs} ds for the
chain (Van Loan 1978).  Scaled to x̃_j = H^j x_j the pair (Φ, Q) becomes (Φ(1), λ Q(1)) with
λ = q H^(2n−1) / r², so the dimensionless gain depends on λ alone; (K6) is solved in those units
by the structure-preserving doubling algorithm (Chu, Fan & Lin 2005, SDA for the DARE
X = AᵀXA − AᵀXB(R + BᵀXB)⁻¹BᵀXA + Q with A = Φᵀ, B = cᵀ):

    A₀ = Φᵀ, G₀ = cᵀc / 1, H₀ = λ Q(1);   W = I + G_k H_k,
    A_{k+1} = A_k W⁻¹ A_k,  G_{k+1} = G_k + A_k W⁻¹ G_k A_kᵀ,  H_{k+1} = H_k + A_kᵀ H_k W⁻¹ A_k    (K8)

with H_k → P (quadratically: k doublings are 2^k Riccati iterations); a fixed number of doublings
keeps it a pure, differentiable function of (q, r).  In float32 the gain is accurate to ~1e-4
relative for λ ≳ 1e-13 (the JAKA's 20 Hz design: λ = 781); at λ ~ 1e-20 (kf_order = 2 at a
10 kHz single rate with kf_q = 1) I + G H rounds and the gain is ~20 % off: use float64 or a
larger kf_q there.  The gain is computed from the params in the
step (loop-invariant: XLA hoists it out of the scan).

Timing (as the implicit hybrid observer's, docs/jaka.md "Timing"): the state is the estimate at
t_{k−1} after every sample up to y_{k−1}.  Step k evaluates f_{k−1} at that estimate with τ_{k−1},
the torque that acted over [t_{k−1}, t_k], predicts to t_k by (K4) and, on a fresh sample,
corrects with y_k by (K5).  ``aligned = true`` hands the controller that estimate at t_k (it uses
y_k: no latency); ``aligned = false`` its one-step prediction (K4) for t_{k+1} with f_{k−1} held
(the torque of step k is not known yet).  q̂̈ = f_{k−1} + d̂.  With (K1') the controller's d̂ is
d̂ plus the friction term, so that it keeps meaning everything beyond the rigid-body nominal model
(the NDO's d_a) and the output f stays (K1)'s.  ``use_ndo = false`` hands d̂ = 0 to
the controller (the filter keeps its d); ``model_input = false`` sets f = 0 (a kinematic filter
whose d is the whole acceleration).
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

DOUBLINGS = 40  # SDA steps of (K8): 2^40 Riccati iterations, converged for any closed-loop radius < 1 - 1e-9


class KalmanParams(NamedTuple):
    q: jax.Array  # (n,) intensity of w in (K2), rad²/s^(2m+1)
    r: jax.Array  # (n,) measurement noise standard deviation in (K3), rad
    coulomb: Any  # (n,) f̂_c of the model's Coulomb friction (K1'), N·m (0: none, the paper's nominal model)
    coulomb_vel: Any  # () its tanh width v̂_c, rad/s (defaults: the kf_coulomb / kf_coulomb_vel Fields)


class KalmanState(NamedTuple):
    x: jax.Array  # (n, m + 2) the estimate [q, q̇, d(, ḋ)] at t_{k−1}


def transition(h, dim: int, dtype=jnp.float64):
    """Φ(h) of (K4): the exact transition of a chain of ``dim`` integrators over h."""
    h = jnp.asarray(h, dtype)
    rows = [[(h ** (j - i) / math.factorial(j - i)) if j >= i else jnp.zeros((), dtype) for j in range(dim)]
            for i in range(dim)]
    return jnp.stack([jnp.stack(r) for r in rows])


def unit_noise(dim: int) -> np.ndarray:
    """Q(1) of (K7) (H = 1, q = 1): Van Loan's integral for white noise at the chain's top."""
    n = dim
    Q = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            a, b = n - 1 - i, n - 1 - j
            Q[i, j] = 1.0 / (math.factorial(a) * math.factorial(b) * (a + b + 1))
    return Q


def noise_ratio(params: KalmanParams, H: float, dim: int):
    """λ = q H^(2n−1) / r² of the scaled problem (module docstring), per joint."""
    return params.q * H ** (2 * dim - 1) / (params.r * params.r)


def dare_sda(Phi, Q, R, iters: int = DOUBLINGS):
    """The a-priori covariance P of the filter DARE (K6) for y = c x (c = e₀), by the doubling
    algorithm (K8); Phi, Q (dim, dim), R () the measurement variance."""
    dim = Phi.shape[0]
    c = jnp.zeros((dim,), Phi.dtype).at[0].set(1.0)
    eye = jnp.eye(dim, dtype=Phi.dtype)

    def body(_, s):
        A, G, Hm = s
        W = eye + G @ Hm
        WA = jnp.linalg.solve(W, A)
        WG = jnp.linalg.solve(W, G)
        return A @ WA, G + A @ WG @ A.T, Hm + A.T @ Hm @ WA

    A, G, P = jax.lax.fori_loop(0, iters, body, (Phi.T, jnp.outer(c, c) / R, Q))
    return 0.5 * (P + P.T)


def steady_gain(params: KalmanParams, H: float, dim: int):
    """K of (K5), (n, dim), in the state's units: solved in the scaled units x̃_j = H^j x_j."""
    dtype = params.q.dtype
    Phi1 = transition(1.0, dim, dtype)
    Q1 = jnp.asarray(unit_noise(dim), dtype)
    lam = noise_ratio(params, H, dim)

    def one(l):
        P = dare_sda(Phi1, l * Q1, jnp.ones((), dtype))
        return P[:, 0] / (P[0, 0] + 1.0)

    Kt = jax.vmap(one)(lam)  # dimensionless
    scale = jnp.asarray([H ** -j for j in range(dim)], dtype)
    return Kt * scale


def init(y0, order: int) -> KalmanState:
    """At y0 at rest with d̂ = 0 (the paper's initial disturbance guess)."""
    x = jnp.zeros(y0.shape + (order + 2,), y0.dtype).at[:, 0].set(y0)
    return KalmanState(x=x)


def predict(h: float, x, f):
    """(K4): x̂⁺ = Φ(h) x̂ + Γ(h) f, per joint (x (n, dim), f (n,))."""
    dim = x.shape[-1]
    Phi = transition(h, dim, x.dtype)
    gamma = jnp.zeros((dim,), x.dtype).at[0].set(0.5 * h * h).at[1].set(h)
    return x @ Phi.T + f[:, None] * gamma


def correct(K, x, y, fresh):
    """(K5) on a fresh sample (fresh = 1), else x unchanged."""
    return x + (fresh * (y - x[:, 0]))[:, None] * K
