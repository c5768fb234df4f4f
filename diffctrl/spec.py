"""How a component declares its config fields: one :class:`Field` per number, flag or choice.

A component module (a plant, controller, observer, actuator, ...) declares its section once,
next to its params NamedTuple, as a :class:`Kind`: the fields (type, default, bounds, unit, doc,
whether the field is static or tunable and where its value goes in the params pytree), the
factory of the component and the assembly of its params.  The config layer
(:mod:`diffctrl.config`) derives from that one declaration the section's validation, the
traceable params builder and the tuner's default field list; :func:`config_class` makes the
component's frozen config dataclass from the same Fields (its static ones: no second default, no
hand mapping in ``make``).  This module imports nothing from diffctrl, so components depend only on it, on :mod:`diffctrl.core` and on
:mod:`diffctrl.errors`.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any, Callable, NamedTuple

KINDS = ("float", "int", "bool", "str", "vec", "matrix")
# A default that the section's ``finish`` fills in during validation (e.g. from other fields).
AUTO = "<auto>"


def _num(x) -> str:
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


class Field:
    """One config field.

    kind: "float" | "int" | "bool" | "str" | "vec" (n floats, a scalar broadcasts) | "matrix".
    default: the value when the key is absent; ``None``: required; :data:`AUTO`: filled in by
        the section's ``finish`` during validation; ``[]`` for a vec/matrix: optional, unset.
    gt / ge / lt / le: numeric bounds (every entry of a vec or matrix), e.g. ``gt=0`` for a gain,
        ``gt=-1`` for a relative error, ``ge=0, lt=2**32`` for a seed.  ``positive=True`` and
        ``nonneg=True`` are shorthands for ``gt=0`` and ``ge=0``.
    choices: allowed strings.
    unit, doc: for humans (README, error messages).
    static: the value shapes the compiled loop (rates, horizon, table sizes): it cannot be set
        through the traceable params builder, swept or tuned.  bool, int and str fields are
        always static.
    tunable: in the tuner's default field list (a gain that must be > 0: it is tuned in log space).
    param: where the value goes in the component's params pytree, a dotted attribute path
        ("levant.l1") or a tuple of paths; "" (the default) is the field's own name, ``None``: no
        leaf of its own (static, or used by the kind's ``derive``).
    """

    __slots__ = ("kind", "default", "lo", "hi", "lo_open", "hi_open", "choices", "unit", "doc", "static",
                 "tunable", "param")

    def __init__(self, kind: str, default: Any = None, *, gt=None, ge=None, lt=None, le=None,
                 positive: bool = False, nonneg: bool = False, choices: tuple = (), unit: str = "",
                 doc: str = "", static: bool = False, tunable: bool = False, param: str | tuple | None = ""):
        if kind not in KINDS:
            raise ValueError(f"Field kind must be one of {KINDS}, got {kind!r}")
        if positive:
            gt = 0.0
        if nonneg:
            ge = 0.0
        if gt is not None and ge is not None or lt is not None and le is not None:
            raise ValueError("Field: give one lower and one upper bound at most")
        s = object.__setattr__
        s(self, "kind", kind)
        s(self, "default", default)
        s(self, "lo", gt if gt is not None else ge)
        s(self, "lo_open", gt is not None)
        s(self, "hi", lt if lt is not None else le)
        s(self, "hi_open", lt is not None)
        s(self, "choices", tuple(choices))
        s(self, "unit", unit)
        s(self, "doc", doc)
        s(self, "static", static or kind in ("bool", "int", "str"))
        s(self, "tunable", tunable)
        s(self, "param", param)
        if tunable and not (self.lo == 0 and self.lo_open) or tunable and self.static:
            raise ValueError("Field: a tunable field is a traceable gain declared gt=0")

    def __setattr__(self, name, value):
        raise AttributeError("Field is immutable")

    def __repr__(self):
        return f"Field({self.kind!r}, {self.default!r}, bounds={self.bounds_text()!r})"

    @property
    def positive(self) -> bool:
        """Declared > 0."""
        return self.lo == 0 and self.lo_open and self.hi is None

    @property
    def nonneg(self) -> bool:
        """Declared >= 0."""
        return self.lo == 0 and not self.lo_open and self.hi is None

    def paths(self, key: str) -> tuple[str, ...]:
        """The params-pytree paths this field fills."""
        if self.param is None or self.static:
            return ()
        if self.param == "":
            return (key,)
        return (self.param,) if isinstance(self.param, str) else tuple(self.param)

    def bounds_text(self) -> str:
        """"> 0", ">= -1", "in [0, 4294967296)" or "" (no bounds)."""
        lo, hi = self.lo, self.hi
        if lo is not None and hi is not None:
            return f"in {'(' if self.lo_open else '['}{_num(lo)}, {_num(hi)}{')' if self.hi_open else ']'}"
        if lo is not None:
            return f"{'>' if self.lo_open else '>='} {_num(lo)}"
        if hi is not None:
            return f"{'<' if self.hi_open else '<='} {_num(hi)}"
        return ""

    def admits(self, x: float) -> bool:
        """Whether the number x lies within the bounds (NaN never does)."""
        if math.isnan(x):
            return False
        if self.lo is not None and not (x > self.lo if self.lo_open else x >= self.lo):
            return False
        return self.hi is None or (x < self.hi if self.hi_open else x <= self.hi)


class BuildContext(NamedTuple):
    """What a kind's factory and params assembly get besides their own section."""

    n: int  # joints
    dtype: Any
    dt: float  # control period (s)
    substeps: int
    sample_every: int
    model: Any  # RigidBodyModel of the plant (nominal dynamics); None while the plant is built
    nominal: Any  # nominal model params; None while the plant's params are built
    regressor: Any  # the plant's linear parametrisation (theta(nominal), Y(q, qd, v, a)) or None
    disturbance: Any  # DisturbanceParams (for the plant's params) or None
    cfg: dict  # the whole validated config: read static values only (traced ones come in ``v``)
    initial_state: Any = None  # the arm's (q0, qd0), an array (2, n) (traced when drawn); None until the plant's params


_PY_TYPES = {"float": float, "int": int, "bool": bool, "str": str}


def in_config_class(key: str, f: Field) -> bool:
    """Whether a static field is an attribute of its component's config dataclass: every static
    scalar field but ``kind`` (the registry's) and those the section's ``finish`` fills (AUTO)."""
    return f.static and key != "kind" and f.kind in _PY_TYPES and f.default is not None and not (
        isinstance(f.default, str) and f.default == AUTO)


def config_class(fields: dict[str, Field]):
    """Class decorator: a component's frozen config dataclass whose static fields come from its
    section's ``fields`` (its FIELDS), so each is declared once, as a :class:`Field`.

    The class body declares only what is not a field of the section (the loop's rates ``dt``,
    ``sample_every``, ``substeps``, ``n`` and values derived from fields, e.g. a table size); a
    name that is also one of ``fields`` raises TypeError (declared twice), and so does a default
    on an attribute named like a :class:`BuildContext` entry (the loop's rates are the ``[run]``
    fields, declared once there: the context or the caller gives them).  Every static scalar
    field of ``fields`` but ``kind`` and AUTO ones is added as a keyword-only attribute with the
    Field's default; construction checks its choices and bounds (ValueError, one line), then
    runs the class's own ``__post_init__`` if any.  ``Cls.from_section(sec, ctx, **given)``
    builds it from a validated section: each added attribute from ``sec``, each attribute of the
    class body named like a :class:`BuildContext` entry (``dt``, ``n``, ...) from ``ctx``,
    ``given`` for the rest (derived values).  :func:`config_fields` lists the added ones.
    """
    def wrap(cls):
        own = dict(cls.__dict__.get("__annotations__", {}))
        twice = sorted(k for k in own if k in fields)
        if twice:
            raise TypeError(f"{cls.__name__}: {', '.join(twice)} declared twice, in the class body and as a Field "
                            f"of its section: declare it once, as the Field")
        rates = sorted(k for k in own if k in BuildContext._fields and k in cls.__dict__)
        if rates:
            raise TypeError(f"{cls.__name__}: {', '.join(rates)} has a default of its own: a loop rate is declared "
                            f"once, as a [run] Field; declare it without a default (from_section takes it from the "
                            f"BuildContext, a hand-built config states it)")
        keys = tuple(k for k, f in fields.items() if in_config_class(k, f))
        for key in keys:
            own[key] = _PY_TYPES[fields[key].kind]
            setattr(cls, key, dataclasses.field(default=fields[key].default, kw_only=True,
                                                metadata={"field": fields[key]}))
        cls.__annotations__ = own
        post = cls.__dict__.get("__post_init__")

        def __post_init__(self):
            for key in keys:
                f, v = fields[key], getattr(self, key)
                if f.choices and v not in f.choices:
                    raise ValueError(f"{cls.__name__}.{key} must be one of {', '.join(f.choices)}, got {v!r}")
                if f.kind in ("int", "float") and not f.admits(v):
                    raise ValueError(f"{cls.__name__}.{key} must be {f.bounds_text()}, got {v!r}")
            if post is not None:
                post(self)

        def from_section(c, sec: dict, ctx=None, **given):
            """The config of a validated section: its fields from ``sec``, the rates from ``ctx``
            (a :class:`BuildContext`), derived values as keywords."""
            kw = {k: sec[k] for k in keys if k not in given}
            if ctx is not None:
                kw.update({a: getattr(ctx, a) for a in own if a not in keys and a not in given and a in ctx._fields})
            return c(**kw, **given)

        cls.__post_init__ = __post_init__
        cls.from_section = classmethod(from_section)
        return dataclasses.dataclass(frozen=True)(cls)

    return wrap


def config_fields(cls) -> dict[str, Field]:
    """The attributes of a :func:`config_class` class that are fields of its section."""
    return {a.name: a.metadata["field"] for a in dataclasses.fields(cls) if "field" in a.metadata}


class Kind(NamedTuple):
    """One section's declaration (an actuator chain, an observer, a reference, a disturbance).

    ``params_type`` is the params NamedTuple filled from the fields' ``param`` paths plus
    ``derive(v, ctx) -> {path: value}`` (values not taken from one field: the nominal model,
    grids computed from spans, ...); ``v`` holds every traceable field of the section as an
    array.  ``make(sec, ctx)`` builds the component from the validated section (static values
    only).  ``finish(sec)`` runs after the section's fields are checked: cross-field checks and
    AUTO defaults (raise :class:`diffctrl.errors.ConfigError`).  ``config``: the component's
    :func:`config_class` class, if it has one (what ``make`` builds from the section).
    """

    fields: dict
    params_type: Any = None
    derive: Callable | None = None
    make: Callable | None = None
    finish: Callable | None = None
    config: type | None = None


class PlantKind(NamedTuple):
    """A plant: ``make(sec, ctx) -> (component, model)`` (static);
    ``params(v, ctx) -> (plant_params, nominal_model_params)`` (traceable: only jnp operations on
    ``v``, because sweeps and the tuner call it with traced values); ``ctx.disturbance`` is the
    external disturbance's params.  ``regressor``: (theta(nominal) -> (p,), Y(q, qd, v, a) ->
    (n, p)) when the arm is linear in parameters (adaptive controllers), else None.  ``config``
    as for :class:`Kind`."""

    fields: dict
    n_joints: Callable[[dict], int]
    make: Callable
    params: Callable
    finish: Callable | None = None
    regressor: tuple | None = None
    config: type | None = None


class ControllerKind(NamedTuple):
    """A controller: ``make(sec, ctx) -> component``; params as for :class:`Kind`; ``bound``: the
    name of the field that is the barrier bound the controller enforces (k_a), or None;
    ``config`` as for :class:`Kind`."""

    fields: dict
    make: Callable
    params_type: Any = None
    derive: Callable | None = None
    finish: Callable | None = None
    bound: str | None = None
    config: type | None = None


def assemble(params_type, values: dict):
    """Build the NamedTuple ``params_type`` from ``{"a.b": value}`` (dotted attribute paths);
    nested NamedTuples are built from the annotations of their parents."""
    groups: dict[str, Any] = {}
    for path, v in values.items():
        head, _, rest = path.partition(".")
        if head not in params_type._fields:
            raise ValueError(f"{params_type.__name__} has no field {head!r} (path {path!r})")
        if rest:
            groups.setdefault(head, {})[rest] = v
        else:
            groups[head] = v
    hints = typing.get_type_hints(params_type)
    for head, v in list(groups.items()):
        if isinstance(v, dict):
            groups[head] = assemble(hints[head], v)
    missing = [f for f in params_type._fields if f not in groups]
    if missing:
        raise ValueError(f"{params_type.__name__}: nothing fills {', '.join(missing)}")
    return params_type(**groups)
