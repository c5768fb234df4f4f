"""A raw config dict -> the validated config: every section checked against its declared
fields, defaults filled, cross-section facts checked (horizon / dt, the barrier's feasibility)."""
from __future__ import annotations

import math

import numpy as np

from diffctrl.config import kinds
from diffctrl.config.schema import check_value, validate_section
from diffctrl.config.sections import NOISE, RUN, TASK
from diffctrl.core import MAX_STEPS
from diffctrl.errors import ConfigError

SECTIONS = ("run", "plant", "disturbance", "noise", "actuator", "observer", "controller",
            "reference", "task")


def _finish(kind, sec: dict):
    if kind.finish is not None:
        kind.finish(sec)


def _run(raw: dict) -> dict:
    run = validate_section("run", raw, RUN, None)
    n_steps = run["horizon"] / run["dt"]
    if abs(n_steps - round(n_steps)) > 1e-6 * max(1.0, n_steps):
        raise ConfigError(f"run.horizon = {run['horizon']} is not a multiple of run.dt = {run['dt']}")
    if run["steady_start"] >= run["horizon"]:
        raise ConfigError(f"run.steady_start = {run['steady_start']} must be below run.horizon = {run['horizon']}")
    steps = int(round(n_steps))
    if steps >= MAX_STEPS:
        raise ConfigError(f"run.horizon = {run['horizon']:g} s at run.dt = {run['dt']:g} s is {steps} control "
                          f"steps: at most {MAX_STEPS - 1} in one run (the step counter is int32); shorten "
                          f"run.horizon or raise run.dt")
    if math.ceil(run["steady_start"] / run["dt"] - 1e-9) >= steps:  # no step k with k dt >= steady_start
        raise ConfigError(f"run.steady_start = {run['steady_start']} leaves the steady window empty: the last step "
                          f"starts at {(steps - 1) * run['dt']:g} s (run.horizon = {run['horizon']}, run.dt = {run['dt']})")
    if run["sample_every"] > steps:
        raise ConfigError(f"run.sample_every = {run['sample_every']} exceeds the run's {steps} control steps "
                          f"(the position would be measured once, at t = 0)")
    if steps % run["save_every"]:
        raise ConfigError(f"run.save_every = {run['save_every']} must divide the {steps} steps of the horizon")
    return run


def _reference(raw: dict, n: int) -> dict:
    kind = kinds.FIXED_KINDS["reference"]
    ref = validate_section("reference", raw, kind.fields, None)
    _finish(kind, ref)
    for key in ("offset", "amplitude", "omega", "phase"):
        ref[key] = check_value(f"reference.{key}", kind.fields[key], ref[key], n)
    if not (len(ref["amplitude"][0]) == len(ref["omega"][0]) == len(ref["phase"][0])):
        raise ConfigError(f"reference.amplitude, omega and phase must be {n} rows of equal length, "
                          f"got amplitude={ref['amplitude']}")
    return ref


def _task(raw: dict, controller: dict, bound_key: str | None, n: int) -> dict:
    """The output constraint: explicit, or following the controller's barrier bound k_a."""
    task = validate_section("task", raw, TASK, n)
    given = bool(task["constraint"])
    if task["follow_k_a"] is None:
        task["follow_k_a"] = not given and bound_key is not None
    ckind = controller["kind"]
    if task["follow_k_a"]:
        if bound_key is None:
            raise ConfigError(f"task.follow_k_a = true needs a controller with a barrier bound, "
                              f"got controller.kind = {ckind!r}")
        if given and task["constraint"] != controller[bound_key]:
            raise ConfigError(f"task.constraint = {task['constraint']} differs from controller.{bound_key} = "
                              f"{controller[bound_key]} with task.follow_k_a = true")
        task["constraint"] = list(controller[bound_key])
    elif not given:
        why = " (it has no barrier bound to follow)" if bound_key is None else " and task.follow_k_a = false"
        raise ConfigError(f"task.constraint is required with controller.kind = {ckind!r}{why}: the output bound "
                          f"|q_i| < constraint_i in rad, e.g. task.constraint = {[100.0] * n} (the paper case's k_a)")
    return task


