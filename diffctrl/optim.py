"""Gradient health for an optax loop of your own: the tuner's safeguards as optax pieces.

A closed-loop gradient can be finite and still useless to an optimiser.  On a loop that
saturates (a baseline at its config gains: PD + gravity's exact-loop gradient is ~1e25), a
float32 entry above sqrt(float32 max) ~ 1.8e19 squares to inf: Adam's and RMSProp's second
moment becomes inf and their update ``m / (sqrt(v) + eps)`` is exactly 0, silently; and
``optax.clip_by_global_norm`` computes the norm as ``sqrt(sum(g²))``, inf, so it scales the
gradient to 0 as well.  The pieces here are what ``diffctrl tune`` does about it:

* :func:`per_rollout` -- a batch of per-rollout gradients (leading axis) to one: failed rollouts
  (not ok, or a non-finite gradient) dropped, each kept one clipped to a global norm, the mean
  of the rest (the tuner's ``tune.rollout_clip`` and its dropping of failed rollouts);
* :func:`clip_by_global_norm` -- ``optax.clip_by_global_norm`` with the norm computed without
  overflow (scaled by the largest entry first), so a 1e25 gradient keeps its direction;
* :func:`overflow_guard` -- passes updates through, counts the steps whose gradient squares to
  inf in its dtype and warns the first time (a Python ``RuntimeWarning`` from inside jit);
* :func:`backtrack_on_failure` -- the tuner's acceptance test (:mod:`diffctrl.tune.optim`):
  a step that makes rollouts fail, or the loss jump, is retreated halfway to the last good point.

A chain for a hand-written loop::

    opt = diffctrl.optim.backtrack_on_failure(optax.chain(
        diffctrl.optim.per_rollout(max_norm=1.0),    # update(grads_per_rollout, ..., ok=status == 0)
        diffctrl.optim.overflow_guard(),
        diffctrl.optim.clip_by_global_norm(1.0),
        optax.adam(1e-2)))

Before any of this: a gradient that overflows says the loss is ill-posed on that loop (the
README's section "Gradients"), and a log-space parametrisation of the gains or a shorter horizon
past the saturated start-up usually serves better than any guard.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from diffctrl.numerics import global_norm
from diffctrl.tune.optim import BacktrackState, backtrack_on_failure

__all__ = ["BacktrackState", "OverflowState", "backtrack_on_failure", "clip_by_global_norm", "global_norm",
           "overflows", "overflow_guard", "per_rollout"]


def overflows(tree) -> jax.Array:
    """True when an entry's square is inf in its dtype (|g| > sqrt(finfo.max)) or an entry is
    not finite: what makes Adam's / RMSProp's update 0 and a naive norm inf."""
    def one(g):
        lim = jnp.sqrt(jnp.finfo(g.dtype).max).astype(g.dtype)
        return jnp.any(~jnp.isfinite(g) | (jnp.abs(g) >= lim))
    return jnp.any(jnp.stack([one(g) for g in jax.tree.leaves(tree)]))


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
    """Scale the updates to global norm <= ``max_norm`` (as ``optax.clip_by_global_norm``),
    the norm computed without overflow (:func:`global_norm`)."""
    if not max_norm > 0:
        raise ValueError(f"clip_by_global_norm: max_norm must be > 0, got {max_norm!r}")

    def update(updates, state, params=None):
        del params
        norm = global_norm(updates)
        scale = jnp.where(norm > max_norm, max_norm / jnp.where(norm > 0, norm, 1.0), 1.0)
        return jax.tree.map(lambda g: (g * scale.astype(g.dtype)), updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def per_rollout(max_norm: float = 0.0, *, drop_failed: bool = True) -> optax.GradientTransformationExtraArgs:
    """Reduce per-rollout gradients (every leaf with a leading batch axis B) to their mean.

    ``update(grads, state, params=None, *, ok=None)``: ``ok`` (B,) bool marks the rollouts that
    count (e.g. ``metrics["status"] == 0``); with ``drop_failed`` a rollout with a non-finite
    gradient is dropped too (masked by value, so its NaN never reaches the mean).  Each kept
    rollout's gradient is clipped to global norm <= ``max_norm`` (0: no clip; the norm without
    overflow).  The mean is over the kept rollouts (zero when none is kept).  Put it first in a
    chain: the transformations after it see params-shaped updates.
    """
    if max_norm < 0:
        raise ValueError(f"per_rollout: max_norm must be >= 0, got {max_norm!r}")

    def update(grads, state, params=None, *, ok=None, **extra):
        del params, extra
        leaves = jax.tree.leaves(grads)
        b = leaves[0].shape[0]
        keep = jnp.ones((b,), bool) if ok is None else jnp.asarray(ok, bool).reshape(b)
        if drop_failed:
            finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(g.reshape(b, -1)), axis=1) for g in leaves]), axis=0)
            keep = keep & finite
        col = lambda x, g: x.reshape((b,) + (1,) * (g.ndim - 1))
        grads = jax.tree.map(lambda g: jnp.where(col(keep, g), g, 0.0), grads)  # mask first: 0 * NaN is NaN
        if max_norm > 0:
            norm = global_norm(grads, axis0=True)
            scale = jnp.where(norm > max_norm, max_norm / jnp.where(norm > 0, norm, 1.0), 1.0)
            grads = jax.tree.map(lambda g: g * col(scale, g).astype(g.dtype), grads)
        count = jnp.maximum(jnp.sum(keep), 1)
        return jax.tree.map(lambda g: jnp.sum(g, axis=0) / count.astype(g.dtype), grads), state

    return optax.GradientTransformationExtraArgs(lambda params: optax.EmptyState(), update)


class OverflowState(NamedTuple):
    count: jax.Array  # () int32, steps whose gradient overflowed its dtype when squared


def _warn(flag, dtype_name):
    if bool(flag):
        warnings.warn(f"a gradient entry squares to inf in {dtype_name} (|g| > sqrt(finfo.max)): Adam's / RMSProp's "
                      f"update is exactly 0 and optax.clip_by_global_norm's is 0; clip with "
                      f"diffctrl.optim.clip_by_global_norm, or see the README's section on gradients",
                      RuntimeWarning, stacklevel=2)


def overflow_guard(*, warn: bool = True) -> optax.GradientTransformation:
    """Pass the updates through unchanged; ``state.count`` counts the steps whose gradient
    :func:`overflows`, and with ``warn`` each such step issues a ``RuntimeWarning`` on the host
    (``jax.debug.callback``; Python shows a warning of one place once by default)."""

    def update(updates, state, params=None):
        del params
        flag = overflows(updates)
        if warn:
            dtype = jax.tree.leaves(updates)[0].dtype
            jax.debug.callback(_warn, flag, str(dtype))
        return updates, OverflowState(state.count + flag.astype(jnp.int32))

    return optax.GradientTransformation(lambda params: OverflowState(jnp.zeros((), jnp.int32)), update)
