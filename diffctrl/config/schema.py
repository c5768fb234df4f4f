"""The schema language: checking one value against its :class:`~diffctrl.spec.Field`, and one
section against its fields (defaults filled, unknown keys refused).  Every failure is a
one-line :class:`~diffctrl.errors.ConfigError` naming the field and the value."""
from __future__ import annotations

import copy
import math

from diffctrl.errors import ConfigError
from diffctrl.spec import AUTO, Field

__all__ = ["Field", "check_value", "fmt", "validate_section"]


def fmt(v) -> str:
    return repr(v) if isinstance(v, str) else str(v)


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def check_value(path: str, f: Field, v, n: int | None):
    """The checked (and normalised) value of ``path``: floats as float, per-joint vecs as lists of
    n floats (a scalar broadcasts), matrices as lists of rows; bounds on every entry."""

    def bad(msg):
        raise ConfigError(f"{path} {msg}, got {fmt(v)}")

    if f.kind == "float":
        if not _is_num(v):
            bad("must be a number")
        v = float(v)
        if not math.isfinite(v):
            bad("must be finite")
    elif f.kind == "int":
        if not isinstance(v, int) or isinstance(v, bool):
            bad("must be an integer")
    elif f.kind == "bool":
        if not isinstance(v, bool):
            bad("must be true or false")
        return v
    elif f.kind == "str":
        if not isinstance(v, str):
            bad("must be a string")
        if f.choices and v not in f.choices:
            bad(f"must be one of {', '.join(f.choices)}")
        return v
    elif v == [] and f.default == []:
        return []  # an optional vec / matrix, unset
    elif f.kind == "vec":
        if _is_num(v):
            v = [float(v)] * (n or 1)
        if not (isinstance(v, list) and all(_is_num(x) for x in v)):
            bad(f"must be a number or a list of {n} numbers")
        if n is not None and len(v) != n:
            bad(f"must have {n} entries (one per joint)")
        v = [float(x) for x in v]
        if not all(math.isfinite(x) for x in v):
            bad("must be finite")
    else:  # matrix
        if not (isinstance(v, list) and all(isinstance(r, list) and all(_is_num(x) for x in r) for r in v)):
            bad("must be a list of lists of numbers")
        if n is not None and len(v) != n:
            bad(f"must have {n} rows (one per joint)")
        if len({len(r) for r in v}) > 1:
            bad("must have rows of equal length")
        v = [[float(x) for x in r] for r in v]
        if not all(math.isfinite(x) for r in v for x in r):
            bad("must be finite")
    entries = v if f.kind == "vec" else [x for r in v for x in r] if f.kind == "matrix" else [v]
    if not all(f.admits(x) for x in entries):
        bad(f"must be {f.bounds_text()}")
    return v


def validate_section(name: str, raw: dict, schema: dict[str, Field], n: int | None,
                     allow_sub: tuple = ()) -> dict:
    """Fill defaults, reject unknown keys, check types and bounds.  Keys with an AUTO default
    that the table does not set come back as None (the section's ``finish`` fills them)."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{name} must be a table, got {fmt(raw)}")
    out = {}
    for key in raw:
        if key not in schema and key not in allow_sub:
            raise ConfigError(f"unknown key {name}.{key} (known: {', '.join(sorted(schema))})")
    missing = [f"{name}.{key}" for key, f in schema.items() if key not in raw and f.default is None]
    if missing:
        kind = f" (for {name}.kind = {fmt(raw['kind'])})" if isinstance(raw.get("kind"), str) else ""
        raise ConfigError(f"missing required key{'s' if len(missing) > 1 else ''} {', '.join(missing)}{kind}")
    for key, f in schema.items():
        if key in raw:
            out[key] = check_value(f"{name}.{key}", f, raw[key], n)
        elif isinstance(f.default, str) and f.default == AUTO:
            out[key] = None
        else:
            out[key] = check_value(f"{name}.{key}", f, copy.deepcopy(f.default), n)
    for key in allow_sub:
        if key in raw:
            out[key] = raw[key]
    return out
