"""The registry of component kinds: the only module of the config layer that imports components.

Plants and controllers are chosen by ``kind`` and imported on first use (so a 2-DOF run never
imports mujoco); each module defines ``KIND`` (a :class:`~diffctrl.spec.PlantKind` or
:class:`~diffctrl.spec.ControllerKind`).  A new controller is one module with its params, its
component factory and its ``KIND``, plus one line in :data:`CONTROLLER_MODULES`.  The sections
with one implementation (actuator, observer, disturbance, reference) are in :data:`SECTIONS`.
"""
from __future__ import annotations

import importlib

import jax.numpy as jnp
import numpy as np

from diffctrl import actuators, disturbances, references
from diffctrl.config.schema import fmt
from diffctrl.config.sections import NOISE, RUN, TASK
from diffctrl.errors import ConfigError
from diffctrl.observers import hybrid
from diffctrl.spec import ControllerKind, Kind, PlantKind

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
# Sections with one implementation each; "plant" and "controller" go by kind.
SECTIONS: dict[str, Kind] = {
    "disturbance": disturbances.KIND,
    "actuator": actuators.KIND,
    "observer": hybrid.KIND,
    "reference": references.KIND,
}
# Sections of the loop itself (no component): their fields only.
LOOP_SECTIONS: dict[str, dict] = {"run": RUN, "noise": NOISE, "task": TASK}
DEFAULT_KINDS = {"plant": "two_link", "controller": "blf"}
_loaded: dict[tuple[str, str], object] = {}


def _kind(section: str, modules: dict, name):
    if name not in modules:
        raise ConfigError(f"{section}.kind must be one of {', '.join(sorted(modules))}, got {fmt(name)}")
    if (section, name) not in _loaded:
        _loaded[section, name] = importlib.import_module(modules[name]).KIND
    return _loaded[section, name]


def plant_kind(name) -> PlantKind:
    return _kind("plant", PLANT_MODULES, name)


def controller_kind(name) -> ControllerKind:
    return _kind("controller", CONTROLLER_MODULES, name)


def reference_params(ref: dict, dtype):
    """The reference section as SumOfSinesParams (NumPy float64 for host-side checks)."""
    cast = (lambda x: np.asarray(x, np.float64)) if dtype is np.float64 else (lambda x: jnp.asarray(x, dtype))
    return references.SumOfSinesParams(*(cast(ref[k]) for k in ("offset", "amplitude", "omega", "phase")))


def reference_max_abs(ref: dict, horizon: float) -> np.ndarray:
    """max_t |x_d,i(t)| over [0, horizon] of a validated reference section (host side)."""
    return references.max_abs(reference_params(ref, np.float64), horizon)


def section_fields(cfg: dict | None, section: str) -> dict | None:
    """The fields of ``section`` for the kinds of ``cfg`` (validated or raw; the default kinds
    when None), or None for a section the config layer does not know."""
    if section in ("plant", "controller"):
        sec = (cfg or {}).get(section, {})
        name = sec.get("kind", DEFAULT_KINDS[section]) if isinstance(sec, dict) else DEFAULT_KINDS[section]
        return (plant_kind if section == "plant" else controller_kind)(name).fields
    if section in SECTIONS:
        return SECTIONS[section].fields
    return LOOP_SECTIONS.get(section)
