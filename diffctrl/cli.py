"""The ``diffctrl`` command.  Each sub-command is a module in :mod:`diffctrl.jobs` exposing
``HELP`` (one line), ``add_arguments(parser)`` and ``main(args) -> int``.

A user mistake (bad config, bad flag value, missing file) prints one line ``error: ...`` and
exits with status 2; it never shows a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

import diffctrl  # noqa: F401  (applies the default XLA flags before jax is imported)

JOBS = {
    "reproduce": "diffctrl.jobs.reproduce",
    "simulate": "diffctrl.jobs.simulate",
    "compare": "diffctrl.jobs.compare",
    "sweep": "diffctrl.jobs.sweep",
    "tune": "diffctrl.jobs.tune",
}


class UserError(Exception):
    """A mistake in the user's input that is not a config field (exit 2, one line)."""


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="diffctrl", description="Differentiable robot control and gain tuning.")
    sub = parser.add_subparsers(dest="job", metavar="JOB")
    sub.required = True
    modules = {}
    for name, path in JOBS.items():
        try:
            mod = importlib.import_module(path)
        except ModuleNotFoundError as exc:  # a job not (yet) in this checkout is not offered
            if exc.name != path:
                raise
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        modules[name] = mod
    args = parser.parse_args(argv)

    from diffctrl.config import ConfigError

    try:
        return int(modules[args.job].main(args) or 0)
    except (ConfigError, UserError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
