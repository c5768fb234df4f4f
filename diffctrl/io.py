"""Everything that touches the disk: atomic writes, plain-data formats, provenance, figures, and
the one run-folder object that tune, sweep and compare all open before they compute.

* **Atomic writes.**  A file is written to a temporary ``.<name>.<random>.tmp`` in its own folder,
  flushed and fsynced, renamed over the target (``os.replace``) and the folder fsynced: a crash
  or a full disk leaves the old file or the new one, never half of one.  The file's mode honours
  the umask (mkstemp's 0600 does not survive).  An exception removes the temporary file; one
  left by a SIGKILL is removed when the folder is next opened by :class:`RunFolder`.
* **Plain data only.**  JSON, text and NPZ (read with ``allow_pickle=False``): results and
  checkpoints are data, never code.  A damaged or non-UTF-8 file gives a one-line
  :class:`~diffctrl.errors.CheckpointError` naming the file and what to do.
* **Provenance** (:func:`provenance`) in every results file: config, seed, package versions, the
  full command line (with every ``--set``) and the git commit when run from a checkout.
* **Run folders** (:class:`RunFolder`): created and checked writable before any compute, locked
  while a run is in them, refused when they hold another run or someone else's files.
"""
from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import hashlib
import io
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from diffctrl.errors import CheckpointError, RunFolderError, UserError, one_line
from diffctrl.provenance import command, git_info, provenance, set_command, versions  # noqa: F401 (re-exported)

TMP_SUFFIX = ".tmp"
LOCK_NAME = ".diffctrl.lock"
FORMAT = 1  # of the run record

# ----------------------------------------------------------------------------------------------
# Plain data.


def to_jsonable(x: Any):
    """Arrays -> lists / numbers; non-finite floats -> None (JSON null)."""
    jax = sys.modules.get("jax")  # no jax array exists before jax is imported (this module does not import it)
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)) or (jax is not None and isinstance(x, jax.Array)):
        a = np.asarray(x)
        if a.dtype == bool or np.issubdtype(a.dtype, np.integer) or a.dtype.kind in "US":
            return a.tolist()
        return _clean(a.astype(np.float64).tolist())
    if isinstance(x, float):
        return _clean(x)
    return x


def _clean(v):
    if isinstance(v, list):
        return [_clean(u) for u in v]
    return v if np.isfinite(v) else None


def metrics_report(m: dict) -> dict:
    """Metrics as plain Python, with the status as its name and ``nonfinite_metrics``: the names
    of the metrics holding a non-finite value (JSON null)."""
    from diffctrl import metrics as metrics_lib

    out = to_jsonable(m)
    out["status"] = metrics_lib.STATUS_NAMES[int(np.asarray(m["status"]))]
    out["nonfinite_metrics"] = sorted(k for k, v in out.items() if k != "first_nonfinite_t" and _has_none(v))
    return out


def _has_none(v) -> bool:
    return v is None or (isinstance(v, list) and any(_has_none(u) for u in v))


def fmt(v, spec: str = ".4g", missing: str = "—") -> str:
    """``format(v, spec)``, or ``missing`` for a non-finite value (None in a report)."""
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return missing
    return format(v, spec)


def divergence_note(rep: dict) -> str | None:
    """One line for a diverged rollout (status non-finite): from when and which metrics; else None."""
    if rep.get("status") != "non-finite":
        return None
    k, t = rep.get("first_nonfinite_step", -1), rep.get("first_nonfinite_t")
    when = f"from step {k} (t = {t:.6g} s)" if isinstance(k, int) and k >= 0 and t is not None else "in the metric sums"
    names = ", ".join(rep.get("nonfinite_metrics") or []) or "none"
    return f"diverged: the state went non-finite {when}; non-finite metrics: {names}"


def fingerprint(identity: Any) -> str:
    """SHA-256 of the canonical JSON of ``identity`` (what a stored result belongs to)."""
    return hashlib.sha256(json.dumps(to_jsonable(identity), sort_keys=True).encode()).hexdigest()


