"""A validated config -> the wired loop (static) and its params pytree (traceable).

Every section's params come from its declared fields (:mod:`diffctrl.spec`): the traceable
fields become arrays of the run's dtype, go to their declared ``param`` paths, and the kind's
``derive`` adds what no single field gives (the nominal model, grids, ...).  Static fields
(rates, flags, kinds, table sizes) only reach the loop through :func:`build_loop`, so
:func:`~diffctrl.config.setter.param_builder` refuses them.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import core
from diffctrl.config import kinds
from diffctrl.errors import ConfigError
from diffctrl.spec import BuildContext, Field, Kind, assemble


class Sim(NamedTuple):
    """Everything one config describes: the wired loop, its params, the validated config."""

    loop: core.Loop
    params: core.LoopParams
    config: dict
    seed: int


def run_dtype(cfg: dict):
    """The jnp dtype of a validated config's ``run.dtype``; a one-line ConfigError for float64
    without ``jax_enable_x64``."""
    if cfg["run"]["dtype"] == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError('run.dtype = "float64" needs jax_enable_x64: call '
                          'jax.config.update("jax_enable_x64", True) first (the CLI does this)')
    return jnp.float64 if cfg["run"]["dtype"] == "float64" else jnp.float32


def context(cfg: dict) -> BuildContext:
    """The :class:`~diffctrl.spec.BuildContext` of a validated config before the plant is built
    (no model, nominal params, disturbance or initial state yet)."""
    run = cfg["run"]
    pk = kinds.plant_kind(cfg["plant"]["kind"])
    return BuildContext(n=pk.n_joints(cfg["plant"]), dtype=run_dtype(cfg), dt=run["dt"], substeps=run["substeps"],
                        sample_every=run["sample_every"], model=None, nominal=None, regressor=pk.regressor,
                        disturbance=None, cfg=cfg)


def _values(fields: dict[str, Field], sec: dict, dtype) -> dict:
    """The section's traceable fields as arrays (static and bool/str/int fields left out)."""
    return {k: jnp.asarray(sec[k], dtype) for k, f in fields.items() if not f.static}


def section_kinds(cfg: dict) -> dict:
    """{section: its declaration} for the sections that carry traceable values: the fixed
    sections' Kinds, the plant's and the controller's kinds, and the loop's noise and task."""
    from diffctrl.config.sections import NOISE, TASK

    out = {s: kinds.FIXED_KINDS[s] for s in ("disturbance", "actuator", "observer", "reference")}
    out["plant"] = kinds.plant_kind(cfg["plant"]["kind"])
    out["controller"] = kinds.controller_kind(cfg["controller"]["kind"])
    out["noise"], out["task"] = Kind(fields=NOISE), Kind(fields=TASK)
    return out


def field_values(cfg: dict) -> dict[str, dict]:
    """Every traceable field of a validated config as an array of the run's dtype, by section:
    ``{"controller": {"k1": ..., ...}, "plant": {...}, ...}``: the numbers the params are made
    from (:func:`params_from_values`)."""
    dtype = run_dtype(cfg)
    return {s: _values(k.fields, cfg[s], dtype) for s, k in section_kinds(cfg).items()}


def assemble_section(kind, v: dict, ctx: BuildContext):
    """A Kind / ControllerKind's params from its section's values ``v``: the fields' declared
    paths plus ``derive(v, ctx)``."""
    leaves = {p: v[k] for k, f in kind.fields.items() for p in f.paths(k)}
    if kind.derive is not None:
        leaves.update(kind.derive(v, ctx))
    return assemble(kind.params_type, leaves)


def build_loop(cfg: dict) -> core.Loop:
    """The static part: components and run config (no numbers that can be swept or tuned)."""
    run = cfg["run"]
    ctx = context(cfg)
    plant, model = kinds.plant_kind(cfg["plant"]["kind"]).make(cfg["plant"], ctx)
    ctx = ctx._replace(model=model)
    make = lambda name: kinds.FIXED_KINDS[name].make(cfg[name], ctx)
    loop_cfg = core.LoopConfig.from_section({**run, **cfg["task"], "noise": cfg["noise"]["enabled"]}, n_joints=ctx.n,
                                            n_steps=int(round(run["horizon"] / ctx.dt)),
                                            reference_lead=reference_lead(cfg))
    return core.make_loop(loop_cfg, plant=plant, actuator=make("actuator"), observer=make("observer"),
                          controller=kinds.controller_kind(cfg["controller"]["kind"]).make(cfg["controller"], ctx),
                          reference=make("reference"))


