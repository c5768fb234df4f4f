"""The ``diffctrl`` command.  Each sub-command is a module in :mod:`diffctrl.jobs` exposing
``HELP`` (one line), ``add_arguments(parser)`` and ``main(args) -> int``.  Only the chosen job's
module is imported (``diffctrl --help`` reads the ``HELP`` lines from the jobs' sources,
:func:`diffctrl.jobs.literal.literal`), and a job module imports the library (jax) in ``main``:
``diffctrl --help``, ``--version`` and ``diffctrl JOB --help`` load no jax.

A user mistake (bad config, bad flag value, missing file, unusable output folder, damaged
checkpoint: the errors of :mod:`diffctrl.errors`; a missing optional dependency) prints one line
``error: ...`` and exits with status 2; it never shows a traceback.  SIGTERM ends a job like
Ctrl-C (temporary files removed).

Messages go through :mod:`logging` (logger ``diffctrl`` and its children, e.g.
``logging.getLogger(__name__)`` in a job): INFO and DEBUG to stdout, WARNING and above to
stderr as ``warning: ...`` / ``error: ...``, each once (the command's ``diffctrl`` logger does
not propagate to the root logger, which other libraries configure).  ``-v`` shows DEBUG, ``-q`` only warnings and
errors, ``-qq`` only errors.  A job that finishes ends with the end-to-end time (:mod:`diffctrl.walltime`: since the
process started, imports and compiles included), unless its stdout is data (a job sets
``args.stdout_is_data``: ``sweep --rerun``'s JSON).  This module imports no jax at import time: :func:`main` applies
diffctrl's default XLA flags (:mod:`diffctrl.xla_flags`) before anything imports jax.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import signal
import sys
import threading

from diffctrl import walltime  # noqa: I001  (first: the clock of the end-to-end time)
import diffctrl
from diffctrl import xla_flags
from diffctrl.errors import ConfigError, UserError
from diffctrl.jobs.literal import literal

JOBS = {
    "reproduce": "diffctrl.jobs.reproduce",
    "simulate": "diffctrl.jobs.simulate",
    "compare": "diffctrl.jobs.compare",
    "sweep": "diffctrl.jobs.sweep",
    "tune": "diffctrl.jobs.tune",
    "analyze": "diffctrl.jobs.analyze",
}
# optional dependencies (top-level module -> the extra that installs it)
EXTRAS = {"mujoco": "jaka", "mujoco_mjx": "jaka", "cma": "cmaes"}

log = logging.getLogger("diffctrl")


USER_ERRORS = (ConfigError, UserError)


def _terminate(signum, frame):
    raise KeyboardInterrupt


class LogHandler(logging.Handler):
    """INFO/DEBUG to stdout, WARNING+ to stderr with a ``level: `` prefix; the streams are looked
    up per record, so redirected or captured sys.stdout / sys.stderr are honoured."""

    def emit(self, record):
        try:
            msg = self.format(record)
            if record.levelno >= logging.WARNING:
                stream, msg = sys.stderr, f"{record.levelname.lower()}: {msg}"
            else:
                stream = sys.stdout
            stream.write(msg + "\n")
            stream.flush()
        except Exception:  # noqa: BLE001  (logging must never raise)
            self.handleError(record)


def setup_logging(verbosity: int = 0) -> logging.Logger:
    """Configure the ``diffctrl`` logger for the command line: verbosity 1 DEBUG, 0 INFO,
    -1 WARNING, -2 ERROR.  Idempotent (one handler however often it is called)."""
    level = {1: logging.DEBUG, 0: logging.INFO, -1: logging.WARNING}.get(
        max(-2, min(1, verbosity)), logging.ERROR)
    for h in [h for h in log.handlers if isinstance(h, LogHandler)]:
        log.removeHandler(h)
    log.addHandler(LogHandler())
    log.setLevel(level)
    # One line per message: a library that logs at import through the module-level logging.info
    # (mujoco_mjx does) configures the root logger (logging.basicConfig), which would print every
    # diffctrl record a second time ("INFO:diffctrl.jobs...:...") if they propagated to it.
    log.propagate = False
    return log


def _missing_extra(exc: ModuleNotFoundError) -> str | None:
    root = (exc.name or "").split(".")[0]
    if root in EXTRAS:
        return (f"this needs the optional dependency {root.replace('_', '-')}: "
                f"pip install 'diffctrl[{EXTRAS[root]}]'")
    return None


def main(argv=None) -> int:
    if "jax" not in sys.modules:  # as a command: before any job module imports jax
        xla_flags.apply_defaults()
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="diffctrl", description="Differentiable robot control and gain tuning.")
    parser.add_argument("--version", action="version", version=f"diffctrl {diffctrl.__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more messages (debug)")
    parser.add_argument("-q", "--quiet", action="count", default=0,
                        help="fewer messages: -q warnings and errors only, -qq errors only")
    parser.add_argument("--plugin", action="append", default=[], metavar="MODULE",
                        help="import a module (a name on sys.path or a .py file) that registers a controller "
                             "or plant kind of its own (docs/own-controller.md); repeatable")
    sub = parser.add_subparsers(dest="job", metavar="JOB")
    sub.required = True
    jobs = {}  # the jobs' parsers, their arguments not added yet (add_help=False: JOB --help needs them)
    for name, path in JOBS.items():
        if importlib.util.find_spec(path) is None:  # a job not (yet) in this checkout is not offered
            continue
        text = literal(path, "HELP")
        jobs[name] = sub.add_parser(name, help=text, description=text, add_help=False)
    job = parser.parse_known_args(argv)[0].job  # the job named (--help, --version, a bad job: exits here)
    mod = importlib.import_module(JOBS[job])  # this job's module alone
    jobs[job].add_argument("-h", "--help", action="help", help="show this help message and exit")
    mod.add_arguments(jobs[job])
    args = parser.parse_args(argv)
    setup_logging(args.verbose - args.quiet)

    from diffctrl import io

    io.set_command(["diffctrl", *argv])
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        if args.plugin:
            from diffctrl.config import kinds

            for spec in args.plugin:
                kinds.load_plugin(spec)
        rc = int(mod.main(args) or 0)
        if not getattr(args, "stdout_is_data", False):  # a job that printed data (sweep --rerun's JSON) sets it
            log.info("%s", walltime.end_to_end())  # the whole wait, not only the rollouts'
        return rc
    except USER_ERRORS as exc:
        log.error("%s", exc)
        return 2
    except ModuleNotFoundError as exc:
        msg = _missing_extra(exc)
        if msg is None:
            raise
        log.error("%s", msg)
        return 2
    except KeyboardInterrupt:
        log.error("interrupted")
        return 130
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