def first_difference(a, b, path: str = "") -> str | None:
    """The first differing leaf of two nested dicts, as ``"path: A there, B here"``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d:
                return d
        return None
    return None if a == b else f"{path}: {a!r} there, {b!r} here"


# ----------------------------------------------------------------------------------------------
# Atomic writes.


def _umask() -> int:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    old = os.umask(0o022)  # not thread-safe, only where /proc is missing
    os.umask(old)
    return old


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write(path, write: Callable) -> None:
    """Write ``path`` atomically with ``write(binary file)``; see the module doc."""
    path = Path(path)
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
    except OSError as exc:
        raise RunFolderError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise RunFolderError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise
    _fsync_dir(folder)


def write_bytes(path, data: bytes) -> None:
    atomic_write(path, lambda fh: fh.write(data))


def write_text(path, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path, obj) -> None:
    """JSON (NaN/inf as null), atomically."""
    write_bytes(path, json.dumps(to_jsonable(obj), indent=2, allow_nan=False).encode())


def write_npz(path, **arrays) -> None:
    """NPZ atomically; read it back with :func:`read_npz` (no pickle)."""
    atomic_write(path, lambda fh: np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()}))


def read_npz(path, remedy: str = "remove it") -> dict:
    """All arrays of an NPZ; a damaged file is a one-line CheckpointError naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise CheckpointError(f"{path} is missing: {remedy}") from None
    except Exception as exc:  # BadZipFile, zlib.error, EOFError, ValueError (pickled), OSError
        raise CheckpointError(f"{path} is damaged ({type(exc).__name__}: {one_line(exc)}): {remedy}") from None


def read_text(path, what: str = "file") -> str:
    """UTF-8 text; a missing or non-UTF-8 file is a one-line UserError naming it."""
    try:
        return Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{what} {path} is not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise UserError(f"cannot read {what} {path}: {exc.strerror or exc}") from None


