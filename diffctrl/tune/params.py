"""The tuner's parametrisation: one map per tuned field between unconstrained θ and the field's
physical value, shared by every method (gradient, CMA-ES and the population search all move θ).

Per field (an entry of ``tune.fields``, :class:`~diffctrl.tune.settings.FieldSpec`):

* ``scale = "log"``, no bounds: g = offset + exp(θ) (``tune.transform = "softplus"``: softplus);
* ``scale = "linear"``, no bounds: g = s·θ with s = |g0| (the config's value; 1 if it is 0), so
  θ moves in units of the field's own size (only for a field without declared bounds);
* ``low``/``high`` given: g = low + (high − low)·σ(θ) (linear) or
  g = exp(ln low + (ln high − ln low)·σ(θ)) (log), σ the logistic function: g stays in
  [low, high] for every θ.

The default scale is ``log`` where the tuned values are positive (declared ``> 0`` or ``>= 0``,
or ``low > 0``) and ``linear`` elsewhere.  The controller's barrier bound (``controller.k_a`` of
the BLF) keeps k_a > max_t |x_d(t)| for every θ, Eq. (27): unbounded, k_a = k_lo + exp(θ) with
k_lo = max_t |x_d| + ``tune.k_a_margin`` over the longer of the tuning and evaluation horizons;
bounded, ``low`` must be at least k_lo.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import config as config_lib
from diffctrl.config import ConfigError
from diffctrl.tune.settings import CONTROLLER_SIDE, FieldSpec, Settings

RESERVED = ("observer.eps", "task.constraint")  # set by the tuner itself
MAP_KINDS = ("log", "softplus", "linear", "log_bounded", "linear_bounded")


class FieldMap(NamedTuple):
    """θ[path] <-> the physical value of one tuned field (host-side floats: static under jit)."""

    kind: str  # one of MAP_KINDS
    offset: float = 0.0  # log / softplus: added to the positive part (the barrier bound's k_lo)
    scale: float = 1.0  # linear: g = scale·θ
    low: float = 0.0  # bounded maps
    high: float = 1.0

    def forward(self, theta):
        k = self.kind
        if k == "log":
            return self.offset + jnp.exp(theta)
        if k == "softplus":
            return self.offset + jax.nn.softplus(theta)
        if k == "linear":
            return self.scale * theta
        u = jax.nn.sigmoid(theta)
        if k == "linear_bounded":
            return self.low + (self.high - self.low) * u
        lo, hi = np.log(self.low), np.log(self.high)
        return jnp.exp(lo + (hi - lo) * u)

    def inverse(self, g):
        g = np.asarray(g, np.float64)
        k = self.kind
        if k == "log":
            return np.log(g - self.offset)
        if k == "softplus":
            g = g - self.offset
            return g + np.log(-np.expm1(-g))
        if k == "linear":
            return g / self.scale
        if k == "linear_bounded":
            u = (g - self.low) / (self.high - self.low)
        else:
            u = (np.log(g) - np.log(self.low)) / (np.log(self.high) - np.log(self.low))
        return np.log(u) - np.log1p(-u)


def positive(transform: str, theta):
    return jnp.exp(theta) if transform == "log" else jax.nn.softplus(theta)


def positive_inverse(transform: str, g):
    return FieldMap("log" if transform == "log" else "softplus").inverse(g)


def _num(x) -> str:
    """A number (or a per-joint list) as the config would write it: 100, 0.5, [2.1, 3]."""
    if np.ndim(x):
        return "[" + ", ".join(_num(v) for v in np.ravel(x)) + "]"
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(round(x, 6))


def lookup_schema(cfg: dict, path: str):
    """The declared Field of a tunable ``path``: one-line errors for a reserved, unknown, static
    or non-numeric field."""
    where = f"tune.fields: {path!r}"
    if path in RESERVED:
        raise ConfigError(f"{where} is reserved: the tuner sets it itself")
    field = config_lib.field_schema(cfg, path)
    if field is None or path.partition(".")[2] not in cfg.get(path.partition(".")[0], {}):
        kinds = f"plant kind {cfg['plant']['kind']!r}, controller kind {cfg['controller']['kind']!r}"
        raise ConfigError(f"{where} is not a field of this config ({kinds})")
    if field.static:
        raise ConfigError(f"{where} is static (it shapes the compiled loop) and cannot be tuned")
    if field.kind not in ("float", "vec"):
        raise ConfigError(f"{where} is not a numeric scalar or per-joint field")
    try:
        config_lib.check_traceable(cfg, path)
    except ConfigError as exc:
        raise ConfigError(f"tune.fields: {exc}") from None
    return field


def _field_map(spec: FieldSpec, field, value, k_lo, transform: str) -> FieldMap:
    path, low, high = spec.path, spec.low, spec.high
    where = f"tune.fields: {path}"
    vals = np.atleast_1d(np.asarray(value, np.float64))
    bounded = low is not None
    if bounded:
        for name, b in (("low", low), ("high", high)):
            if not field.admits(b):
                raise ConfigError(f"{where} {name} = {_num(b)} is outside the field's declared bounds "
                                  f"({field.bounds_text()})")
        if k_lo is not None and low < float(np.max(k_lo)):
            raise ConfigError(f"{where} low = {_num(low)} must be >= max |x_d| + tune.k_a_margin = "
                              f"{_num(np.max(k_lo))} (the barrier must stay feasible, Eq. (27))")
        if not np.all((vals > low) & (vals < high)):
            raise ConfigError(f"{where} = {_num(value)} must lie strictly between low = {_num(low)} and "
                              f"high = {_num(high)}")
    declared_pos = field.lo is not None and field.lo >= 0
    positive_range = (low > 0) if bounded else declared_pos
    scale = spec.scale or ("log" if positive_range else "linear")
    if scale == "log":
        if not positive_range or not np.all(vals > 0):
            raise ConfigError(f"{where} = {_num(value)} on a log scale, but it can be <= 0 (declared "
                              f"{field.bounds_text() or 'unbounded'}): give low > 0 or scale = \"linear\"")
        if bounded:
            return FieldMap("log_bounded", low=low, high=high)
        return FieldMap(transform, offset=0.0 if k_lo is None else k_lo)
    if bounded:
        return FieldMap("linear_bounded", low=low, high=high)
    if field.lo is not None or field.hi is not None or k_lo is not None:
        raise ConfigError(f"{where} on a linear scale needs low and high (declared {field.bounds_text()}): "
                          f"e.g. {{field = \"{path}\", low = ..., high = ...}}, or scale = \"log\"")
    s = float(np.max(np.abs(vals)))
    return FieldMap("linear", scale=s if s > 0 else 1.0)


def start_value(base: dict, settings: Settings, path: str):
    """Where the tuner starts for ``path``: ``tune.init``'s value (shaped like the config's
    field: a number broadcast to every joint) or the config's value."""
    value = config_lib.get_field(base, path)
    init = dict(settings.init)
    if path not in init:
        return value
    v = given = init[path]
    where = f"tune.init.{path}"
    if isinstance(value, list):
        v = [v] * len(value) if isinstance(v, float) else list(v)
        if len(v) != len(value):
            raise ConfigError(f"{where} must be a number or a list of {len(value)} numbers, got {_num(given)}")
    elif not isinstance(v, float):
        raise ConfigError(f"{where} must be a number ({path} is not per joint), got {_num(given)}")
    field = config_lib.field_schema(base, path)
    if field is not None and not all(field.admits(x) for x in np.atleast_1d(v)):
        raise ConfigError(f"{where} = {_num(given)} is outside the field's declared bounds ({field.bounds_text()})")
    return v


