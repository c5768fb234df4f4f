"""Stability and frequency response of the closed loop, from the step Jacobians of
:mod:`diffctrl.linear` (x_{k+1} = F_k(x_k, w_k), e_k = H_k(x_k, w_k), A_k = ∂F_k/∂x).

* **Periodic excitation** (reference and disturbance sharing a period of N steps, so that
  F_{k+N} = F_k): the monodromy matrix Φ = A_{s+N−1} ⋯ A_{s+1} A_s over one period from a step s
  on the periodic orbit; its eigenvalues μ_i are the Floquet multipliers, and the orbit is
  (locally, exponentially) stable iff max |μ_i| < 1 (Floquet; e.g. Bittanti & Colaneri,
  *Periodic Systems*, 2009, ch. 3).  The product is built in forward mode, one ``jax.jacfwd``
  of the step per step (d tangents), rescaled every step by a scalar (which leaves the
  eigenvectors alone and is added back in ln |μ|), so it neither under- nor overflows.
* **Constant reference, no disturbance**: the loop settles at a fixed point x* = F(x*) (a
  Newton step on F(x) − x refines the settled state); the step Jacobian A there gives the
  discrete LTI model (A, B, C, D) and its eigenvalues λ_i (stable iff max |λ_i| < 1).

A stable loop's multipliers over a period of N steps are tiny (|μ| ~ e^{−σ T}), so the per-step
radius max|μ|^(1/N), comparable with the equilibrium's max |λ_i|, and the Floquet exponents
ln|μ_i| / T (1/s, the decay rate of mode i) are reported beside them.  margin = 1 − max |μ|
(period) and margin_step = 1 − max|μ|^(1/N).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import core, linear
from diffctrl.errors import UserError


@dataclasses.dataclass(frozen=True)
class Floquet:
    """Floquet multipliers μ_i of the monodromy over ``n_steps`` steps from step ``start``."""

    start: int
    n_steps: int
    period: float  # s
    log_abs: np.ndarray  # (d,) ln |μ_i|, sorted from the largest
    angle: np.ndarray  # (d,) arg μ_i (rad)
    names: tuple[str, ...]  # the state entries (diffctrl.linear.layout)

    @property
    def multipliers(self) -> np.ndarray:
        """μ_i (complex; a strongly damped mode underflows to 0)."""
        return np.exp(self.log_abs) * np.exp(1j * self.angle)

    @property
    def exponents(self) -> np.ndarray:
        """ln |μ_i| / T (1/s): the decay (< 0) or growth rate of each mode."""
        return self.log_abs / self.period

    @property
    def radius_step(self) -> float:
        """max |μ|^(1/N): the mean contraction per step of the slowest mode."""
        return float(np.exp(self.log_abs[0] / self.n_steps))

    @property
    def margin(self) -> float:
        """1 − max |μ| over the period (> 0: stable)."""
        return float(-np.expm1(self.log_abs[0]))

    @property
    def margin_step(self) -> float:
        """1 − max |μ|^(1/N) (> 0: stable), comparable with an equilibrium's margin."""
        return float(-np.expm1(self.log_abs[0] / self.n_steps))

    @classmethod
    def from_matrix(cls, phi, *, start: int, n_steps: int, dt: float, names, log_scale: float = 0.0) -> "Floquet":
        """The multipliers of a monodromy matrix ``phi`` (times e^log_scale) over ``n_steps``
        steps of ``dt`` from step ``start``, e.g. :func:`period_jacobian`'s; a non-finite ``phi``
        (a diverged run) gives ln |μ| = +inf, margin −inf."""
        log_abs, angle = _spectrum(np.asarray(phi), float(log_scale))
        return cls(start=start, n_steps=n_steps, period=n_steps * dt, log_abs=log_abs, angle=angle,
                   names=tuple(names))


def _spectrum(M: np.ndarray, log_scale: float = 0.0):
    """(ln |λ_i| + log_scale, arg λ_i), largest first; a non-finite M (the run diverged) gives
    ln |λ| = +inf for every mode: unstable, margin −inf."""
    M = np.asarray(M, np.float64)
    if not (np.all(np.isfinite(M)) and np.isfinite(log_scale)):
        return np.full(M.shape[0], np.inf), np.zeros(M.shape[0])
    lam = np.linalg.eigvals(M)
    with np.errstate(divide="ignore"):
        log_abs = np.log(np.abs(lam)) + log_scale
    order = np.argsort(-log_abs, kind="stable")
    return log_abs[order], np.angle(lam)[order]


