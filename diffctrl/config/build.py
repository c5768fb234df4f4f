"""A validated config -> the wired loop (static) and its params pytree (traceable).

Every section's params come from its declared fields (:mod:`diffctrl.spec`): the traceable
fields become arrays of the run's dtype, go to their declared ``param`` paths, and the kind's
``derive`` adds what no single field gives (the nominal model, grids, ...).  Static fields
(rates, flags, kinds, table sizes) only reach the loop through :func:`build_loop`, so
:func:`param_builder` refuses them.
"""
from __future__ import annotations

import copy
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import core
from diffctrl.config import kinds
from diffctrl.config.kinds import reference_params as _reference_params  # noqa: F401 (old name)
from diffctrl.errors import ConfigError
from diffctrl.spec import BuildContext, Field, assemble


class Sim(NamedTuple):
    """Everything one config describes: the wired loop, its params, the validated config."""

    loop: core.Loop
    params: core.LoopParams
    config: dict
    seed: int


def _dtype(cfg: dict):
    if cfg["run"]["dtype"] == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError('run.dtype = "float64" needs jax_enable_x64: call '
                          'jax.config.update("jax_enable_x64", True) first (the CLI does this)')
    return jnp.float64 if cfg["run"]["dtype"] == "float64" else jnp.float32


def _context(cfg: dict) -> BuildContext:
    run = cfg["run"]
    pk = kinds.plant_kind(cfg["plant"]["kind"])
    return BuildContext(n=pk.n_joints(cfg["plant"]), dtype=_dtype(cfg), dt=run["dt"], substeps=run["substeps"],
                        sample_every=run["sample_every"], model=None, nominal=None, regressor=pk.regressor,
                        disturbance=None, cfg=cfg)


def _values(fields: dict[str, Field], sec: dict, dtype) -> dict:
    """The section's traceable fields as arrays (static and bool/str/int fields left out)."""
    return {k: jnp.asarray(sec[k], dtype) for k, f in fields.items() if not f.static}


def _assemble(kind, sec: dict, ctx: BuildContext):
    """A Kind / ControllerKind's params: declared paths plus ``derive``."""
    v = _values(kind.fields, sec, ctx.dtype)
    leaves = {p: v[k] for k, f in kind.fields.items() for p in f.paths(k)}
    if kind.derive is not None:
        leaves.update(kind.derive(v, ctx))
    return assemble(kind.params_type, leaves)


