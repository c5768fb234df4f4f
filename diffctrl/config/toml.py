"""Writing a config back as TOML (e.g. the tuner's ``tuned.toml``)."""
from __future__ import annotations

import json


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(cfg: dict, header: str = "") -> str:
    """A config dict (sections of scalars/lists) as TOML text that :func:`~diffctrl.config.load` reads back."""
    lines = [f"# {line}" for line in header.splitlines()]
    for name, sec in cfg.items():
        lines += ["", f"[{name}]"]
        lines += [f"{key} = {_toml_value(v)}" for key, v in sec.items()]
    return "\n".join(lines).lstrip("\n") + "\n"