def monodromy(loop: core.Loop, params: core.LoopParams, start: int, n_steps: int, *, key=None) -> Floquet:
    """Floquet multipliers of the loop over steps start .. start + n_steps − 1 (module docstring).

    The caller makes the excitation periodic with period n_steps dt (e.g. the reference alone,
    the disturbance off) and picks ``start`` on the periodic orbit (inside the steady window).
    """
    if not (0 <= start and n_steps > 0 and start + n_steps <= loop.config.n_steps):
        raise ValueError(f"monodromy: steps [{start}, {start + n_steps}) must lie in the run's "
                         f"[0, {loop.config.n_steps})")
    lay = linear.layout(loop, params)
    phi, log_scale = _monodromy_jit(loop, lay, start, n_steps)(params, key)
    log_abs, angle = _spectrum(np.asarray(phi), float(log_scale))
    return Floquet(start=start, n_steps=n_steps, period=n_steps * loop.config.dt, log_abs=log_abs,
                   angle=angle, names=lay.names)


def period_jacobian(loop: core.Loop, params: core.LoopParams, carry, start, n_steps: int, *,
                    lay: linear.StateLayout | None = None, key=None):
    """``(Phi, carry_end)``: the Jacobian Phi = ∂x_{start+n}/∂x_start of the loop's map over the
    ``n_steps`` steps start .. start + n − 1 from ``carry`` (x: the state vector of
    :func:`diffctrl.linear.layout`; the leaves outside x, constants and clocks, come from
    ``carry``), and the carry after those steps.

    Where the loop is n-periodic about ``carry`` (a multi-rate loop's sampling period,
    n = ``run.sample_every``, about a state at rest on a held reference, or n steps of a periodic
    orbit) Phi is the monodromy and its eigenvalues the multipliers
    (:meth:`Floquet.from_matrix`).  One ``jax.jacfwd`` of the n-step scan (d tangents, the
    primal carried once, no rescaling: for short periods; :func:`monodromy` rescales every
    step for long ones).  Pure and traceable in ``params``, ``carry`` and ``start``: jit and
    vmap apply (e.g. over gain values: one compile for all).  ``lay``: the layout, when the
    caller has it (``layout`` traces the step once)."""
    lay = linear.layout(loop, params) if lay is None else lay
    start = jnp.asarray(start, jnp.int32)

    def G(x):
        c = lay.unpack(x, carry)
        c = jax.lax.scan(lambda c, k: (core.step(loop, params, c, k, key=key)[0], None), c,
                         start + jnp.arange(n_steps, dtype=jnp.int32))[0]
        return lay.pack(c), c

    phi, end = jax.jacfwd(G, has_aux=True)(lay.pack(carry))
    return phi, end


@functools.lru_cache(maxsize=16)
def _monodromy_jit(loop, lay, start, n_steps):
    """One scan over steps 0 .. start + n − 1 whose body is the jacfwd'd step (the carry its
    primal): the start-up runs through the same body, its Jacobians left out of the product.
    This compiles the step once, in its Jacobian form; a separate scan of the plain step to
    ``start`` (a third of the compile on the 2-DOF paper case) cost more compile than the
    start-up's unused Jacobians cost run time (docs/analysis.md, "Cost")."""
    def run(params, key):
        carry = core.init_carry(loop, params)
        x = lay.pack(carry)

        def step(c, k, x_):  # the next state vector, and the next carry as the aux (its primal)
            new, _ = core.step(loop, params, lay.unpack(x_, c), k, key=key)
            return lay.pack(new), new

        def body(state, k):
            c, phi, log_scale = state
            J, new = jax.jacfwd(lambda x_: step(c, k, x_), has_aux=True)(lay.pack(c))
            on = k >= start  # before the window: the start-up, phi stays I
            phi = jnp.where(on, J @ phi, phi)
            s = jnp.max(jnp.abs(phi))
            s = jnp.where(on & (s > 0), s, 1.0)
            return (new, phi / s, log_scale + jnp.log(s)), None

        init = (carry, jnp.eye(x.size, dtype=x.dtype), jnp.zeros((), x.dtype))
        (_, phi, log_scale), _ = jax.lax.scan(body, init, jnp.arange(0, start + n_steps, dtype=jnp.int32))
        return phi, log_scale

    return jax.jit(run)


