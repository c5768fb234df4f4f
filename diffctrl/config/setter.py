"""Setting config fields on the params pytree: the params are the data.

A traceable field's value lives at its declared leaves of the loop's :class:`~diffctrl.core.LoopParams`
(its ``Field.param`` paths below its section: ``controller.k1`` at ``params.controller.k1``,
``observer.l1`` at its observer's path, ``noise.position_std`` at ``params.noise_std``; with
``task.follow_k_a`` a ``controller.k_a`` also at ``params.constraint``).  Setting such a field is a
replace of those leaves (:func:`replace_at`): no config is copied and nothing is rebuilt, so the
tuner, sweeps and compare vmap over the leaves.  The fields the build derives other leaves from
(a section's ``derive`` reads them, or they have no leaf: the plant's masses give the true and
nominal arm, a disturbance lives inside the plant's params, ``plant.q0`` is where the reference
starts) are set by rebuilding the params from the field values (:func:`~diffctrl.config.build.params_from_values`):
the config's values, the leaf fields as ``params`` holds them, and the given ones.

:class:`FieldSetter` decides which is which once, on the host, from the declarations (a
section's ``derive`` is run once on a mapping that records what it reads).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import core
from diffctrl.config.build import (check_traceable, field_values, get_field, params_from_values,
                                   plant_and_nominal, run_dtype, section_kinds)
from diffctrl.errors import ConfigError

ASSEMBLED = ("actuator", "observer", "controller", "reference")  # sections built from declared paths + derive


def replace_at(tree, path: tuple[str, ...], value):
    """``tree`` (nested NamedTuples) with the leaf at the attribute path ``path`` replaced."""
    if not path:
        return value
    head = path[0]
    return tree._replace(**{head: replace_at(getattr(tree, head), path[1:], value)})


def get_at(tree, path: tuple[str, ...]):
    """The leaf of ``tree`` at the attribute path ``path``."""
    for p in path:
        tree = getattr(tree, p)
    return tree


class _Reads(dict):
    """A dict that records the keys read from it (what a ``derive`` uses)."""

    def __init__(self, *a):
        super().__init__(*a)
        self.read = set()

    def __getitem__(self, k):
        self.read.add(k)
        return super().__getitem__(k)

    def get(self, k, default=None):
        self.read.add(k)
        return super().get(k, default)


def leaf_targets(cfg: dict, values: dict | None = None) -> dict[str, tuple]:
    """{"section.key": its leaf paths in LoopParams} for every traceable field that is only a
    leaf (nothing else is derived from it); the other traceable fields are absent.  ``values``:
    the config's :func:`~diffctrl.config.build.field_values`, if the caller has them."""
    kinds_ = section_kinds(cfg)
    with jax.ensure_compile_time_eval():
        values = field_values(cfg) if values is None else values
        _, _, ctx = plant_and_nominal(cfg, values)
        out = {}
        for sec in ASSEMBLED:
            kind = kinds_[sec]
            v = _Reads(values[sec])
            if kind.derive is not None:
                kind.derive(v, ctx)
            for key, f in kind.fields.items():
                if not f.static and f.paths(key) and key not in v.read:
                    out[f"{sec}.{key}"] = tuple((sec, *p.split(".")) for p in f.paths(key))
    bound = kinds_["controller"].bound
    if cfg["task"]["follow_k_a"]:
        out.pop("task.constraint", None)
        if f"controller.{bound}" in out:
            out[f"controller.{bound}"] += (("constraint",),)
    else:
        out["task.constraint"] = (("constraint",),)
    out["noise.position_std"] = (("noise_std",),)
    return out