def parametrise(base: dict, cfg_train: dict, settings: Settings, dtype) -> tuple[dict, dict, dict, dict]:
    """(shapes, maps, k_lo, start): path -> shape of θ[path] ((n,) per joint, () shared), its
    :class:`FieldMap`, the barrier bound's floor (k_a only), checked against the config and
    against the starting values, and those values (:func:`start_value`)."""
    n = len(base["plant"]["q0"])
    horizon = max(base["run"]["horizon"], cfg_train["run"]["horizon"])
    xd_max = config_lib.reference_max_abs(base["reference"], horizon, base["plant"])
    bound = config_lib.controller_kind(base["controller"]["kind"]).bound
    bound_path = f"controller.{bound}" if bound else None
    shapes, maps, k_lo, start_values = {}, {}, {}, {}
    for spec in settings.fields:
        path = spec.path
        field = lookup_schema(base, path)
        value = start_values[path] = start_value(base, settings, path)
        start = f"tune.init.{path}" if path in dict(settings.init) else path
        for d in dict.fromkeys([jnp.dtype(dtype).name, base["run"]["dtype"]]):  # the training and evaluation dtypes
            big = float(np.finfo(d).max)
            for what, v in ((start, value), (f"tune.fields: {path} low", spec.low),
                            (f"tune.fields: {path} high", spec.high)):
                if v is not None and np.any(np.abs(np.asarray(v, np.float64)) > big):
                    raise ConfigError(f"{what} = {_num(v)} is not finite in the tuning run's dtype {d!r} "
                                      f"(|x| <= {big:.4g})")
        vec = isinstance(value, list)
        if vec and not settings.per_joint and len(set(value)) > 1:
            raise ConfigError(f"tune.per_joint = false needs one value for all joints of {path}, got {value}")
        shapes[path] = (n,) if (vec and settings.per_joint) else ()
        lo = None
        if path == bound_path:
            lo = np.asarray(xd_max + settings.k_a_margin, np.float64)
            if not shapes[path]:
                lo = np.max(lo)  # one shared k_a above every joint's max |x_d|
            if spec.low is None and np.any(np.asarray(value) <= lo):
                raise ConfigError(f"{path} = {value} must exceed max |x_d| + tune.k_a_margin = "
                                  f"{np.round(np.asarray(lo), 4).tolist()} to be tuned")
        maps[path] = _field_map(spec, field, value, lo, settings.transform)
        if not settings.allow_plant and not path.startswith(CONTROLLER_SIDE):
            raise ConfigError(f"tune.fields: {path} belongs to the system being controlled, not to the controller: "
                              f"a tuner moves controller.*, observer.* and actuator.nominal_b_r / nominal_b_l; set "
                              f"tune.allow_plant = true to tune {path} anyway (e.g. to fit a model)")
        if lo is not None:
            k_lo[path] = jnp.asarray(lo, dtype)
    return shapes, maps, k_lo, start_values
