"""The registry of component kinds: the only module of the config layer that imports components.

Plants and controllers are chosen by ``kind`` and imported on first use (so a 2-DOF run never
imports mujoco); each module defines ``KIND`` (a :class:`~diffctrl.spec.PlantKind` or
:class:`~diffctrl.spec.ControllerKind`).  A new controller is one module with its params, its
component factory and its ``KIND``, plus one line in :data:`CONTROLLER_MODULES`.  The sections
with one implementation (actuator, observer, disturbance, reference) are in :data:`FIXED_KINDS`.

Kinds from outside the package (docs/own-controller.md): :func:`register_controller` /
:func:`register_plant` add one at run time (the CLI's ``--plugin MODULE`` imports a module that
calls them), and an installed distribution declares them as entry points of the groups in
:data:`ENTRY_POINT_GROUPS` (``[project.entry-points."diffctrl.controllers"] mine =
"my_pkg.my_controller"``), loaded the first time an unknown kind is asked for.
"""
from __future__ import annotations

import importlib
import importlib.metadata
import types

import jax.numpy as jnp
import numpy as np

from diffctrl import actuators, disturbances, references
from diffctrl.config.schema import fmt
from diffctrl.config.sections import NOISE, RUN, TASK
from diffctrl.errors import ConfigError, UserError
from diffctrl.observers import hybrid
from diffctrl.spec import ControllerKind, Field, Kind, PlantKind

PLANT_MODULES: dict[str, str] = {
    "two_link": "diffctrl.plants.two_link",  # the paper's 2-DOF arm, Eq. (46)
    "jaka": "diffctrl.plants.mjx_arm",  # the JAKA Zu 7 in MuJoCo MJX (section 4.2)
}
CONTROLLER_MODULES: dict[str, str] = {
    "blf": "diffctrl.controllers.blf",  # the paper's barrier-Lyapunov backstepping, Eq. (25)-(40)
    # baselines of the paper's comparison (Table 3) and classical references
    "nn_adaptive": "diffctrl.controllers.nn_adaptive",
    "robust_adaptive": "diffctrl.controllers.robust_adaptive",
    "fuzzy_adaptive": "diffctrl.controllers.fuzzy_adaptive",
    "pd_gravity": "diffctrl.controllers.pd_gravity",
    "computed_torque": "diffctrl.controllers.computed_torque",
}
# Sections with one implementation each; "plant" and "controller" go by kind.  (The names of
# every section, in order, are diffctrl.config.validate.SECTIONS.)
FIXED_KINDS: dict[str, Kind] = {
    "disturbance": disturbances.KIND,
    "actuator": actuators.KIND,
    "observer": hybrid.KIND,
    "reference": references.KIND,
}
# Sections of the loop itself (no component): their fields only.
LOOP_SECTIONS: dict[str, dict] = {"run": RUN, "noise": NOISE, "task": TASK}
DEFAULT_KINDS = {"plant": "two_link", "controller": "blf"}
# Installed distributions declare kinds of their own under these entry-point groups.
ENTRY_POINT_GROUPS = {"plant": "diffctrl.plants", "controller": "diffctrl.controllers"}
_BUILTIN = {"plant": PLANT_MODULES, "controller": CONTROLLER_MODULES}
_TYPES = {"plant": PlantKind, "controller": ControllerKind}
_loaded: dict[tuple[str, str], object] = {}  # built-in kinds, imported on first use
_registered: dict[str, dict[str, object]] = {"plant": {}, "controller": {}}  # kinds from outside
_calls = [0]  # register() calls so far (did a plugin register anything?)


def register(section: str, name: str, kind) -> PlantKind | ControllerKind:
    """Add a kind of ``section`` ("plant" or "controller") under ``name``; ``kind`` is a
    :class:`~diffctrl.spec.ControllerKind` / :class:`~diffctrl.spec.PlantKind` or a module that
    defines one as ``KIND``.  Its ``kind`` field is set to ``name`` (added if the kind declares
    none).  Registering a name again replaces the earlier kind; a built-in name is refused.
    Returns the kind as registered.  Raises :class:`~diffctrl.errors.UserError` (one line)."""
    where = f"register_{section}({name!r}, ...)"
    if not isinstance(name, str) or not name.isidentifier():
        raise UserError(f"register_{section}: the kind name must be a Python identifier, got {name!r}")
    if name in _BUILTIN[section]:
        raise UserError(f"{where}: {section}.kind = {name!r} is built in; choose another name")
    obj = kind.KIND if isinstance(kind, types.ModuleType) and hasattr(kind, "KIND") else kind
    want = _TYPES[section]
    if not isinstance(obj, want):
        got = f"module {kind.__name__} without KIND" if isinstance(kind, types.ModuleType) else type(obj).__name__
        raise UserError(f"{where}: expected a diffctrl.spec.{want.__name__} or a module defining KIND, got {got}")
    if not isinstance(obj.fields, dict) or not all(isinstance(k, str) and isinstance(f, Field)
                                                   for k, f in obj.fields.items()):
        raise UserError(f"{where}: KIND.fields must map key names to diffctrl.spec.Field, got {obj.fields!r}")
    if not callable(obj.make):
        raise UserError(f"{where}: KIND.make must be callable, got {obj.make!r}")
    bound = getattr(obj, "bound", None)
    if bound is not None and bound not in obj.fields:
        raise UserError(f"{where}: KIND.bound = {bound!r} is not one of its fields ({', '.join(obj.fields)})")
    fields = {"kind": Field("str", name, doc=f"{section} kind"), **{k: f for k, f in obj.fields.items() if k != "kind"}}
    obj = obj._replace(fields=fields)
    _registered[section][name] = obj
    _calls[0] += 1
    return obj