class FieldSetter:
    """``setter(params, values) -> params``: the LoopParams ``params`` with the fields of
    ``values`` ({"section.key": value}, each one of ``fields``) set; traceable.

    A leaf field is replaced in place; if ``values`` holds a field the build derives from (see the
    module), the params are rebuilt from the config's values, ``params``' leaf fields and
    ``values`` (so such fields are set in one call, from the config's params).  ``get(params,
    path)`` reads a leaf field back (how a tuned result is written from its params).
    """

    def __init__(self, cfg: dict, fields, *, where: str = "param_builder"):
        from diffctrl.config.validate import SECTIONS

        if not (isinstance(cfg, dict) and all(isinstance(cfg.get(s), dict) for s in SECTIONS)
                and isinstance(cfg["task"].get("follow_k_a"), bool)):
            got = f"a dict with sections {sorted(cfg)}" if isinstance(cfg, dict) else type(cfg).__name__
            raise ConfigError(f"{where}: cfg must be a validated config (sim.config of diffctrl.load_config, "
                              f"or config.validate(raw)), got {got}")
        if isinstance(fields, str) or not isinstance(fields, (list, tuple)) or not all(isinstance(f, str) for f in fields):
            raise ConfigError(f"{where}: fields must be a list of 'section.key' names, got {fields!r}")
        for path in fields:
            check_traceable(cfg, path)
        self.cfg, self.fields, self.where = cfg, tuple(fields), where
        self.dtype = run_dtype(cfg)
        self.config_values = {p: get_field(cfg, p) for p in self.fields}  # the config's own (plain data)
        self.sizes = {p: len(v) if isinstance(v, list) else None for p, v in self.config_values.items()}  # joints or None
        with jax.ensure_compile_time_eval():  # concrete arrays, even when made inside a trace
            self.values = field_values(cfg)  # every traceable field's value, by section (what a rebuild starts from)
        self.targets = leaf_targets(cfg, self.values)
        self._params = None

    def leaf(self, path: str) -> bool:
        """Whether ``path`` is set by a replace of its leaves (no rebuild)."""
        return path in self.targets

    def config_params(self) -> core.LoopParams:
        """The config's own params (built once, outside any trace)."""
        if self._params is None:
            with jax.ensure_compile_time_eval():
                self._params = params_from_values(self.cfg, self.values)
        return self._params

    def params(self, values: dict) -> core.LoopParams:
        """The config's params with ``values`` set."""
        return self(self.config_params(), values)

    def check(self, values: dict) -> dict:
        """``values`` as arrays of the run's dtype (per-joint ones (n,)); one-line ConfigErrors."""
        if not isinstance(values, dict):
            raise ConfigError(f"{self.where}: values must be a dict {{field: value}}, got {type(values).__name__}")
        out = {}
        for path, v in values.items():
            if path not in self.sizes:
                raise ConfigError(f"{self.where}: {path!r} was not declared")
            out[path] = checked_value(path, v, self.sizes[path], self.dtype, self.where)
        return out

    def __call__(self, params: core.LoopParams, values: dict) -> core.LoopParams:
        values = self.check(values)
        derived = [p for p in values if p not in self.targets]
        if derived:
            tree = dict(self.values)
            for path, leaves in self.targets.items():  # the leaf fields as params holds them
                sec, _, key = path.partition(".")
                if path not in values:
                    tree[sec] = {**tree[sec], key: get_at(params, leaves[0])}
            for path in derived:
                sec, _, key = path.partition(".")
                tree[sec] = {**tree[sec], key: values[path]}
            params = params_from_values(self.cfg, tree)
        for path, v in values.items():
            for leaf in self.targets.get(path, ()):
                params = replace_at(params, leaf, v)
        return params

    def read(self, params: core.LoopParams, values: dict) -> dict:
        """{path: plain value} of the fields of ``values`` as ``params`` holds them, in the run's
        dtype, shaped like the config's fields (a list per joint): a leaf field read from its
        leaf, a field the build derives from (no leaf to read) from ``values``."""
        return {p: self.plain(p, self.get(params, p) if self.leaf(p) else np.asarray(v, self.dtype))
                for p, v in values.items()}

    def plain(self, path: str, value):
        """``value`` of field ``path`` as the config holds it: a float, or a list per joint (a
        shared value broadcast)."""
        x = np.asarray(value, np.float64)
        return np.broadcast_to(x, (self.sizes[path],)).tolist() if self.sizes[path] else float(x)

    def get(self, params: core.LoopParams, path: str):
        """The value of the leaf field ``path`` in ``params``."""
        if path not in self.targets:
            raise ConfigError(f"{self.where}: {path} is not a leaf of the params (the build derives from it)")
        return get_at(params, self.targets[path][0])


def param_builder(cfg: dict, fields: list[str] | tuple[str, ...], *,
                  partial: bool = False) -> Callable[[dict], core.LoopParams]:
    """A traceable map {"section.key": value} -> LoopParams: the config's params with those
    fields set (:class:`FieldSetter`).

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
    setter = FieldSetter(cfg, fields)

    def make(values: dict) -> core.LoopParams:
        if not partial and isinstance(values, dict):
            missing = [p for p in setter.fields if p not in values]
            if missing:
                raise ConfigError(f"param_builder: {missing[0]} was declared but not given (give every declared "
                                  f"field, or build with partial=True to keep the config's value for those left out)")
        return setter.params(values)

    return make


def checked_value(path: str, v, n: int | None, dtype, where: str = "param_builder"):
    """One field value as an array of the run's dtype: a real number, or per joint a scalar
    (broadcast) or shape (n,); a one-line ConfigError otherwise."""
    want = "a real number" if n is None else f"a real number or an array of shape ({n},) (one per joint)"
    if v is None or isinstance(v, (bool, str, bytes, dict)):
        raise ConfigError(f"{where}: {path} must be {want}, got {v!r}")
    try:
        host = np.asarray(v)  # a concrete value; a tracer (jit / vmap / grad) raises
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        host = None
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {path} must be {want}, got {v!r}") from None
    kind, shape = (host.dtype.kind, host.shape) if host is not None else (jnp.result_type(v).kind, jnp.shape(v))
    if kind not in "fiu":
        raise ConfigError(f"{where}: {path} must be {want}, got a value of dtype "
                          f"{host.dtype if host is not None else jnp.result_type(v)}")
    if shape not in ((), (n,)) if n is not None else shape != ():
        raise ConfigError(f"{where}: {path} must be {want}, got shape {shape}")
    if host is not None and not np.all(np.abs(host.astype(np.float64)) <= np.finfo(dtype).max):
        raise ConfigError(f"{where}: {path} = {v!r} is not finite in the run's dtype ({jnp.dtype(dtype).name})")
    a = jnp.asarray(v if host is None else host.astype(np.float64), dtype)
    return jnp.broadcast_to(a, (n,)) if n is not None and a.ndim == 0 else a
