"""One error type per kind of failure.  The CLI prints each as one line ``error: ...`` and exits
with status 2; none of them ever shows a traceback to the user.

* :class:`ConfigError` -- a config field or value is wrong (names the field and the value);
* :class:`UserError` -- another mistake in the user's input (a flag, a case name, a path);
* :class:`RunFolderError` -- an output folder cannot be used (a file, read-only, held by another
  run, holding another run or someone else's files);
* :class:`ResourceError` -- a run that cannot fit in memory (names the fields to change);
* :class:`CheckpointError` -- a stored result (checkpoint, chunk, manifest, cached run) is damaged
  or belongs to another config; the message names the file and says what to do.

:func:`one_line` is what such a line quotes of an exception behind it.
"""
from __future__ import annotations


class ConfigError(ValueError):
    """A user-facing configuration mistake (one line, names the field and value)."""


class UserError(Exception):
    """A mistake in the user's input that is not a config field (exit 2, one line)."""


class RunFolderError(UserError):
    """An output folder that cannot be (re)used for this run."""


class CheckpointError(RunFolderError):
    """A stored file of a run that is damaged or was written by a different config."""


class ResourceError(UserError):
    """A run that cannot fit in memory (one line naming the fields to change)."""


def one_line(exc) -> str:
    """An exception's message on one line (whitespace runs collapsed), at most 200 characters:
    what a one-line error quotes of the exception behind it."""
    return " ".join(str(exc).split())[:200]
