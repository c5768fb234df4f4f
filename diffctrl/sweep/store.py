"""The sweep's output folder (a :class:`diffctrl.io.RunFolder` whose record is ``sweep.json``):
chunk files appended atomically, validated when a resume starts, merged at the end."""
from __future__ import annotations

import datetime
import re
import logging
import shutil
from pathlib import Path

import numpy as np

from diffctrl import io
from diffctrl.errors import CheckpointError
from diffctrl.sweep.spec import Sweep, identity

CHUNK = re.compile(r"^(\d+)-(\d+)\.npz$")
MANIFEST = "sweep.json"


log = logging.getLogger(__name__)


def _warn(msg: str) -> None:
    log.warning("%s", msg)


class Store:
    """Manifest, chunks/A-B.npz while the sweep runs, rollouts.npz and the results at the end."""

    def __init__(self, out, sw: Sweep):
        self.out, self.sw = Path(out), sw
        self.chunks = self.out / "chunks"
        self.manifest = self.out / MANIFEST
        self.folder: io.RunFolder | None = None

    def open(self, resume: bool, fresh: bool = False) -> np.ndarray:
        """Open (check, lock) the folder; returns the (n,) bool mask of rollouts already stored.

        Every stored chunk is read now: a damaged one (truncated, not an NPZ, wrong rows) is
        removed with a warning and its rollouts are recomputed."""
        n = self.sw.options["n"]
        prov = io.provenance(self.sw.sim.config, self.sw.sim.seed)
        self.folder = io.RunFolder.open(self.out, identity(self.sw.sim.config),
                                        job="sweep", record=MANIFEST, resume=resume, fresh=fresh,
                                        extra={"n": n, **prov, "sessions": []})
        done = np.zeros(n, bool)
        merged = self.out / "rollouts.npz"
        if merged.exists():
            try:
                self._check(io.read_npz(merged), 0, n, merged)
                done[:] = True
                return done
            except CheckpointError as exc:
                _warn(f"{exc}; recomputing every rollout")
                merged.unlink()
        for lo, hi, path in self._files():
            try:
                self._check(io.read_npz(path), lo, hi, path)
            except CheckpointError as exc:
                _warn(f"{exc}; its rollouts {lo}..{hi - 1} are recomputed")
                path.unlink()
                continue
            if hi > n or done[lo:hi].any():
                raise CheckpointError(f"{path}: chunk {lo}-{hi} overlaps another or lies beyond sweep.n = {n} "
                                      f"(damaged checkpoint): use --fresh to start over")
            done[lo:hi] = True
        return done

    def _check(self, data: dict, lo: int, hi: int, where: Path) -> None:
        keys = {"index", "devices", "metric/status", *(f"metric/{m}" for m in self.sw.metrics)}
        missing = sorted(keys - set(data))
        if missing:
            raise CheckpointError(f"{where}: stored rows lack {missing[0]!r}")
        if not np.array_equal(data["index"], np.arange(lo, hi)) or any(len(v) != hi - lo for v in data.values()):
            raise CheckpointError(f"{where}: the stored rows are not exactly {lo}..{hi - 1}")

    def _files(self) -> list[tuple[int, int, Path]]:
        if not self.chunks.is_dir():
            return []
        return sorted((int(m[1]), int(m[2]), p) for p in self.chunks.iterdir() if (m := CHUNK.match(p.name)))

    def write_chunk(self, lo: int, hi: int, rows: dict):
        io.write_npz(self.chunks / f"{lo:010d}-{hi:010d}.npz", **rows)

    def merge(self) -> dict:
        path = self.out / "rollouts.npz"
        if path.exists():
            data = io.read_npz(path)
        else:
            parts = [io.read_npz(p, remedy="the sweep is recomputed by --resume") for _, _, p in self._files()]
            data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        n = self.sw.options["n"]
        if not np.array_equal(data["index"], np.arange(n)):
            raise CheckpointError(f"{self.out}: the stored rollouts are not exactly 0..{n - 1}")
        if not path.exists():
            io.write_npz(path, **data)
        shutil.rmtree(self.chunks, ignore_errors=True)
        return data

    def finish(self, summary: dict, traj: dict, timing: dict) -> None:
        io.write_json(self.out / "summary.json", summary)
        if traj:
            io.write_npz(self.out / "trajectories.npz", **traj)
        session = {"finished": datetime.datetime.now().isoformat(timespec="seconds"), "command": io.command(),
                   **timing}
        self.folder.update_record(sessions=[*self.folder.record.get("sessions", []), session])

    def close(self) -> None:
        if self.folder is not None:
            self.folder.close()


def stored_rollout(out, sw: Sweep, index: int) -> dict | None:
    """Row ``index`` ({"param/...", "metric/..."} -> value) of this sweep's results in ``out``
    (finished or still running); None if ``out`` holds no such row of this very sweep."""
    out = Path(out)
    try:
        if io.read_json(out / MANIFEST).get("fingerprint") != sw.fingerprint:
            return None
    except (CheckpointError, AttributeError):
        return None
    files = [out / "rollouts.npz"] if (out / "rollouts.npz").exists() else []
    if (out / "chunks").is_dir():
        files += [p for p in (out / "chunks").iterdir()
                  if (m := CHUNK.match(p.name)) and int(m[1]) <= index < int(m[2])]
    for f in files:
        data = io.read_npz(f)
        hit = np.flatnonzero(data["index"] == index)
        if hit.size:
            return {k: v[hit[0]] for k, v in data.items() if k != "index"}
    return None


def rerun_report(sw: Sweep, index: int, out, devices: int | None = None) -> dict:
    """Rollout ``index`` alone (:func:`~diffctrl.sweep.rollouts.rerun`), compared with the stored
    row when ``out`` holds this sweep (then also saved there as rerun_I.json / rerun_I.npz with
    the trajectory).  It runs on as many devices as the stored row did, unless ``devices`` says
    otherwise."""
    import jax

    from diffctrl.errors import UserError
    from diffctrl.sweep.rollouts import rerun

    out = Path(out)
    stored = stored_rollout(out, sw, index)
    if devices is None:
        devices = int(stored["devices"]) if stored is not None else 1
        if devices > jax.local_device_count():
            raise UserError(f"rollout {index} ran on {devices} devices and is reproduced bit for bit on as many; "
                            f"this process has {jax.local_device_count()} (on CPU set XLA_FLAGS="
                            f"--xla_force_host_platform_device_count={devices}, or pass --devices 1)")
    r = rerun(sw, index, devices=devices, trajectory=True)
    report = {"index": index, "devices": devices, "params": io.to_jsonable(r.values),
              "metrics": io.metrics_report(r.metrics),
              "trajectory_run_metrics": io.metrics_report(r.trajectory_metrics)}
    if stored is not None:
        report["stored_max_abs_diff"] = max(_max_abs_diff(r.metrics[k[7:]], v)
                                            for k, v in stored.items() if k.startswith("metric/"))
        io.write_json(out / f"rerun_{index}.json", {**report, **io.provenance(sw.sim.config, sw.sim.seed)})
        io.write_npz(out / f"rerun_{index}.npz", **{f"traj/{f}": getattr(r.trajectory, f) for f in r.trajectory._fields})
    return report


def _max_abs_diff(a, b) -> float:
    """max |a - b|, where equal values (also NaN/NaN, inf/inf) count as 0."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    return float(np.max(np.where(same, 0.0, np.abs(a - b))))
