"""Random and gridded scenarios over any numeric config field.

A spec maps field paths to distributions, e.g. in TOML::

    [sweep.vary]
    "plant.err_m2"          = { dist = "uniform", low = -0.2, high = 0.2 }
    "disturbance.amplitude" = { dist = "normal", mean = 10.0, std = 2.0 }
    "observer.lipschitz"    = { dist = "log_uniform", low = 30.0, high = 300.0 }
    "plant.q0"              = { dist = "fixed", value = [0.1, 0.0] }
    "controller.k1"        = { dist = "grid", values = [50.0, 100.0, 200.0] }

Per-joint fields draw each joint independently (``per_joint = false`` draws one value for all
joints).  Grid fields enumerate their values by rollout index (several grids form their
Cartesian product, the first field varying slowest); random fields draw from
``fold_in(fold_in(key, index), field_number)``, so rollout ``index`` can be re-run alone and
gives the same numbers.

:func:`parse` refuses ``run.*`` fields (they shape the compiled loop, not its numbers) and
static fields (:func:`diffctrl.config.check_traceable`) and distributions that can draw outside
a field's declared bounds (a normal over a field that must be > 0, a uniform reaching
plant.delta <= -1, ...); :func:`support` gives the range a field can draw.
"""
from __future__ import annotations

import copy

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import config as config_lib
from diffctrl.errors import ConfigError

DISTS = {
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "log_uniform": ("low", "high"),
    "fixed": ("value",),
    "grid": ("values",),
}


class FieldDraw(NamedTuple):
    """How one config field is drawn per scenario (a ``[sweep.vary]`` / ``tune.vary`` entry)."""

    path: str
    dist: str
    args: dict
    shape: tuple  # () or (n,)
    per_joint: bool


class Spec(NamedTuple):
    fields: tuple[FieldDraw, ...]

    @property
    def paths(self) -> tuple[str, ...]:
        return tuple(f.path for f in self.fields)

    @property
    def grid_size(self) -> int:
        return math.prod(len(f.args["values"]) for f in self.fields if f.dist == "grid")


def parse(cfg: dict, raw: dict, where: str = "vary") -> Spec:
    """Validate a spec against a validated config; one-line ConfigError on any mistake."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must be a table of field = {{ dist = ... }}, got {raw!r}")
    fields = []
    for path, d in raw.items():
        loc = f"{where}.{path!r}"
        if "." not in path and isinstance(d, dict) and "dist" not in d and isinstance(cfg.get(path), dict):
            raise ConfigError(config_lib.quoted_field_hint(where, path, d))
        try:
            base = config_lib.get_field(cfg, path)
        except ConfigError:
            raise ConfigError(f"{loc}: unknown config field {path!r}") from None
        if isinstance(base, (bool, str)) or (isinstance(base, list) and base and isinstance(base[0], list)):
            raise ConfigError(f"{loc}: {path} is not a numeric field")
        if path.startswith("run."):
            raise ConfigError(f"{loc}: run.* fields (time step, horizon, rates) shape the compiled loop "
                              f"and cannot vary per rollout; run one sweep per value")
        try:
            config_lib.check_traceable(cfg, path)
        except ConfigError as exc:
            raise ConfigError(f"{loc}: {exc}") from None
        if not isinstance(d, dict) or "dist" not in d:
            raise ConfigError(f"{loc} must be a table with a 'dist' key, got {d!r}")
        dist = d["dist"]
        if dist not in DISTS:
            raise ConfigError(f"{loc}.dist must be one of {', '.join(DISTS)}, got {dist!r}")
        extra = set(d) - {"dist", "per_joint", *DISTS[dist]}
        if extra:
            raise ConfigError(f"{loc}: unknown key {sorted(extra)[0]!r} for dist = {dist!r}")
        missing = [k for k in DISTS[dist] if k not in d]
        if missing:
            raise ConfigError(f"{loc}: dist = {dist!r} needs {missing[0]!r}")
        per_joint = d.get("per_joint", True)
        if not isinstance(per_joint, bool):
            raise ConfigError(f"{loc}.per_joint must be true or false, got {per_joint!r}")
        shape = (len(base),) if isinstance(base, list) else ()
        args = {}
        for k in DISTS[dist]:
            v = d[k]
            if k == "values":
                if not isinstance(v, list) or not v:
                    raise ConfigError(f"{loc}.values must be a non-empty list, got {v!r}")
                arr = [_number_or_vec(f"{loc}.values", x, shape) for x in v]
            else:
                arr = _number_or_vec(f"{loc}.{k}", v, shape)
            args[k] = arr
        if dist in ("uniform", "log_uniform") and np.any(np.asarray(args["low"]) > np.asarray(args["high"])):
            raise ConfigError(f"{loc}: low must be <= high, got low={d['low']}, high={d['high']}")
        if dist == "log_uniform" and np.any(np.asarray(args["low"]) <= 0):
            raise ConfigError(f"{loc}: log_uniform needs low > 0, got {d['low']}")
        if dist == "normal" and np.any(np.asarray(args["std"]) < 0):
            raise ConfigError(f"{loc}: std must be >= 0, got {d['std']}")
        field = FieldDraw(path, dist, args, shape, per_joint)
        _check_bounds(cfg, loc, field)
        fields.append(field)
    return Spec(tuple(fields))


def support(f: FieldDraw) -> tuple[float, float]:
    """(lowest, highest) value the field can draw, over all joints (infinite for a normal)."""
    a = f.args
    if f.dist in ("uniform", "log_uniform"):
        return float(np.min(a["low"])), float(np.max(a["high"]))
    if f.dist == "fixed":
        return float(np.min(a["value"])), float(np.max(a["value"]))
    if f.dist == "grid":
        return float(min(np.min(v) for v in a["values"])), float(max(np.max(v) for v in a["values"]))
    if np.all(np.asarray(a["std"]) == 0):
        return float(np.min(a["mean"])), float(np.max(a["mean"]))
    return -math.inf, math.inf


def static_config(cfg: dict, spec: Spec) -> dict:
    """The config to compile a loop from for every draw of ``spec``: ``cfg`` with the static
    ``actuator.inverse_span`` (the demand the paper-deadzone inverse reaches) raised to cover
    1.2 x the largest ``actuator.tau_max`` the spec can draw.  No traced value is involved: the
    per-rollout numbers are still the draws, set through the params."""
    c = copy.deepcopy(cfg)
    for f in spec.fields:
        if f.path == "actuator.tau_max":
            c["actuator"]["inverse_span"] = max(c["actuator"]["inverse_span"], 1.2 * support(f)[1])
    return c


def _check_bounds(cfg: dict, loc: str, f: FieldDraw):
    """A draw must lie within the field's declared bounds (e.g. plant.delta > -1, gains > 0)."""
    sf = config_lib.field_schema(cfg, f.path)
    if sf is None or (sf.lo is None and sf.hi is None):
        return
    lo, hi = support(f)
    for x in (lo, hi):
        if not sf.admits(x):
            raise ConfigError(f"{loc}: {f.path} must be {sf.bounds_text()}, but dist = {f.dist!r} can draw {x}")