def validate(raw: dict, extra_sections: tuple[str, ...] = ()) -> dict:
    """Validate a raw config; returns the full config with every default filled in."""
    for name in raw:
        if name not in SECTIONS and name not in extra_sections:
            raise ConfigError(f"unknown section [{name}] (known: {', '.join(SECTIONS + extra_sections)})")
    get = lambda name: raw.get(name, {})
    cfg = {"run": _run(get("run"))}
    plant_raw = get("plant")
    pk = kinds.plant_kind(plant_raw.get("kind", kinds.DEFAULT_KINDS["plant"]) if isinstance(plant_raw, dict)
                          else kinds.DEFAULT_KINDS["plant"])
    n = pk.n_joints(plant_raw)
    cfg["plant"] = validate_section("plant", plant_raw, pk.fields, n)
    _finish(pk, cfg["plant"])
    for name in ("disturbance", "noise", "actuator", "observer"):
        kind = kinds.FIXED_KINDS.get(name)
        cfg[name] = validate_section(name, get(name), kind.fields if kind else NOISE, n)
        if kind:
            _finish(kind, cfg[name])
    noise = cfg["noise"]
    if noise["position_std"] > 0 and not noise["enabled"]:
        raise ConfigError(f"noise.position_std = {noise['position_std']} needs noise.enabled = true")

    ctrl_raw = get("controller")
    ck = kinds.controller_kind(ctrl_raw.get("kind", kinds.DEFAULT_KINDS["controller"])
                               if isinstance(ctrl_raw, dict) else kinds.DEFAULT_KINDS["controller"])
    cfg["controller"] = validate_section("controller", ctrl_raw, ck.fields, n)
    _finish(ck, cfg["controller"])
    cfg["reference"] = _reference(get("reference"), n)
    cfg["task"] = _task(get("task"), cfg["controller"], ck.bound, n)
    _check_feasible(cfg, ck.bound)
    _check_dtype_range(cfg)
    for name in extra_sections:
        if name in raw:
            cfg[name] = raw[name]
    return cfg


def _check_dtype_range(cfg: dict):
    """Every number of the loop's sections must be finite in the run's dtype (1e300 is a float64
    but overflows float32: every rollout would be non-finite)."""
    dtype = cfg["run"]["dtype"]
    big = float(np.finfo(dtype).max)
    for name in SECTIONS[1:]:
        for key, f in (kinds.section_fields(cfg, name) or {}).items():
            v = cfg[name].get(key)
            if f.kind not in ("float", "vec", "matrix") or v is None:
                continue
            if np.any(np.abs(np.asarray(v, np.float64)) > big):
                raise ConfigError(f"{name}.{key} = {v} is not finite in run.dtype = {dtype!r} (|x| <= {big:.4g}); "
                                  f"use a smaller value or run.dtype = \"float64\"")


def _check_feasible(cfg: dict, bound_key: str | None):
    """The reference and the initial position must lie inside the barrier / output bound."""
    xd_max = kinds.reference_max_abs(cfg["reference"], cfg["run"]["horizon"], cfg["plant"])
    if bound_key is not None:
        bound, field = np.asarray(cfg["controller"][bound_key]), f"controller.{bound_key}"
    else:
        bound, field = np.asarray(cfg["task"]["constraint"]), "task.constraint"
    if np.any(bound <= xd_max):
        raise ConfigError(f"{field} = {list(map(float, bound))} must exceed max |x_d| = "
                          f"{[round(float(x), 4) for x in xd_max]} (BLF infeasible from the start)")
    q0 = np.asarray(cfg["plant"].get("q0", [0.0] * len(bound)))
    if np.any(np.abs(q0) >= bound):
        raise ConfigError(f"plant.q0 = {q0.tolist()} must lie inside {field} = {bound.tolist()}")


def constraint_follows_k_a(cfg: dict) -> bool:
    """Whether the output constraint is the controller's barrier bound (``task.follow_k_a``):
    the params builder then sets it from ``controller.k_a``, traced or not."""
    return bool(cfg["task"]["follow_k_a"])