def register_controller(name: str, kind) -> ControllerKind:
    """Make ``controller.kind = name`` build ``kind`` (a ControllerKind or a module defining
    ``KIND``), e.g. ``diffctrl.register_controller("mine", my_module)``; see :func:`register`."""
    return register("controller", name, kind)


def register_plant(name: str, kind) -> PlantKind:
    """Make ``plant.kind = name`` build ``kind`` (a PlantKind or a module defining ``KIND``)."""
    return register("plant", name, kind)


def _moved(f: Field, paths: tuple) -> Field:
    """``f`` with its params-pytree paths replaced (a copy: Field is immutable)."""
    kw = dict(choices=f.choices, unit=f.unit, doc=f.doc, static=f.static, tunable=f.tunable,
              param=(paths[0] if len(paths) == 1 else paths) if paths else None)
    if f.lo is not None:
        kw["gt" if f.lo_open else "ge"] = f.lo
    if f.hi is not None:
        kw["lt" if f.hi_open else "le"] = f.hi
    return Field(f.kind, f.default, **kw)


def extend_controller(name: str, base: str, fields: dict, wrap) -> ControllerKind:
    """Register controller kind ``name``: the kind ``base`` (e.g. "blf") wrapped by research code
    of your own, with extra config fields, so that a loop you would otherwise wire by hand
    (``make_loop`` with a wrapped component) runs in every tool (simulate, sweep, tune, compare).

    ``fields``: the extra fields (key -> :class:`~diffctrl.spec.Field`, each filling the params
    leaf of its key).  ``wrap(component) -> component``: the wrapped controller; its ``step``
    gets params with ``.inner`` (the base kind's params) and one attribute per extra field.  The
    base's fields, bound (k_a), checks and nominal model are kept.  Raises UserError (one line).
    """
    from typing import Any, NamedTuple  # noqa: F401  (NamedTuple's functional form below)

    inner = controller_kind(base)
    clash = sorted(set(fields) & set(inner.fields))
    if clash:
        raise UserError(f"extend_controller({name!r}, {base!r}, ...): field {clash[0]!r} is already one of {base!r}'s")
    if inner.params_type is None:
        raise UserError(f"extend_controller({name!r}, {base!r}, ...): {base!r} declares no params_type")
    params_type = NamedTuple(f"{name.title().replace('_', '')}Params",
                             [("inner", inner.params_type), *[(k, Any) for k in fields]])
    moved = {k: _moved(f, tuple(f"inner.{p}" for p in f.paths(k))) if k != "kind" else f
             for k, f in inner.fields.items()}

    def derive(v, ctx):
        return {f"inner.{p}": x for p, x in (inner.derive(v, ctx) if inner.derive else {}).items()}

    kind = ControllerKind(fields={**moved, **fields}, params_type=params_type, derive=derive,
                          make=lambda sec, ctx: wrap(inner.make(sec, ctx)), finish=inner.finish, bound=inner.bound,
                          config=inner.config)
    return register("controller", name, kind)


def registered(section: str) -> dict[str, object]:
    """The kinds of ``section`` registered from outside the package (name -> kind)."""
    return dict(_registered[section])


