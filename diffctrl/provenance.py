"""Provenance of every results file: config, seed, package versions, the full command line
(with every ``--set``) and the git commit when diffctrl runs from a checkout."""
from __future__ import annotations

import functools
import importlib.metadata
import platform
import shlex
import subprocess
import sys
from pathlib import Path

PACKAGES = ("diffctrl", "jax", "jaxlib", "numpy", "optax", "matplotlib", "mujoco", "mujoco-mjx")

_COMMAND: list[str] | None = None


def set_command(argv: list[str]) -> None:
    """Record the command line of this process (the CLI calls it with its full argv)."""
    global _COMMAND
    _COMMAND = [str(a) for a in argv]


def command() -> list[str]:
    """The command line that started this run (the CLI's, else ``sys.argv``)."""
    return list(_COMMAND) if _COMMAND is not None else [sys.executable, *sys.argv]


def versions() -> dict:
    """Python, package versions and the JAX backend."""
    import jax  # here, not at import: the CLI's --help and the run-folder code import no jax

    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out["backend"] = jax.default_backend()
    out["devices"] = [str(d) for d in jax.devices()]
    return out


@functools.lru_cache(maxsize=1)
def git_info() -> dict | None:
    """{"commit", "dirty"} of the checkout diffctrl runs from; None when not run from one."""
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None
    try:
        run = lambda *a: subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True,
                                        timeout=10, check=True).stdout.strip()
        return {"commit": run("rev-parse", "HEAD"),
                "dirty": bool(run("status", "--porcelain", "--untracked-files=no"))}
    except (OSError, subprocess.SubprocessError):
        return None


def provenance(config: dict, seed: int, **extra) -> dict:
    """What every results file carries: config, seed, versions, command line, git commit."""
    argv = command()
    return {"config": config, "seed": seed, "versions": versions(), "command": shlex.join(argv),
            "argv": argv, "git": git_info(), **extra}