def reference_lead(cfg: dict) -> int:
    """Control steps from t_k to the instant of the controller's reference (``run.reference_time``):
    0 for "sample"; for "estimate" the instant of the estimate the observer hands over, t_k with
    ``observer.aligned = true``, its one-step prediction for t_{k+1} with ``aligned = false``."""
    if cfg["run"]["reference_time"] == "sample":
        return 0
    return 0 if cfg["observer"]["aligned"] else 1


def plant_and_nominal(cfg: dict, values: dict, ctx: BuildContext | None = None):
    """(the plant's params, the nominal model's params, the context with both) from the values of
    :func:`field_values`: the disturbance and the plant, Eq. (1)-(4)'s true and nominal arm."""
    ctx = context(cfg) if ctx is None else ctx
    dist = assemble_section(kinds.FIXED_KINDS["disturbance"], values["disturbance"], ctx)
    plant_params, nominal = kinds.plant_kind(cfg["plant"]["kind"]).params(values["plant"], ctx._replace(disturbance=dist))
    n = ctx.n
    start = jnp.stack([jnp.broadcast_to(values["plant"][k], (n,)) for k in ("q0", "qd0")])
    return plant_params, nominal, ctx._replace(disturbance=dist, nominal=nominal, initial_state=start)


def params_from_values(cfg: dict, values: dict) -> core.LoopParams:
    """The LoopParams pytree from the traceable values ``values`` (:func:`field_values`'s form;
    they may be traced); ``cfg`` gives the static part only (kinds, flags, table sizes)."""
    plant_params, _, ctx = plant_and_nominal(cfg, values)
    ck = kinds.controller_kind(cfg["controller"]["kind"])
    constraint = values["controller"][ck.bound] if cfg["task"]["follow_k_a"] else values["task"]["constraint"]
    sec = lambda name: assemble_section(kinds.FIXED_KINDS[name], values[name], ctx)
    return core.LoopParams(plant=plant_params, actuator=sec("actuator"), observer=sec("observer"),
                           controller=assemble_section(ck, values["controller"], ctx), reference=sec("reference"),
                           constraint=constraint, noise_std=values["noise"]["position_std"])


def build_params(cfg: dict) -> core.LoopParams:
    """The numbers: a LoopParams pytree (:func:`params_from_values` of :func:`field_values`)."""
    return params_from_values(cfg, field_values(cfg))


def build(cfg: dict) -> Sim:
    """Build the loop and its parameter pytree from a *validated* config.

    Parameters
    ----------
    cfg : dict
        The output of :func:`validate`.

    Returns
    -------
    Sim
        ``(loop, params, config, seed)``; see :func:`~diffctrl.config.load`.
    """
    return Sim(loop=build_loop(cfg), params=build_params(cfg), config=cfg, seed=cfg["run"]["seed"])


# ----------------------------------------------------------------------------------------------
# Fields by path.


def get_field(cfg: dict, path: str):
    """The value at ``section.key`` (e.g. ``"controller.k1"``) of a validated config."""
    sec, _, key = path.partition(".")
    if sec not in cfg or not isinstance(cfg[sec], dict) or key not in cfg[sec]:
        raise ConfigError(f"unknown field {path!r}")
    return cfg[sec][key]


def field_schema(cfg: dict | None, path: str) -> Field | None:
    """The declared Field of ``section.key`` (the plant's and controller's kinds decide theirs;
    the default kinds for ``cfg = None``), or None for a field without one."""
    sec, _, key = path.partition(".")
    return (kinds.section_fields(cfg, sec) or {}).get(key)


def tunable_fields(cfg: dict | None = None) -> tuple[str, ...]:
    """The fields declared ``tunable`` for the kinds of ``cfg`` (the default kinds when None),
    in section order: the tuner's default gains."""
    from diffctrl.config.validate import SECTIONS

    return tuple(f"{sec}.{key}" for sec in SECTIONS for key, f in (kinds.section_fields(cfg, sec) or {}).items()
                 if f.tunable)


def check_traceable(cfg: dict, path: str) -> None:
    """A one-line ConfigError unless ``path`` can be set per rollout (:mod:`diffctrl.config.setter`)."""
    value = get_field(cfg, path)
    f = field_schema(cfg, path)
    if f is None or f.static:
        raise ConfigError(f"{path} is static (it shapes the compiled loop) and cannot be set per rollout; "
                          f"change it in the config instead")
    if f.kind == "matrix" or isinstance(value, (bool, str)):
        raise ConfigError(f"{path} is not a numeric per-joint or scalar field")
    if path == "noise.position_std" and not cfg["noise"]["enabled"]:
        raise ConfigError("noise.position_std cannot be set with noise.enabled = false (the loop is compiled "
                          "without noise): set noise.enabled = true")
    if path == "task.constraint" and cfg["task"]["follow_k_a"]:
        raise ConfigError("task.constraint follows controller.k_a (task.follow_k_a = true): set controller.k_a")