def load_plugin(spec: str) -> types.ModuleType:
    """Import a plugin (the CLI's ``--plugin``): a module name (``my_pkg.my_controller``, found on
    sys.path) or the path of a ``.py`` file; the module registers its kinds when imported.  A
    module that registers nothing but defines ``KIND`` with a ``kind`` field is registered under
    that field's default."""
    import importlib.util
    import sys
    from pathlib import Path

    before = _calls[0]
    try:
        if spec.endswith(".py") or "/" in spec or "\\" in spec:
            path = Path(spec)
            if not path.is_file():
                raise UserError(f"--plugin {spec}: no such file")
            name = f"diffctrl_plugin_{path.stem}"
            loader = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(loader)
            sys.modules[name] = module
            loader.loader.exec_module(module)
        else:
            module = importlib.import_module(spec)
    except UserError:
        raise
    except ModuleNotFoundError as exc:
        if exc.name and spec.startswith(exc.name):
            raise UserError(f"--plugin {spec}: no module named {exc.name!r} (a module on sys.path / PYTHONPATH, "
                            "or the path of a .py file)") from None
        raise UserError(f"--plugin {spec}: importing it failed: {type(exc).__name__}: {exc}") from None
    except Exception as exc:  # noqa: BLE001  (a broken plugin: one line naming it)
        raise UserError(f"--plugin {spec}: importing it failed: {type(exc).__name__}: {exc}") from None
    if _calls[0] == before and hasattr(module, "KIND"):
        kind = module.KIND
        section = next((s for s, t in _TYPES.items() if isinstance(kind, t)), None)
        default = getattr(kind, "fields", {}).get("kind")
        if section is None or not isinstance(default, Field) or not isinstance(default.default, str):
            raise UserError(f"--plugin {spec}: its KIND is neither registered nor a ControllerKind / PlantKind "
                            "with a kind field naming it")
        register(section, default.default, kind)
    return module


def _entry_point(section: str, name: str):
    """The kind an installed distribution declares as entry point ``name`` of the section's
    group, registered; None when there is none."""
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUPS[section]):
        if ep.name == name:
            try:
                obj = ep.load()
            except Exception as exc:  # noqa: BLE001  (a broken plugin: one line naming it)
                raise UserError(f"{section}.kind = {name!r}: loading entry point {ep.value!r} of group "
                                f"{ENTRY_POINT_GROUPS[section]!r} failed: {type(exc).__name__}: {exc}") from None
            return register(section, name, obj)
    return None


def _kind(section: str, name):
    modules = _BUILTIN[section]
    if name in modules:
        if (section, name) not in _loaded:
            _loaded[section, name] = importlib.import_module(modules[name]).KIND
        return _loaded[section, name]
    if isinstance(name, str) and name in _registered[section]:
        return _registered[section][name]
    if isinstance(name, str) and (found := _entry_point(section, name)) is not None:
        return found
    known = sorted(modules) + sorted(_registered[section])
    raise ConfigError(f"{section}.kind must be one of {', '.join(known)}, got {fmt(name)} (a kind of your own: "
                      f"diffctrl.register_{section}, or the CLI's --plugin MODULE; docs/own-controller.md)")


def plant_kind(name) -> PlantKind:
    return _kind("plant", name)


def controller_kind(name) -> ControllerKind:
    return _kind("controller", name)


def reference_params(ref: dict, dtype, plant: dict | None = None):
    """The reference section as SumOfSinesParams (NumPy float64 for host-side checks); with the
    plant section, its start (q0, qd0) for a blended reference."""
    cast = (lambda x: np.asarray(x, np.float64)) if dtype is np.float64 else (lambda x: jnp.asarray(x, dtype))
    coef = [cast(ref[k]) for k in ("offset", "amplitude", "omega", "phase")]
    start = None
    if plant is not None:
        n = coef[0].shape[0]
        start = cast(np.stack([np.broadcast_to(np.asarray(plant[k], np.float64), (n,)) for k in ("q0", "qd0")]))
    return references.SumOfSinesParams(*coef, start=start)


def reference_max_abs(ref: dict, horizon: float, plant: dict | None = None) -> np.ndarray:
    """max_t |x_d,i(t)| over [0, horizon] of a validated reference section (host side), the
    blended start included (``reference.blend_time``, from the plant section's q0, qd0)."""
    blend = ref.get("blend_time", 0.0) if plant is not None else 0.0
    return references.max_abs(reference_params(ref, np.float64, plant), horizon, blend_time=blend)


def section_fields(cfg: dict | None, section: str) -> dict | None:
    """The fields of ``section`` for the kinds of ``cfg`` (validated or raw; the default kinds
    when None), or None for a section the config layer does not know."""
    if section in ("plant", "controller"):
        sec = (cfg or {}).get(section, {})
        name = sec.get("kind", DEFAULT_KINDS[section]) if isinstance(sec, dict) else DEFAULT_KINDS[section]
        return (plant_kind if section == "plant" else controller_kind)(name).fields
    if section in FIXED_KINDS:
        return FIXED_KINDS[section].fields
    return LOOP_SECTIONS.get(section)