@dataclasses.dataclass(frozen=True)
class Equilibrium:
    """The loop's fixed point x* = F(x*) and the discrete LTI model there (diffctrl.linear)."""

    k: int  # the step the Jacobians are taken at (after settling)
    x: np.ndarray  # (d,) x*
    residual: float  # max |F(x*) − x*|
    A: np.ndarray  # (d, d)
    B: np.ndarray  # (d, p)
    C: np.ndarray  # (n, d), output e = q − x_d (rad)
    D: np.ndarray  # (n, p)
    dt: float
    names: tuple[str, ...]
    inputs: tuple[str, ...]

    @property
    def eigenvalues(self) -> np.ndarray:
        """λ_i of A, sorted from the largest modulus (all +inf when the settling run diverged)."""
        if not np.all(np.isfinite(self.A)):
            return np.full(self.A.shape[0], np.inf, complex)
        lam = np.linalg.eigvals(self.A)
        return lam[np.argsort(-np.abs(lam), kind="stable")]

    @property
    def margin(self) -> float:
        """1 − max |λ_i| (> 0: stable)."""
        return float(1.0 - np.abs(self.eigenvalues[0]))

    def frequency_response(self, omega) -> np.ndarray:
        """H(e^{jω dt}) = C (zI − A)⁻¹ B + D, shape (len(omega), n, p): e per unit input."""
        omega = np.atleast_1d(np.asarray(omega, np.float64))
        eye = np.eye(self.A.shape[0])
        return np.stack([self.C @ np.linalg.solve(np.exp(1j * w * self.dt) * eye - self.A, self.B) + self.D
                         for w in omega])


def equilibrium(loop: core.Loop, params: core.LoopParams, settle_steps: int, *,
                inputs=("torque",), newton_steps: int = 3, key=None) -> Equilibrium:
    """Settle the loop for ``settle_steps`` steps, refine the fixed point by Newton steps on
    F(x) − x, and linearise there.  The caller makes F time-invariant: a constant reference
    (no sine terms) and the disturbance off."""
    if not 0 < settle_steps < loop.config.n_steps:
        raise ValueError(f"equilibrium: settle_steps = {settle_steps} must lie in (0, n_steps = {loop.config.n_steps})")
    lay = linear.layout(loop, params)
    inputs = linear.check_inputs(inputs)
    x, A, B, C, D, res = _equilibrium_jit(loop, lay, inputs, settle_steps, newton_steps)(params, key)
    n = loop.config.n_joints
    return Equilibrium(k=settle_steps, x=np.asarray(x), residual=float(res), A=np.asarray(A), B=np.asarray(B),
                       C=np.asarray(C), D=np.asarray(D), dt=loop.config.dt, names=lay.names,
                       inputs=tuple(f"{name}[{j}]" for name in inputs for j in range(n)))


@functools.lru_cache(maxsize=16)
def _equilibrium_jit(loop, lay, inputs, settle_steps, newton_steps):
    def run(params, key):
        f = linear.step_map(loop, params, lay, inputs, key)
        carry = linear.run_to(loop, params, settle_steps, key=key)
        k = jnp.int32(settle_steps)
        x = lay.pack(carry)
        w = jnp.zeros((len(inputs) * loop.config.n_joints,), x.dtype)
        jac = jax.jacfwd(lambda x_, w_: (f(carry, k, x_, w_),) * 2, argnums=(0, 1), has_aux=True)

        def newton(i, state):  # x <- x − (A − I)⁻¹ (F(x) − x); the last pass only linearises
            x, _ = state
            ((A, B), (C, D)), (Fx, _) = jac(x, w)
            step = jnp.linalg.solve(A - jnp.eye(x.size, dtype=x.dtype), Fx - x)
            return jnp.where(i < newton_steps, x - step, x), (A, B, C, D, jnp.max(jnp.abs(Fx - x)))

        d, p, n = x.size, w.size, loop.config.n_joints
        zeros = tuple(jnp.zeros(s, x.dtype) for s in ((d, d), (d, p), (n, d), (n, p), ()))
        x, (A, B, C, D, res) = jax.lax.fori_loop(0, newton_steps + 1, newton, (x, zeros))
        return x, A, B, C, D, res

    return jax.jit(run)


