"""The optimiser: an optax chain (clip, then Adam/AdamW/SGD/RMSProp on a learning-rate schedule)
wrapped in :func:`backtrack_on_failure`, and the pure :func:`train_step`.

Because failed rollouts carry no gradient, nothing pushes θ back from a stability boundary once
it is crossed.  So a step is accepted only if it is finite, keeps as many training rollouts
ok as the last accepted point and does not raise the loss above :data:`LOSS_JUMP` times that
point's (past the start-up cliff the rollouts stay finite but stop tracking); otherwise θ moves
halfway back to that point (a *backtrack* when fewer rollouts are ok or the loss jumped, a
*skip* when the loss or gradient is non-finite or no rollout is ok) and
the inner optimiser's state is kept.  Each rejection halves a trust factor multiplying the
update, each accepted step regrows it by :data:`TRUST_GROWTH` (at most 1): without it Adam's
momentum carries θ straight back across the boundary it just retreated from.  This acceptance
test is a gradient transformation with extra arguments (the loss and the count of ok rollouts),
in the manner of ``optax.apply_if_finite``.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from diffctrl.tune.loss import smoothing, value_and_grad
from diffctrl.tune.problem import Problem
from diffctrl.tune.settings import LOSS_JUMP, OPTIMIZERS, TRUST_GROWTH, Settings


def make_schedule(s: Settings) -> optax.Schedule:
    if s.schedule == "constant":
        return optax.constant_schedule(s.lr)
    if s.schedule == "cosine":
        return optax.cosine_decay_schedule(s.lr, s.steps, alpha=s.lr_end / s.lr)
    if s.schedule == "exponential":
        return optax.exponential_decay(s.lr, s.steps, decay_rate=s.lr_end / s.lr)
    return optax.warmup_cosine_decay_schedule(0.0, s.lr, s.warmup, s.steps, end_value=s.lr_end)


def eps_schedule(s: Settings, step):
    """Geometric annealing of the observer's smoothing time scale, eps_start -> eps_end."""
    frac = jnp.minimum(step / max(s.steps - 1, 1), 1.0)
    return s.eps_start * (s.eps_end / s.eps_start) ** frac


class BacktrackState(NamedTuple):
    inner: Any  # the wrapped optimiser's state (kept on a rejected step)
    ref: Any  # the last accepted point
    n_ok_ref: jax.Array  # () int32, its number of ok rollouts (-1 before the first step)
    loss_ref: jax.Array  # () its loss (inf before the first step)
    skipped: jax.Array  # () int32, steps rejected for a non-finite loss / gradient or no ok rollout
    backtracked: jax.Array  # () int32, steps rejected for fewer ok rollouts than at ref or a loss jump
    trust: jax.Array  # () multiplier of the inner update


def _finite(tree):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _retreat(r, t):
    h = r + 0.5 * (t - r)
    return jnp.where(h == t, r, h) - t


def backtrack_on_failure(inner: optax.GradientTransformation,
                         growth: float = TRUST_GROWTH,
                         loss_jump: float = LOSS_JUMP) -> optax.GradientTransformationExtraArgs:
    """Accept ``trust`` x the inner update, or move halfway back to the last accepted point.

    ``update(grads, state, params, *, loss, n_ok)``: ``loss`` and ``n_ok`` (ok rollouts) are
    those at ``params``.  Accepted when finite, ``n_ok`` >= the reference's (and > 0) and
    ``loss`` <= ``loss_jump`` x the reference's.
    """

    def init(params):
        zero = jnp.zeros((), jnp.int32)
        dtype = jax.tree.leaves(params)[0].dtype
        return BacktrackState(inner=inner.init(params), ref=params, n_ok_ref=zero - 1,
                              loss_ref=jnp.full((), jnp.inf, dtype), skipped=zero,
                              backtracked=zero, trust=jnp.ones((), dtype))

    def update(grads, state, params=None, *, loss, n_ok, **extra):
        del extra
        u, inner_state = inner.update(grads, state.inner, params)
        step = jax.tree.map(lambda x: state.trust * x, u)
        back = (n_ok < state.n_ok_ref) | (loss > loss_jump * state.loss_ref)
        good = ~back & jnp.isfinite(loss) & _finite(grads) & _finite(optax.apply_updates(params, step)) & (n_ok > 0)
        # to halfway between ref and θ, written h - θ so that θ + (h - θ) is h exactly whenever
        # h and θ are within a factor 2 of each other (Sterbenz), as with the former direct update.
        # Where θ is within an ulp of ref the midpoint rounds to θ itself: go to ref, or the
        # retreat would stand still and every later step be rejected at the same θ.
        retreat = jax.tree.map(_retreat, state.ref, params)
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(good, x, y), a, b)
        new = BacktrackState(inner=pick(inner_state, state.inner),
                             ref=pick(params, state.ref),
                             n_ok_ref=jnp.where(good, n_ok, state.n_ok_ref),
                             loss_ref=jnp.where(good, loss, state.loss_ref).astype(state.loss_ref.dtype),
                             skipped=state.skipped + (~good & ~back).astype(jnp.int32),
                             backtracked=state.backtracked + back.astype(jnp.int32),
                             trust=jnp.where(good, jnp.minimum(1.0, growth * state.trust), 0.5 * state.trust))
        return pick(step, retreat), new

    return optax.GradientTransformationExtraArgs(init, update)


def make_optimizer(s: Settings) -> optax.GradientTransformationExtraArgs:
    """Clip by global norm (if ``clip`` > 0), the chosen optimiser on the lr schedule, and the
    acceptance test (:func:`backtrack_on_failure`)."""
    opt = OPTIMIZERS[s.optimizer](make_schedule(s))
    opt = optax.chain(optax.clip_by_global_norm(s.clip), opt) if s.clip > 0 else opt
    return backtrack_on_failure(opt)


class TuneState(NamedTuple):
    step: jax.Array  # () int32, steps taken (all kinds)
    theta: dict
    opt_state: BacktrackState

    skipped = property(lambda self: self.opt_state.skipped)
    backtracked = property(lambda self: self.opt_state.backtracked)
    trust = property(lambda self: self.opt_state.trust)


class StepInfo(NamedTuple):
    loss: jax.Array
    grad_norm: jax.Array
    eps: jax.Array
    lr: jax.Array
    n_ok: jax.Array


def init_state(opt: optax.GradientTransformationExtraArgs, theta: dict) -> TuneState:
    return TuneState(step=jnp.zeros((), jnp.int32), theta=theta, opt_state=opt.init(theta))


def train_step(problem: Problem, opt: optax.GradientTransformationExtraArgs, scales: dict,
               state: TuneState) -> tuple[TuneState, StepInfo]:
    """One step of the tuner (pure; jit it): the batch loss and gradient at θ, then the update
    of ``opt`` (:func:`make_optimizer`), accepted or backtracked."""
    eps = eps_schedule(problem.settings, state.step)
    loss, grad, (ok, _) = value_and_grad(problem, state.theta, eps, scales)
    n_ok = jnp.sum(ok).astype(jnp.int32)
    updates, opt_state = opt.update(grad, state.opt_state, state.theta, loss=loss, n_ok=n_ok)
    new = TuneState(step=state.step + 1, theta=optax.apply_updates(state.theta, updates), opt_state=opt_state)
    lr = state.trust * make_schedule(problem.settings)(state.step - state.skipped - state.backtracked)
    return new, StepInfo(loss=loss, grad_norm=optax.tree.norm(grad), eps=smoothing(problem, state.theta, eps),
                         lr=jnp.asarray(lr), n_ok=n_ok)
