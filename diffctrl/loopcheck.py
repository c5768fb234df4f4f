"""The checks :func:`diffctrl.core.rollout` makes of its arguments before tracing: a loop or
params of the wrong type, and params that do not fit the loop, are one-line ConfigErrors, not a
trace deep inside ``lax.scan``.  (core passes its types and its step in: this module imports no
loop code.)"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from diffctrl.errors import ConfigError


def check_rollout_args(loop, params, loop_type, params_type, init_carry, step) -> None:
    """A one-line ConfigError unless ``loop`` is a ``loop_type`` and ``params`` a ``params_type``
    that fits it (:func:`params_misfit`)."""
    for name, x, want, how in (("loop", loop, loop_type, "load_config().loop, make_loop"),
                               ("params", params, params_type, "load_config().params, param_builder")):
        if not isinstance(x, want):
            raise ConfigError(f"rollout: {name} must be a {want.__name__} ({how}), got {type(x).__name__}")
    spec = tuple((tuple(jnp.shape(x)), jnp.result_type(x).name) for x in jax.tree.leaves(params))
    if problem := params_misfit(loop, jax.tree.structure(params), spec, init_carry, step):
        raise ConfigError(f"rollout: params do not fit this loop: {problem} (param_builder checks its values)")


@functools.lru_cache(maxsize=64)
def params_misfit(loop, treedef, spec: tuple, init_carry, step) -> str | None:
    """What goes wrong (None: nothing) in one step of ``loop``, traced abstractly for params of these
    shapes and dtypes: a failure, or a carry leaf whose shape or dtype the step changes."""
    params = jax.tree.unflatten(treedef, [jax.ShapeDtypeStruct(s, d) for s, d in spec])
    try:
        c0 = jax.eval_shape(lambda p: init_carry(loop, p), params)
        c1 = jax.eval_shape(lambda p, c: step(loop, p, jax.random.PRNGKey(0), c, jnp.int32(0))[0], params, c0)
    except (TypeError, ValueError) as exc:
        return " ".join(str(exc).split())[:200]
    bad = [f"state{jax.tree_util.keystr(path)} from {a.dtype}{list(a.shape)} into {b.dtype}{list(b.shape)}" for
           (path, a), b in zip(jax.tree_util.tree_flatten_with_path(c0)[0], jax.tree.leaves(c1))
           if (a.shape, a.dtype) != (b.shape, b.dtype)]
    return f"one step turns {bad[0]}" if bad else None
