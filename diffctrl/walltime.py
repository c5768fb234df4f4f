"""The wait a user sees: seconds since this process started (interpreter start, imports,
compiles, runs, files and figures), for the end-to-end times the jobs print.

On Linux the start is the kernel's record of the process (``/proc/self/stat``, field 22, in
clock ticks since boot, against ``/proc/uptime``); elsewhere it is the moment this module was
first imported (the ``diffctrl`` command imports it first thing), which misses only the
interpreter's own start-up.  Imports nothing from diffctrl and no jax.
"""
from __future__ import annotations

import os
import time

_IMPORTED = time.time()


def _proc_start() -> float | None:
    """The process's start as a time.time() value, from /proc; None where there is no /proc."""
    try:
        with open("/proc/self/stat") as f:
            stat = f.read()
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        ticks = int(stat[stat.rindex(")") + 2:].split()[19])  # field 22 (starttime), after "pid (comm)"
        age = uptime - ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None
    return time.time() - age if 0 <= age < 1e7 else None


START = _proc_start() or _IMPORTED  # time.time() at the process's start


def since_start() -> float:
    """Seconds since the process started (see the module doc)."""
    return time.time() - START


def end_to_end(seconds: float | None = None) -> str:
    """The line a job ends with: the whole wait, labelled as such."""
    s = since_start() if seconds is None else seconds
    return f"end to end: {s:.1f} s since the process started (imports, compiles, runs, files and figures)"
