"""diffctrl: differentiable robot control and gain tuning in JAX.

Quick start::

    import jax, diffctrl
    sim = diffctrl.load_config()                      # the paper's 2-DOF case
    result = jax.jit(lambda p: diffctrl.rollout(sim.loop, p))(sim.params)
    print(result.metrics["mae_steady_deg"])

Components are factories returning pure ``(init, step)`` pairs (see :mod:`diffctrl.core`);
``rollout`` composes them with ``lax.scan``; batch with ``jax.vmap``, differentiate with
``jax.grad`` — ``param_builder`` maps config fields (e.g. ``"controller.k1"``) to params, and
``check_grad`` compares a gradient with central differences.

``import diffctrl`` has no side effects: it imports neither jax nor any submodule until a name
is first used (PEP 562), and it never touches ``XLA_FLAGS``.  The ``diffctrl`` command applies
diffctrl's default XLA flags itself; a library user gets the same with
``from diffctrl import xla_flags; xla_flags.apply_defaults()`` *before* importing jax (see
:mod:`diffctrl.xla_flags`).
"""
from __future__ import annotations

import importlib as _importlib
import importlib.metadata as _metadata

try:  # one version, from the package metadata (pyproject.toml)
    __version__ = _metadata.version("diffctrl")
except _metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

# name -> (module, attribute); None: the name is the module itself
_ATTRS = {
    "Component": ("diffctrl.core", "Component"),
    "LoopConfig": ("diffctrl.core", "LoopConfig"),
    "LoopParams": ("diffctrl.core", "LoopParams"),
    "RolloutResult": ("diffctrl.core", "RolloutResult"),
    "make_loop": ("diffctrl.core", "make_loop"),
    "rollout": ("diffctrl.core", "rollout"),
    "ConfigError": ("diffctrl.config", "ConfigError"),
    "build": ("diffctrl.config", "build"),
    "build_loop": ("diffctrl.config", "build_loop"),
    "build_params": ("diffctrl.config", "build_params"),
    "load_config": ("diffctrl.config", "load"),
    "param_builder": ("diffctrl.config", "param_builder"),
    "validate": ("diffctrl.config", "validate"),
    "register_controller": ("diffctrl.config.kinds", "register_controller"),
    "register_plant": ("diffctrl.config.kinds", "register_plant"),
    "extend_controller": ("diffctrl.config.kinds", "extend_controller"),
    "check_grad": ("diffctrl.gradcheck", "check_grad"),
    "GradCheckError": ("diffctrl.gradcheck", "GradCheckError"),
    "GradReport": ("diffctrl.gradcheck", "GradReport"),
    "linearize": ("diffctrl.linear", "linearize"),
}
_MODULES = ("actuators", "config", "controllers", "core", "disturbances", "gradcheck", "metrics",
            "observers", "optim", "plants", "references", "scenarios", "sweep", "tune", "compare", "io", "runner",
            "errors", "spec", "memory", "timebase", "xla_flags", "linear", "stability", "analysis")

_PACKAGES = ("controllers", "observers", "plants")
_OPTIONAL = {"diffctrl.plants.mjx_arm"}  # needs the `jaka` extra: `from diffctrl.plants import mjx_arm`

__all__ = sorted(_ATTRS) + list(_MODULES) + ["__version__"]


def __getattr__(name: str):
    if name in _ATTRS:
        module, attr = _ATTRS[name]
        value = getattr(_importlib.import_module(module), attr)
    elif name in _MODULES:
        value = _importlib.import_module(f"diffctrl.{name}")
        if name in _PACKAGES:  # diffctrl.plants.two_link etc. work after a plain `import diffctrl`
            import pkgutil

            for info in pkgutil.iter_modules(value.__path__, value.__name__ + "."):
                if info.name not in _OPTIONAL:
                    _importlib.import_module(info.name)
    else:
        raise AttributeError(f"module 'diffctrl' has no attribute {name!r}")
    globals()[name] = value  # resolved once
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
