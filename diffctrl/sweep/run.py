"""The sweep driver: chunks over the device mesh, the store and the summary (it draws nothing:
``diffctrl sweep`` draws the figures from the result, :func:`diffctrl.jobs.sweep.figures`, passed
as ``figures=`` so that they are drawn while the folder is held)."""
from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import core, metrics as metrics_lib
from diffctrl.errors import RunFolderError
from diffctrl.sweep import summary as stats
from diffctrl.sweep.rollouts import chunk_fn, device_mesh, trajectory_fn
from diffctrl.sweep.spec import Sweep
from diffctrl.sweep.store import Store


class SweepResult(NamedTuple):
    rollouts: dict  # "index", "devices", "param/<field>", "metric/<name>" -> (n, ...) arrays
    summary: dict
    trajectories: dict  # "index", "traj/<field>" -> (k, T, ...) arrays of the worst cases
    timing: dict  # this session: devices, rollouts run, compile_s, run_s, rollouts_per_s


def spans(done: np.ndarray) -> list[tuple[int, int]]:
    """The [lo, hi) runs of rollouts not yet done."""
    edges = np.flatnonzero(np.diff(np.concatenate([[1], done.astype(np.int8), [1]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def sweep(sw: Sweep, out=None, *, resume: bool = False, fresh: bool = False, devices=None,
          progress: bool = True,
          on_chunk: Callable[[int, int], bool | None] | None = None,
          figures: Callable[[SweepResult, Path], object] | None = None) -> SweepResult | None:
    """Run (or, with ``resume``, finish) the sweep; results in memory and, with ``out``, on disk.

    Without ``out`` the rows are collected in memory (nothing to resume from).  ``devices``: see
    :func:`~diffctrl.sweep.rollouts.device_mesh`.  ``fresh`` replaces another run held in ``out``.
    ``on_chunk(done, n)`` is called after every chunk (``done`` rollouts of ``n`` stored); if it
    returns False the sweep stops there (the folder keeps what is done; resume to finish) and
    None is returned.  Returns None on processes other than 0 of a multi-process run.
    ``figures(result, folder)`` (with ``out``, on process 0) is called with the finished result while
    the folder is still held, to draw into it (``diffctrl sweep`` passes :func:`diffctrl.jobs.sweep.figures`).
    """
    store = Store(out, sw) if out is not None else None
    try:
        res = _sweep(sw, store, resume, fresh, devices, progress, on_chunk)
        if figures is not None and res is not None and store is not None:
            figures(res, store.out)
        return res
    finally:
        if store is not None:
            store.close()


def _sweep(sw, store, resume, fresh, devices, progress, on_chunk):
    from tqdm import tqdm

    n = sw.options["n"]
    mesh = device_mesh(devices)
    lead = jax.process_index() == 0
    done, refusal = np.zeros(n, bool), None
    if store and lead:
        try:
            done = store.open(resume, fresh)
        except RunFolderError as exc:
            refusal = exc
    if store and jax.process_count() > 1:  # every process learns what to run (or to stop)
        from jax.experimental import multihost_utils
        mask = np.full(n, -1, np.int8) if refusal else done.astype(np.int8)
        mask = np.asarray(multihost_utils.broadcast_one_to_all(mask))
        if mask[0] < 0 and refusal is None:
            refusal = RunFolderError(f"process 0 refused the output folder {store.out}")
        done = mask > 0
    if refusal is not None:
        raise refusal
    memory: list[dict] = []
    todo = spans(done)
    n_todo = sum(b - a for a, b in todo)
    timing = {"devices": int(mesh.size), "platform": mesh.devices.flat[0].platform,
              "processes": jax.process_count(), "rollouts": n_todo}
    if n_todo:
        width = sw.options["batch"] * mesh.size
        t0 = time.perf_counter()
        compiled, sharded = chunk_fn(sw, mesh, width)
        timing["compile_s"] = time.perf_counter() - t0
        status = np.zeros(metrics_lib.N_STATUS, np.int64)
        bar = tqdm(total=n, initial=n - n_todo, unit="rollout", dynamic_ncols=True,
                   desc="sweep", smoothing=0.1,  # off under `diffctrl -q` (the diffctrl logger above INFO)
                   disable=not (progress and lead) or logging.getLogger("diffctrl").level > logging.INFO)
        t0 = time.perf_counter()
        count = n - n_todo
        chunks = [(lo, min(lo + width, b)) for a, b in todo for lo in range(a, b, width)]
        for lo, hi in chunks:
            idx = np.minimum(np.arange(lo, lo + width, dtype=np.int32), hi - 1)  # pad: repeat the last
            values, mets = compiled(jax.make_array_from_callback((width,), sharded, lambda s: idx[s]))
            rows = {"index": np.arange(lo, hi, dtype=np.int64),
                    "devices": np.full(hi - lo, mesh.size, np.int32)}
            rows.update({f"param/{k}": np.asarray(v)[:hi - lo] for k, v in values.items()})
            rows.update({f"metric/{k}": np.asarray(v)[:hi - lo] for k, v in mets.items()})
            if store and lead:
                store.write_chunk(lo, hi, rows)
            elif not store:
                memory.append(rows)
            status += np.bincount(rows["metric/status"], minlength=metrics_lib.N_STATUS)
            count += hi - lo
            bar.update(hi - lo)
            bar.set_postfix({metrics_lib.STATUS_NAMES[s]: int(c) for s, c in enumerate(status)}, refresh=False)
            if on_chunk is not None and on_chunk(count, n) is False:
                bar.close()
                return None
        bar.close()
        timing["run_s"] = time.perf_counter() - t0
        timing["rollouts_per_s"] = n_todo / timing["run_s"]
    if not lead:
        return None
    rollouts = store.merge() if store else {k: np.concatenate([r[k] for r in memory]) for k in memory[0]}
    summary = stats.summarize(sw, rollouts)
    traj = worst_trajectories(sw, rollouts, summary)
    if store:
        store.finish(summary, traj, timing)
    return SweepResult(rollouts, summary, traj, timing)


def param_labels(sw: Sweep, columns) -> tuple[dict, set]:
    """Axis labels of the drawn parameter columns (``plant.q0[1]`` -> "plant.q0, joint 1 (rad)",
    the unit from the field's declaration) and the columns of log-uniform draws."""
    from diffctrl import config as config_lib

    dists = {f.path: f.dist for f in sw.spec.fields}
    labels, log_cols = {}, set()
    for col in columns:
        base, _, idx = col.partition("[")
        field = config_lib.field_schema(sw.sim.config, base)
        unit = getattr(field, "unit", "") or ""
        name = f"{base}, joint {idx.rstrip(']')}" if idx else base
        labels[col] = f"{name} ({unit})" if unit else name
        if dists.get(base) == "log_uniform":
            log_cols.add(col)
    return labels, log_cols


def worst_trajectories(sw: Sweep, data: dict, summary: dict) -> dict:
    """Re-run the worst ``sweep.trajectories`` rollouts alone with the trajectory recorded.

    That is another program than the sweep's (see :func:`rerun`); how far its metrics are from
    the sweep's row is recorded as ``rerun_max_rel_diff`` of each worst case in the summary."""
    k = min(sw.options["trajectories"], len(summary["worst"]))
    if k == 0:
        return {}
    fn = trajectory_fn(sw)
    recs = []
    for case in summary["worst"][:k]:
        i = case["index"]
        _, res = jax.block_until_ready(fn(jnp.asarray(i, jnp.int32)))
        diff = 0.0
        for name in sw.metrics:
            a = np.asarray(res.metrics[name], np.float64)
            b = np.asarray(data[f"metric/{name}"][i], np.float64)
            both = np.isfinite(a) & np.isfinite(b)
            if np.any(np.isfinite(a) != np.isfinite(b)):
                diff = math.inf
            elif both.any():
                diff = max(diff, float(np.max(np.abs(a - b)[both] / np.maximum(np.abs(b[both]), 1e-12))))
        case["rerun_max_rel_diff"] = diff
        recs.append(res.trajectory)
    out = {"index": np.asarray([c["index"] for c in summary["worst"][:k]])}
    out.update({f"traj/{f}": np.stack([np.asarray(getattr(r, f)) for r in recs]) for f in core.StepRecord._fields})
    return out