def read_json(path, remedy: str = "remove it") -> Any:
    """A JSON file; damaged (truncated, not JSON, not UTF-8) is a one-line CheckpointError."""
    try:
        return json.loads(Path(path).read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise CheckpointError(f"{path} is missing: {remedy}") from None
    except (OSError, ValueError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise CheckpointError(f"{path} is damaged ({type(exc).__name__}: {one_line(exc)}): {remedy}") from None


def save_figure(fig, path, **savefig_kw) -> Path:
    """Render a matplotlib figure to bytes and write it atomically (the one way figures are
    saved); a pyplot figure is closed.  The format follows the suffix (default png)."""
    path = Path(path)
    savefig_kw.setdefault("format", path.suffix[1:] or "png")
    buf = io.BytesIO()
    fig.savefig(buf, **savefig_kw)
    if "matplotlib.pyplot" in sys.modules:
        sys.modules["matplotlib.pyplot"].close(fig)
    write_bytes(path, buf.getvalue())
    return path


# ----------------------------------------------------------------------------------------------
# Run folders.


def prepare_folder(path) -> Path:
    """Create ``path`` and check that files can be written there; one-line RunFolderError
    (an existing file, a path under a file, read-only, /proc, ...) before any compute."""
    if isinstance(path, str) and not path.strip():
        raise RunFolderError(f"output folder {path!r} is empty: name a folder (--out DIR)")
    path = Path(path)
    try:
        if path.exists() and not path.is_dir():
            raise RunFolderError(f"output folder {path} is an existing file, not a folder")
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".diffctrl-probe.", suffix=TMP_SUFFIX)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        if exc.errno in (errno.EEXIST, errno.ENOTDIR):
            parent = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
            where = f": {parent} is a file" if parent else ""
            raise RunFolderError(f"cannot create output folder {path}{where}") from None
        raise RunFolderError(f"cannot write to output folder {path}: {exc.strerror or exc}") from None
    return path


def clean_stale(folder: Path) -> list[Path]:
    """Remove temporary files of writes cut short by a kill (``.*.tmp``, in the folder and its
    sub-folders); returns what was removed."""
    gone = []
    for p in Path(folder).rglob(f".*{TMP_SUFFIX}"):
        if p.is_file():
            with contextlib.suppress(OSError):
                p.unlink()
                gone.append(p)
    return gone


class RunFolder:
    """The output folder of one run, opened with :meth:`open` and held (locked) until
    :meth:`close` (or the end of a ``with`` block, or of the process)."""

    def __init__(self, path: Path, lock_fd: int, record_path: Path | None, record: dict | None, resumed: bool):
        self.path, self._fd, self.record_path, self.record, self.resumed = path, lock_fd, record_path, record, resumed

    @classmethod
    def open(cls, path, identity: Any = None, *, job: str, record: str = "run.json", resume: bool = False,
             fresh: bool = False, extra: dict | None = None) -> "RunFolder":
        """Create / check / lock ``path`` for a ``job`` run whose results depend on ``identity``.

        * writable or a one-line RunFolderError, before any compute;
        * another process's run in it: refused (an fcntl lock on ``.diffctrl.lock``);
        * it holds a record (``record``) of this very run (same fingerprint of ``identity``):
          ``resume`` continues it (:attr:`resumed`), else refused;
        * a record of another run (another fingerprint or job): refused, a resume as a
          CheckpointError naming the first differing field; ``fresh`` deletes that run's files;
        * files but no record: refused (never someone else's files), ``fresh`` included;
        * ``identity=None``: a one-shot job (simulate) -- no record, nothing refused but the lock.
        """
        path = prepare_folder(path)
        fd = _lock(path)
        try:
            clean_stale(path)
            if identity is None:
                return cls(path, fd, None, None, False)
            rec_path = path / record
            ours = {"job": job, "format": FORMAT, "fingerprint": fingerprint(identity),
                    "identity": to_jsonable(identity)}
            resumed = False
            old = None
            if rec_path.exists():
                if fresh:
                    _wipe(path)
                else:
                    old = read_json(rec_path, remedy="use --fresh to start over, or another --out")
                    resumed = _check_record(path, rec_path, old, ours, job, resume)
            elif any(p.name != LOCK_NAME for p in path.iterdir()):
                raise RunFolderError(f"{path} has files but no {record}: not a {job} folder "
                                     f"(choose a new or empty one)")
            if not resumed:
                old = {**ours, "created": datetime.datetime.now().isoformat(timespec="seconds"), **(extra or {})}
                write_json(rec_path, old)
            return cls(path, fd, rec_path, old, resumed)
        except BaseException:
            os.close(fd)
            raise

    def update_record(self, **fields) -> None:
        """Merge ``fields`` into the run record and rewrite it atomically."""
        self.record = {**self.record, **fields}
        write_json(self.record_path, self.record)

    def read_checked(self, name: str, fp: str, what: str, remedy: str = "use --fresh to start over") -> dict:
        """The NPZ ``name`` of this folder, refused if its ``fingerprint`` entry is not ``fp``."""
        z = read_npz(self.path / name, remedy=remedy)
        if str(z.get("fingerprint")) != fp:
            raise CheckpointError(f"{self.path / name} was written by a different config{what}; "
                                  f"{remedy} or use another --out")
        return z

    def close(self) -> None:
        """Release the lock, removing ``.diffctrl.lock`` (one left by a kill is reused)."""
        if self._fd is not None:
            with contextlib.suppress(OSError):
                (self.path / LOCK_NAME).unlink()  # while still held: see _lock
            os.close(self._fd)  # releases the lock
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _lock(path: Path) -> int:
    """An fcntl lock on ``path/.diffctrl.lock``; a holder removes the file as it closes, so a lock
    won on a file removed meanwhile (another inode than the path's now) is taken again."""
    while True:
        try:
            fd = os.open(path / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
        except OSError as exc:
            raise RunFolderError(f"cannot write to output folder {path}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise RunFolderError(f"{path} is in use by another run (pid {other}): wait for it to finish "
                                 f"or choose another --out") from None
        with contextlib.suppress(FileNotFoundError):
            if os.stat(path / LOCK_NAME).st_ino == os.fstat(fd).st_ino:
                break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _wipe(path: Path) -> None:
    for p in path.iterdir():
        if p.name == LOCK_NAME:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def _check_record(path: Path, rec_path: Path, old, ours: dict, job: str, resume: bool) -> bool:
    """True: resume this run; otherwise a one-line refusal."""
    if not isinstance(old, dict) or "fingerprint" not in old:
        raise CheckpointError(f"{rec_path} is damaged (no fingerprint): use --fresh to start over, or another --out")
    if old.get("job", job) != job:
        raise RunFolderError(f"{path} holds a {old['job']} run, not a {job} run: choose another --out")
    if old["fingerprint"] != ours["fingerprint"]:
        diff = first_difference(old.get("identity"), ours["identity"])
        diff = f" ({diff.removeprefix('config.')})" if diff else ""
        if resume:
            raise CheckpointError(f"refusing to resume: {rec_path} was written by a different config{diff}; "
                                  f"use --fresh to start over, or another --out")
        raise RunFolderError(f"{path} holds a run of a different config{diff}: pass --fresh to replace it, "
                             f"or choose another --out")
    if not resume:
        raise RunFolderError(f"{path} already holds this {job} run: pass --resume to continue it, "
                             f"--fresh to start over, or choose another --out")
    return True