def state_space(eq: Equilibrium):
    """The equilibrium's (A, B, C, D) as a discrete ``control.StateSpace`` (python-control, the
    optional extra ``analysis``), sampling time dt: ``control.bode``, ``control.margin``,
    ``control.step_response`` then work on the diffctrl loop."""
    try:
        import control
    except ImportError:
        raise UserError("this needs the optional dependency control: pip install 'diffctrl[analysis]'") from None
    return control.StateSpace(eq.A, eq.B, eq.C, eq.D, eq.dt, states=list(eq.names), inputs=list(eq.inputs),
                              outputs=[f"e[{j}]" for j in range(eq.C.shape[0])])


def input_response(loop: core.Loop, params: core.LoopParams, settle_steps: int, w, *, key=None) -> np.ndarray:
    """The nonlinear loop's tracking error e_k (m, n) under the input w (m, p) of
    ``equilibrium``'s inputs ("torque" only: p = n), from the carry settled for ``settle_steps``
    steps: what the LTI model of :func:`equilibrium` predicts to first order in w."""
    w = jnp.asarray(w)
    if w.ndim != 2 or w.shape[1] != loop.config.n_joints:
        raise ValueError(f"input_response: w must be (steps, {loop.config.n_joints}) torques, got {w.shape}")
    return np.asarray(_response_jit(loop, settle_steps)(params, w, key))


@functools.lru_cache(maxsize=16)
def _response_jit(loop, settle_steps):
    def run(params, w, key):
        carry = linear.run_to(loop, params, settle_steps, key=key)
        zero = jnp.zeros((loop.config.n_joints,), w.dtype)

        def body(c, kw):
            k, wk = kw
            c, rec = core.step(loop, params, c, k, key=key, extra=core.ExtraInput(torque=wk, xd=zero))
            return c, rec.q - rec.xd

        ks = settle_steps + jnp.arange(w.shape[0], dtype=jnp.int32)
        return jax.lax.scan(body, carry, (ks, w))[1]

    return jax.jit(run)


def lyapunov_exponent(loop: core.Loop, params: core.LoopParams, start: int, n_steps: int, *,
                      warmup: int | None = None, key=None) -> jax.Array:
    """The largest finite-time Lyapunov exponent (1/s) of the loop over steps [start, start + n):
    (1 / n dt) Σ_k ln ‖A_k v_k‖ with v_{k+1} = A_k v_k / ‖A_k v_k‖ (power iteration along the
    trajectory, one tangent per step: about 2× a rollout), v aligned first over ``warmup`` steps
    before ``start`` (default min(start, n / 4)).  Any excitation, periodic or not; on a periodic
    orbit it tends to the slowest Floquet exponent ln max|μ| / T.  Pure and traceable: jit, vmap
    and grad apply (a margin the tuner can differentiate; < 0 is stable).  NaN when the run
    diverges (a non-finite state): read it beside the rollout's status."""
    warmup = min(start, n_steps // 4) if warmup is None else warmup
    if not (0 <= warmup <= start and n_steps > 0):
        raise ValueError(f"lyapunov_exponent: warmup = {warmup} must lie in [0, start = {start}], n_steps = {n_steps} > 0")
    lay = linear.layout(loop, params)
    carry = linear.run_to(loop, params, start - warmup, key=key)
    x = lay.pack(carry)
    v = jnp.ones_like(x) / jnp.sqrt(x.size)

    def body(state, k):
        c, v, acc = state
        new, jv = jax.jvp(lambda x_: core.step(loop, params, lay.unpack(x_, c), k, key=key)[0], (lay.pack(c),), (v,))
        jv = lay.pack(jv)
        nrm = jnp.linalg.norm(jv)
        safe = jnp.where(nrm == 0, 1.0, nrm)  # a diverged run's NaN propagates (never a silent 0)
        return (new, jv / safe, acc + jnp.where(k >= start, jnp.log(safe), 0.0)), None

    ks = jnp.arange(start - warmup, start + n_steps, dtype=jnp.int32)
    (_, _, acc), _ = jax.lax.scan(body, (carry, v, jnp.zeros((), x.dtype)), ks)
    return acc / (n_steps * loop.config.dt)
