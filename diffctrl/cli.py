"""The ``diffctrl`` command.  Each sub-command is a module in :mod:`diffctrl.jobs` exposing
``HELP`` (one line), ``add_arguments(parser)`` and ``main(args) -> int``.

A user mistake (bad config, bad flag value, missing file, unusable output folder, damaged
checkpoint: the errors of :mod:`diffctrl.errors`) prints one line ``error: ...`` and exits with
status 2; it never shows a traceback.  SIGTERM ends a job like Ctrl-C (temporary files removed).
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

import diffctrl  # noqa: F401  (applies the default XLA flags before jax is imported)
from diffctrl.errors import ConfigError, UserError

JOBS = {
    "reproduce": "diffctrl.jobs.reproduce",
    "simulate": "diffctrl.jobs.simulate",
    "compare": "diffctrl.jobs.compare",
    "sweep": "diffctrl.jobs.sweep",
    "tune": "diffctrl.jobs.tune",
}


USER_ERRORS = (ConfigError, UserError)


def _terminate(signum, frame):
    raise KeyboardInterrupt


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

    from diffctrl import io

    io.set_command(["diffctrl", *argv])
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        return int(modules[args.job].main(args) or 0)
    except USER_ERRORS as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
