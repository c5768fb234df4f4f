"""Reading configs: TOML files or the packaged ones, ``--set`` overrides, and the CLI's entry
(float64 switched on when a config asks for it)."""
from __future__ import annotations

import copy
import os
import importlib.resources
import logging
import tomllib
from pathlib import Path

import jax

from diffctrl.errors import ConfigError

DEFAULT_CONFIG = "two_link_paper.toml"
_log = logging.getLogger(__name__)
# Sections a config file may leave out: they are then the packaged paper case's (DEFAULT_CONFIG).
PAPER_SECTIONS = ("run", "plant", "disturbance", "noise", "actuator", "observer", "controller", "reference",
                  "task")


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


def with_paper_sections(raw: dict) -> dict:
    """``raw`` with every loop section it leaves out taken from the packaged paper case
    (``two_link_paper.toml``): a config file that has no ``[observer]`` runs the paper's observer
    (implicit, at the paper's gains), not the schema's defaults.  A section that is present is
    the file's alone (its missing keys take the schema's defaults)."""
    paper = tomllib.loads(default_config_text())
    return {**{k: copy.deepcopy(paper[k]) for k in PAPER_SECTIONS if k in paper and k not in raw}, **raw}


def _switch_kind(raw: dict, section: str, new) -> None:
    """``--set <section>.kind=NEW``: a fresh section of the new kind (the old kind's keys dropped,
    with a note); a barrier bound the task followed stays the task's constraint."""
    from diffctrl.config import kinds

    old_sec = raw.get(section)
    old_sec = old_sec if isinstance(old_sec, dict) else {}
    old = old_sec.get("kind", kinds.DEFAULT_KINDS[section])
    if new == old:
        return
    new_kind = (kinds.plant_kind if section == "plant" else kinds.controller_kind)(new)  # one line if unknown
    dropped = [f"{section}.{k}" for k in old_sec if k != "kind"]
    notes = [f"--set {section}.kind = {new!r} replaces {old!r}"]
    if dropped:
        notes.append(f"dropped {', '.join(dropped)}")
    if section == "controller":
        old_kind = kinds.controller_kind(old) if isinstance(old, str) else None
        bound = getattr(old_kind, "bound", None)
        task = raw.get("task") if isinstance(raw.get("task"), dict) else {}
        if bound is not None and new_kind.bound is None and not task.get("constraint") \
                and task.get("follow_k_a", True) is not False:
            value = old_sec.get(bound, old_kind.fields[bound].default)
            if isinstance(value, (int, float, list)) and not isinstance(value, bool):
                raw["task"] = {**{k: v for k, v in task.items() if k != "follow_k_a"}, "constraint": value}
                notes.append(f"task.constraint = {value} kept (it followed controller.{bound})")
    required = [f"{section}.{k}" for k, f in new_kind.fields.items() if f.default is None]
    if required:
        notes.append(f"{new!r} requires {', '.join(required)} (no defaults)")
    raw[section] = {"kind": new}
    _log.info("%s", "; ".join(notes))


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
    """Apply ``key.path=value`` overrides (values parsed as TOML) to a raw config dict.

    ``controller.kind=NEW`` / ``plant.kind=NEW`` switch the kind: the section starts afresh (the
    old kind's keys are dropped, with a logged note naming them and the new kind's required
    keys); they are applied before the other overrides, so ``--set controller.Kp=...`` works in
    any order.  Switching from a controller whose barrier bound the task followed (the BLF's k_a)
    to one without keeps that bound as ``task.constraint``.

    The key is a TOML dotted key: quote a part that holds a dot
    (``--set 'sweep.vary."plant.delta".high=0.5'``)."""
    raw = copy.deepcopy(raw)
    if isinstance(overrides, str):
        raise ConfigError(f"overrides must be a list of 'section.key=value' strings, got the string {overrides!r}")
    items = []
    for item in overrides or []:
        if not isinstance(item, str):
            raise ConfigError(f"an override must be a 'section.key=value' string, got {item!r}")
        key, text = _split_override(item)
        items.append((key, text, override_key(key, item)))
    is_switch = lambda parts: len(parts) == 2 and parts[1] == "kind" and parts[0] in ("controller", "plant")
    for key, text, parts in sorted(items, key=lambda it: not is_switch(it[2])):  # stable: kind switches first
        if is_switch(parts):
            _switch_kind(raw, parts[0], parse_value(text.strip()))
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
    """Read a TOML config (the packaged paper case when ``path`` is None), fill the loop sections
    it leaves out from the paper case (:func:`with_paper_sections`) and apply overrides."""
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
    return apply_overrides(with_paper_sections(raw), overrides)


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
