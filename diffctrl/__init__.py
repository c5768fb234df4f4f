"""diffctrl: differentiable robot control and gain tuning in JAX.

Quick start::

    import jax, diffctrl
    sim = diffctrl.load_config()                      # the paper's 2-DOF case
    result = jax.jit(lambda p: diffctrl.rollout(sim.loop, p))(sim.params)
    print(result.metrics["mae_steady_deg"])

Components are factories returning pure ``(init, step)`` pairs (see :mod:`diffctrl.core`);
``rollout`` composes them with ``lax.scan``; batch with ``jax.vmap``, differentiate with
``jax.grad`` — ``param_builder`` maps config fields (e.g. ``"controller.k_1"``) to params.
"""
import sys as _sys

if "jax" not in _sys.modules:  # XLA reads its flags when jax is first imported
    from diffctrl import xla_flags as _xla_flags

    _xla_flags.apply_defaults()

from diffctrl.config import ConfigError, build, build_loop, build_params, param_builder, validate
from diffctrl.config import load as load_config
from diffctrl.core import Component, LoopConfig, LoopParams, RolloutResult, make_loop, rollout

__all__ = [
    "Component", "ConfigError", "LoopConfig", "LoopParams", "RolloutResult", "build", "build_loop",
    "build_params", "load_config", "make_loop", "param_builder", "rollout", "validate",
]
__version__ = "0.1.0"