def build_loop(cfg: dict) -> core.Loop:
    """The static part: components and run config (no numbers that can be swept or tuned)."""
    run = cfg["run"]
    ctx = _context(cfg)
    plant, model = kinds.plant_kind(cfg["plant"]["kind"]).make(cfg["plant"], ctx)
    ctx = ctx._replace(model=model)
    make = lambda name: kinds.SECTIONS[name].make(cfg[name], ctx)
    loop_cfg = core.LoopConfig.from_section({**run, **cfg["task"], "noise": cfg["noise"]["enabled"]}, n_joints=ctx.n,
                                            n_steps=int(round(run["horizon"] / ctx.dt)), save_every=run["save_every"],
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


def build_params(cfg: dict) -> core.LoopParams:
    """The numbers: a LoopParams pytree.  Traceable: ``cfg`` values may be jax arrays."""
    ctx = _context(cfg)
    a = lambda x: jnp.asarray(x, ctx.dtype)
    dist = _assemble(kinds.SECTIONS["disturbance"], cfg["disturbance"], ctx)
    pk = kinds.plant_kind(cfg["plant"]["kind"])
    plant_params, nominal = pk.params(_values(pk.fields, cfg["plant"], ctx.dtype), ctx._replace(disturbance=dist))
    ctx = ctx._replace(nominal=nominal)
    ck = kinds.controller_kind(cfg["controller"]["kind"])
    task = cfg["task"]
    constraint = cfg["controller"][ck.bound] if task["follow_k_a"] else task["constraint"]
    return core.LoopParams(plant=plant_params, actuator=_assemble(kinds.SECTIONS["actuator"], cfg["actuator"], ctx),
                           observer=_assemble(kinds.SECTIONS["observer"], cfg["observer"], ctx),
                           controller=_assemble(ck, cfg["controller"], ctx),
                           reference=_assemble(kinds.SECTIONS["reference"], cfg["reference"], ctx),
                           constraint=a(constraint), noise_std=a(cfg["noise"]["position_std"]))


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
    """A one-line ConfigError unless ``path`` can be set through :func:`param_builder`."""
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


def param_builder(cfg: dict, fields: list[str] | tuple[str, ...], *,
                  partial: bool = False) -> Callable[[dict], core.LoopParams]:
    """A traceable map {"section.key": value} -> LoopParams with those fields replaced.

    The values may be traced (under jit / vmap / grad), so sweeps and the tuner can draw or
    optimise any traceable field.  Per-joint fields take shape (n,) (or a scalar, broadcast).
    Static fields (kinds, flags, rates, run.*) are refused with a ConfigError, as is
    ``noise.position_std`` while noise is disabled; with ``task.follow_k_a`` the constraint
    follows a given ``controller.k_a``.

    Parameters
    ----------
    cfg : dict
        A validated config (``sim.config``).
    fields : list of str
        The traceable fields to expose, e.g. ``["controller.k1", "plant.err_m2"]``.
    partial : bool
        False (the default): every call gives every declared field.  True: a declared field
        left out keeps the config's value.

    Returns
    -------
    callable
        ``make(values) -> LoopParams``: ``values`` maps the declared ``fields`` to real numbers
        or arrays in the field's unit (the config's: rad, s, N·m, ...); per-joint fields take
        shape (n,) or a scalar (broadcast), scalar fields a scalar.  A key not declared, a
        declared field missing (unless ``partial``), a value that is not a real number of the
        right shape (a string, None, a complex, a dict), or a concrete value that is not finite
        in the run's dtype raise a one-line ConfigError.

    Raises
    ------
    ConfigError
        A field that does not exist, is not numeric, or is static; ``cfg`` that is not a
        validated config.
    """
    from diffctrl.config.validate import SECTIONS

    if not (isinstance(cfg, dict) and all(isinstance(cfg.get(s), dict) for s in SECTIONS)
            and isinstance(cfg["task"].get("follow_k_a"), bool)):
        got = f"a dict with sections {sorted(cfg)}" if isinstance(cfg, dict) else type(cfg).__name__
        raise ConfigError(f"param_builder: cfg must be a validated config (sim.config of diffctrl.load_config, "
                          f"or config.validate(raw)), got {got}")
    if isinstance(fields, str) or not isinstance(fields, (list, tuple)) or not all(isinstance(f, str) for f in fields):
        raise ConfigError(f"param_builder: fields must be a list of 'section.key' names, got {fields!r}")
    fields = tuple(fields)
    for path in fields:
        check_traceable(cfg, path)
    dtype = _dtype(cfg)

    def make(values: dict) -> core.LoopParams:
        if not isinstance(values, dict):
            raise ConfigError(f"param_builder: values must be a dict {{field: value}}, got {type(values).__name__}")
        if not partial:
            missing = [p for p in fields if p not in values]
            if missing:
                raise ConfigError(f"param_builder: {missing[0]} was declared but not given (give every declared "
                                  f"field, or build with partial=True to keep the config's value for those left out)")
        c = copy.copy(cfg)
        for path, v in values.items():
            if path not in fields:
                raise ConfigError(f"param_builder: {path!r} was not declared")
            sec, _, key = path.partition(".")
            c[sec] = dict(c[sec])
            base = cfg[sec][key]
            c[sec][key] = _checked_value(path, v, len(base) if isinstance(base, list) else None, dtype)
        return build_params(c)

    return make


def _checked_value(path: str, v, n: int | None, dtype):
    """One param_builder value as an array of the run's dtype: a real number, or per joint a
    scalar (broadcast) or shape (n,); a one-line ConfigError otherwise."""
    want = "a real number" if n is None else f"a real number or an array of shape ({n},) (one per joint)"
    if v is None or isinstance(v, (bool, str, bytes, dict)):
        raise ConfigError(f"param_builder: {path} must be {want}, got {v!r}")
    try:
        host = np.asarray(v)  # a concrete value; a tracer (jit / vmap / grad) raises
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        host = None
    except (TypeError, ValueError):
        raise ConfigError(f"param_builder: {path} must be {want}, got {v!r}") from None
    kind, shape = (host.dtype.kind, host.shape) if host is not None else (jnp.result_type(v).kind, jnp.shape(v))
    if kind not in "fiu":
        raise ConfigError(f"param_builder: {path} must be {want}, got a value of dtype "
                          f"{host.dtype if host is not None else jnp.result_type(v)}")
    if shape not in ((), (n,)) if n is not None else shape != ():
        raise ConfigError(f"param_builder: {path} must be {want}, got shape {shape}")
    if host is not None and not np.all(np.abs(host.astype(np.float64)) <= np.finfo(dtype).max):
        raise ConfigError(f"param_builder: {path} = {v!r} is not finite in the run's dtype ({jnp.dtype(dtype).name})")
    a = jnp.asarray(v if host is None else host.astype(np.float64), dtype)
    return jnp.broadcast_to(a, (n,)) if n is not None and a.ndim == 0 else a
