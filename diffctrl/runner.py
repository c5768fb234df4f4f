"""Compiled rollouts of a built config, cached per loop: what the jobs, tests and experiments
use to run a :class:`diffctrl.config.Sim` once or as a vmapped batch."""
from __future__ import annotations

import functools

import jax

from diffctrl import core


@functools.lru_cache(maxsize=32)
def jitted_rollout(loop: core.Loop, trajectory: bool):
    """One compiled rollout per (loop, mode); a second call with new params does not recompile."""
    return jax.jit(lambda params, key: core.rollout(loop, params, key, trajectory=trajectory))


@functools.lru_cache(maxsize=32)
def jitted_batch(loop: core.Loop, trajectory: bool = False):
    """vmap over a leading batch axis of params and keys."""
    return jax.jit(jax.vmap(lambda params, key: core.rollout(loop, params, key, trajectory=trajectory)))


def run(sim, *, trajectory: bool = False, key=None) -> core.RolloutResult:
    """Run one config's rollout (compiled once per loop)."""
    if key is None:
        key = jax.random.PRNGKey(sim.seed)
    return jax.block_until_ready(jitted_rollout(sim.loop, trajectory)(sim.params, key))
