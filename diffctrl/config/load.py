"""Reading configs: TOML files or the packaged ones, ``--set`` overrides, and the CLI's entry
(float64 switched on when a config asks for it)."""
from __future__ import annotations

import copy
import os
import importlib.resources
import tomllib
from pathlib import Path

import jax

from diffctrl.errors import ConfigError

DEFAULT_CONFIG = "two_link_paper.toml"


def packaged_config(name: str) -> Path:
    """Path of a config shipped inside the package (``diffctrl/configs/NAME``)."""
    return Path(str(importlib.resources.files("diffctrl.configs").joinpath(name)))


def packaged_configs() -> list[Path]:
    """Every config shipped in the package."""
    return sorted(Path(str(importlib.resources.files("diffctrl.configs"))).glob("*.toml"))


def default_config_text() -> str:
    return packaged_config(DEFAULT_CONFIG).read_text()


def resolve_config(path: str | Path) -> Path:
    """A config file: the path itself if it exists, else a packaged config named by it
    (``tune_two_link.toml``, ``tune_two_link`` or ``configs/tune_two_link.toml``)."""
    p = Path(path)
    try:
        if p.is_file():
            return p
    except OSError as exc:  # a name too long, a loop of links, ...
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    name = p.name if p.suffix == ".toml" else p.name + ".toml"
    if len(p.parts) == 1 or p.parent.name == "configs":
        packaged = packaged_config(name)
        if packaged.is_file():
            return packaged
    raise ConfigError(f"config file not found: {path}")


def parse_value(text: str):
    """A --set value: any TOML value (number, bool, list, quoted string); else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _split_override(item: str) -> tuple[str, str]:
    """``key=value`` at the first ``=`` outside quotes (a quoted key part may hold one)."""
    quote = None
    for i, ch in enumerate(item):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "=":
            return item[:i], item[i + 1:]
    raise ConfigError(f"--set expects key=value, got {item!r}")


def override_key(key: str, item: str) -> list[str]:
    """The parts of a --set key: split at dots, as TOML splits a dotted key, so a part in quotes
    is one key however many dots it holds (``tune.init."controller.k1"``: three parts)."""
    key = key.strip()
    if '"' not in key and "'" not in key:
        parts = key.split(".")
        if not all(parts):
            raise ConfigError(f"--set has an empty key part, got {item!r}")
        return parts
    try:
        node = tomllib.loads(f"{key} = 0")
    except tomllib.TOMLDecodeError:
        raise ConfigError(f"--set {key}: not a dotted key (each part bare, A-Z a-z 0-9 _ -, or quoted as a "
                          f"whole, e.g. tune.init.\"controller.k1\"), got {item!r}") from None
    parts = []
    while isinstance(node, dict):
        (k, node), = node.items()
        parts.append(k)
    if not all(parts):
        raise ConfigError(f"--set has an empty key part, got {item!r}")
    return parts


def apply_overrides(raw: dict, overrides: list[str] | None) -> dict:
    """Apply ``key.path=value`` overrides (values parsed as TOML) to a raw config dict.  The key
    is a TOML dotted key: quote a part that holds a dot (``--set 'sweep.vary."plant.delta".high=0.5'``)."""
    raw = copy.deepcopy(raw)
    if isinstance(overrides, str):
        raise ConfigError(f"overrides must be a list of 'section.key=value' strings, got the string {overrides!r}")
    for item in overrides or []:
        if not isinstance(item, str):
            raise ConfigError(f"an override must be a 'section.key=value' string, got {item!r}")
        key, text = _split_override(item)
        parts = override_key(key, item)
        node = raw
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {key.strip()}: {p} is not a table")
        node[parts[-1]] = parse_value(text.strip())
    return raw


def quoted_field_hint(table: str, section: str, value) -> str:
    """The error for a table whose keys are field names (``[tune.init]``, ``[sweep.vary]``) given
    a section as a table instead (``--set tune.init.controller.k1=70``: the field name split at
    its dot): what to write instead."""
    tail, rest = "", value
    while isinstance(rest, dict) and rest:
        k = next(iter(rest))
        tail, rest = tail + "." + k, rest[k]
    key, _, tail = tail[1:].partition(".")
    tail = "." + tail if tail else ""
    return (f"{table}.{section}.{key or '...'}: a field name in [{table}] is one key with a dot, quote it: "
            f"--set '{table}.\"{section}.{key or '...'}\"{tail}=...' (in a file: \"{section}.{key or '...'}\" "
            f"= ... under [{table}])")


def load_raw(path: str | Path | None = None, overrides: list[str] | None = None) -> dict:
    """Read a TOML config (the packaged paper case when ``path`` is None) and apply overrides."""
    if path is not None and not isinstance(path, (str, os.PathLike)):
        raise ConfigError(f"config path must be a file name (str or Path) or None (the paper case), got {path!r}")
    if path is None:
        text, where = default_config_text(), f"<default {DEFAULT_CONFIG}>"
    else:
        where = str(path)
        try:
            text = resolve_config(path).read_bytes().decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{where}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start}): "
                              "a TOML config must be UTF-8") from None
        except IsADirectoryError:
            raise ConfigError(f"{where}: is a folder, not a config file") from None
        except OSError as exc:
            raise ConfigError(f"cannot read config file {where}: {exc.strerror or exc}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: invalid TOML: {exc}") from None
    return apply_overrides(raw, overrides)


def load(path: str | Path | None = None, overrides: list[str] | None = None,
         extra_sections: tuple[str, ...] = ()):
    """Read, validate and build a config in one call (``diffctrl.load_config``).

    Parameters
    ----------
    path : str or Path, optional
        A TOML config; None: the packaged paper case (``two_link_paper.toml``).
    overrides : list of str, optional
        ``"section.key=value"`` items, values parsed as TOML (``"controller.k1=50"``,
        ``"run.dtype='float64'"``), applied before validation — the CLI's ``--set``.
    extra_sections : tuple of str
        Top-level sections a caller handles itself (``"tune"``, ``"sweep"``), passed through.

    Returns
    -------
    Sim
        ``loop`` (static), ``params`` (a LoopParams pytree), ``config`` (the validated dict,
        every default filled in) and ``seed``.  Units are SI (rad, s, N·m, kg, m).

    Raises
    ------
    ConfigError
        A one-line message naming the field and the value (unknown key, wrong type, infeasible
        barrier, ``run.dtype = "float64"`` without ``jax_enable_x64``, ...).
    """
    from diffctrl.config.build import build
    from diffctrl.config.validate import validate

    return build(validate(load_raw(path, overrides), extra_sections))


def load_raw_for_cli(path, overrides) -> dict:
    """Read a raw config for a CLI job, enabling float64 first if any of its time loops asks
    for it (``run.dtype``, or the tuner's ``tune.run.dtype``)."""
    raw = load_raw(path, overrides)
    tune = raw.get("tune")
    runs = [raw.get("run"), tune.get("run") if isinstance(tune, dict) else None]
    if any(isinstance(r, dict) and r.get("dtype") == "float64" for r in runs):
        jax.config.update("jax_enable_x64", True)
    return raw


def load_for_cli(path, overrides, extra_sections=()):
    """Load a config for a CLI job, enabling float64 first if the config asks for it."""
    from diffctrl.config.build import build
    from diffctrl.config.validate import validate

    return build(validate(load_raw_for_cli(path, overrides), extra_sections))
