"""Numerics below the tuner and :mod:`diffctrl.optim` (both use them; this module imports
only jax)."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def global_norm(tree, axis0: bool = False) -> jax.Array:
    """sqrt(sum of squares) of every leaf, computed without overflow: scaled by the largest
    |entry| first.  ``axis0``: one norm per index of the leading axis (per rollout), shape (B,)."""
    leaves = [jnp.reshape(g, (g.shape[0], -1)) if axis0 else jnp.reshape(g, (1, -1)) for g in jax.tree.leaves(tree)]
    flat = jnp.concatenate(leaves, axis=1)
    big = jnp.max(jnp.abs(flat), axis=1)
    safe = jnp.where(big > 0, big, 1.0)
    norm = big * jnp.sqrt(jnp.sum(jnp.square(flat / safe[:, None]), axis=1))
    return norm if axis0 else norm[0]