def _number_or_vec(loc, v, shape):
    ok = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
    if ok(v):
        return float(v)
    if isinstance(v, list) and shape and len(v) == shape[0] and all(ok(x) for x in v):
        return [float(x) for x in v]
    want = f"a number or a list of {shape[0]} numbers" if shape else "a number"
    raise ConfigError(f"{loc} must be {want}, got {v!r}")


def make_sampler(spec: Spec, dtype=jnp.float32) -> Callable:
    """``sample(key, index) -> {path: value}``: pure and traceable (vmap over ``index``)."""
    grid_sizes = [len(f.args["values"]) for f in spec.fields if f.dist == "grid"]

    def sample(key, index):
        k = jax.random.fold_in(key, index)
        out = {}
        gi = 0
        strides = [math.prod(grid_sizes[i + 1:]) for i in range(len(grid_sizes))]
        for num, f in enumerate(spec.fields):
            a = {name: jnp.asarray(v, dtype) for name, v in f.args.items()}
            draw_shape = f.shape if (f.per_joint and f.shape) else ()
            kf = jax.random.fold_in(k, num)
            if f.dist == "uniform":
                u = jax.random.uniform(kf, draw_shape, dtype)
                v = a["low"] + (a["high"] - a["low"]) * u
            elif f.dist == "log_uniform":
                u = jax.random.uniform(kf, draw_shape, dtype)
                v = jnp.exp(jnp.log(a["low"]) + (jnp.log(a["high"]) - jnp.log(a["low"])) * u)
            elif f.dist == "normal":
                v = a["mean"] + a["std"] * jax.random.normal(kf, draw_shape, dtype)
            elif f.dist == "fixed":
                v = a["value"]
            else:  # grid: mixed-radix digit of the index, first grid field slowest
                digit = (index // strides[gi]) % grid_sizes[gi]
                v = a["values"][digit]
                gi += 1
            out[f.path] = jnp.broadcast_to(v, f.shape) if f.shape else v
        return out

    return sample


def params_sampler(cfg: dict, spec: Spec) -> Callable:
    """``sample(key, index) -> LoopParams`` for one scenario (traceable)."""
    setter = config_lib.FieldSetter(cfg, spec.paths, where="vary")
    draw = make_sampler(spec, setter.dtype)
    return lambda key, index: setter.params(draw(key, index))
