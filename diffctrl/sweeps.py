"""Monte-Carlo sweeps of the closed loop: chunked, resumable, sharded over devices.

A sweep is a config (the scenario every rollout starts from) plus a ``[sweep]`` section::

    [sweep]
    n = 100000                  # rollouts
    batch = 64                  # rollouts per device per compiled call (one checkpoint chunk
                                #   is batch x devices rollouts)
    metrics = ["mae_steady_deg", "tau_peak"]   # kept per rollout (+ status, sat_frac always)
    rank_by = "mae_steady_deg"  # worst = largest value over the joints
    levels = [0.1, 1.0]         # count rollouts whose rank_by exceeds each level
    worst = 10                  # worst cases listed in summary.json
    trajectories = 3            # of those, re-run alone with their full trajectory
    [sweep.vary]                # distributions over config fields, see diffctrl.scenarios
    "plant.delta" = { dist = "uniform", low = 0.0, high = 0.4 }

The seed and the horizon are the config's ``run.seed`` and ``run.horizon``.

**Reproducible by index.**  With ``(k_scenario, k_noise) = split(PRNGKey(seed))``, rollout i
runs the scenario ``sample(k_scenario, i)`` (``fold_in(k_scenario, i)`` inside, see
:mod:`diffctrl.scenarios`) with the noise key ``fold_in(k_noise, i)``.  It depends on the
config, the seed and i only -- not on n, the device count or on what ran before -- so
:func:`rerun` recomputes any rollout alone.

**Same numbers, bit for bit.**  In float32 the sliding-mode loop amplifies rounding: one
rollout compiled into another program (another batch width, which XLA vectorises differently,
or the SPMD-partitioned program of a multi-device mesh) ends with metrics that differ by
1e-4..1e-3 relative (median over rollouts; tens of % for chaotic ones; float64: ~1e-9).  So the programs
are pinned: every call is ``vmap`` over exactly ``sweep.batch`` lanes per device (the last
chunk is padded), and each row records the mesh size it ran on (``devices``).  Lanes are
independent, so a row does not depend on its lane, its neighbours, chunking or resuming, and
:func:`rerun` reproduces it exactly by running that program with every lane set to its index.
``sweep.batch`` is part of the fingerprint; a trajectory-recording run is a different program.

**Execution.**  Indices are processed in chunks of ``batch x devices``; a chunk is one call of
the compiled ``vmap(rollout)`` whose batch axis is sharded over a 1-D device mesh (``Mesh`` +
``NamedSharding``, axis ``"batch"``).  Only the per-rollout metrics leave the devices, so
memory does not grow with n or the horizon.  Each finished chunk is written as one NPZ,
atomically; a kill loses the chunk in flight and :func:`sweep` with ``resume=True`` carries on
after the last complete chunk, on any number of devices.  Several hosts: call
``jax.distributed.initialize`` first (``diffctrl sweep --distributed``); the mesh then spans
all processes' devices, process 0 decides where to resume and alone writes files.

Files in the output folder::

    sweep.json             manifest: config, fingerprint, provenance, one record per session
    chunks/A-B.npz         rollouts A..B-1 while the sweep runs (merged and removed at the end)
    rollouts.npz           index, devices, param/<field>, metric/<name>: one row per rollout
    summary.json           statistics, status counts, influence, worst cases
    trajectories.npz       the worst cases re-run alone, full trajectories
    *.png                  histograms, CDFs, MAE against the most influential parameters
"""
from __future__ import annotations

import copy
import datetime
import hashlib
import json
import math
import re
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from diffctrl import config as config_lib, core, metrics as metrics_lib, scenarios
from diffctrl.config import ConfigError, Field
from diffctrl.jobs import common

SWEEP = {
    "n": Field("int", None, positive=True, doc="number of rollouts"),
    "batch": Field("int", 64, positive=True, doc="rollouts per device per compiled call"),
    "rank_by": Field("str", "mae_steady_deg", doc="metric ranking the worst cases (max over joints)"),
    "levels": Field("vec", [], nonneg=True, doc="count rollouts whose rank_by exceeds each level"),
    "worst": Field("int", 10, nonneg=True, doc="worst cases listed in summary.json"),
    "trajectories": Field("int", 3, nonneg=True, doc="worst cases re-run with the trajectory"),
}
DEFAULT_METRICS = ("mae_deg", "mae_steady_deg", "rmse_steady_deg", "constraint_ratio", "tau_peak",
                   "effort", "chatter")
ALWAYS_KEPT = ("status", "sat_frac")
# [sweep] keys that only shape how the job runs or is summarised, not the per-rollout numbers:
# left out of the fingerprint, so a resumed sweep may change them.
RUNTIME_KEYS = ("rank_by", "levels", "worst", "trajectories")
QUANTILES = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)
SATURATION_LEVELS = (0.0, 0.01, 0.1)
FORMAT = 1


class CheckpointError(ConfigError):
    """An output folder that cannot be (re)used for this sweep (one line, exit 2 in the CLI)."""


class Sweep(NamedTuple):
    """A validated sweep: the loop (static), the scenario spec and the options."""

    sim: config_lib.Sim  # loop built for the widest scenario; config includes [sweep]
    spec: scenarios.Spec
    metrics: tuple[str, ...]  # kept per rollout
    constraint_follows_k_a: bool  # task.constraint defaults to the drawn k_a
    fingerprint: str  # sha256 of everything the per-rollout numbers depend on

    @property
    def options(self) -> dict:
        return self.sim.config["sweep"]


class SweepResult(NamedTuple):
    rollouts: dict  # "index", "devices", "param/<field>", "metric/<name>" -> (n, ...) arrays
    summary: dict
    trajectories: dict  # "index", "traj/<field>" -> (k, T, ...) arrays of the worst cases
    timing: dict  # this session: devices, rollouts run, compile_s, run_s, rollouts_per_s


# ----------------------------------------------------------------------------------------------
# Loading.


def load(path=None, overrides: list[str] | None = None) -> Sweep:
    """Read a sweep config (TOML with a [sweep] section) and validate it."""
    return from_raw(config_lib.load_raw(path, overrides))


def from_raw(raw: dict) -> Sweep:
    """Validate a raw config dict with a [sweep] section (one-line ConfigError on mistakes)."""
    if "sweep" not in raw:
        raise ConfigError("missing section [sweep] (a sweep needs at least sweep.n)")
    cfg = config_lib.validate(raw, extra_sections=("sweep",))
    sec = config_lib.validate_section("sweep", raw["sweep"], SWEEP, None, allow_sub=("vary", "metrics"))
    spec = scenarios.parse(cfg, sec.get("vary", {}), where="sweep.vary")
    if spec.grid_size > 1 and sec["n"] % spec.grid_size:
        raise ConfigError(f"sweep.n = {sec['n']} must be a multiple of the grid size {spec.grid_size} "
                          f"(every grid point the same number of times)")
    n_joints = config_lib.plant_kind(cfg["plant"]["kind"]).n_joints(cfg["plant"])
    shapes = jax.eval_shape(lambda: metrics_lib.finalize(
        metrics_lib.init(n_joints, jnp.float32), n_steps=1, dt=1.0, steady_start=0.0,
        constraint=jnp.ones(n_joints)))
    names = sec.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(names, list) or not all(isinstance(m, str) for m in names):
        raise ConfigError(f"sweep.metrics must be a list of metric names, got {names!r}")
    for m in names:
        if m not in shapes:
            raise ConfigError(f"sweep.metrics: unknown metric {m!r} (known: {', '.join(shapes)})")
    kept = tuple(dict.fromkeys([*names, *ALWAYS_KEPT]))
    if sec["rank_by"] not in kept:
        raise ConfigError(f"sweep.rank_by = {sec['rank_by']!r} must be one of the kept metrics "
                          f"({', '.join(kept)})")
    cfg["sweep"] = {**sec, "vary": raw["sweep"].get("vary", {}), "metrics": list(kept)}
    follows = "controller.k_a" in spec.paths and not raw.get("task", {}).get("constraint")
    sim = config_lib.Sim(loop=config_lib.build_loop(scenarios.static_config(cfg, spec)),
                         params=config_lib.build_params(cfg), config=cfg, seed=cfg["run"]["seed"])
    return Sweep(sim, spec, kept, follows, fingerprint(cfg, follows))


def _results_config(cfg: dict) -> dict:
    out = copy.deepcopy(cfg)
    for key in RUNTIME_KEYS:
        out["sweep"].pop(key, None)
    return out


def fingerprint(cfg: dict, constraint_follows_k_a: bool) -> str:
    """sha256 of the validated config minus the runtime-only [sweep] keys."""
    text = json.dumps({"format": FORMAT, "config": _results_config(cfg),
                       "constraint_follows_k_a": constraint_follows_k_a}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _first_difference(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d:
                return d
        return None
    return None if a == b else f"{path}: {a!r} there, {b!r} here"


# ----------------------------------------------------------------------------------------------
# One rollout by index.


def _keys(seed: int):
    k_scenario, k_noise = jax.random.split(jax.random.PRNGKey(seed))
    return k_scenario, k_noise


def scenario_fn(sw: Sweep):
    """``scenario(index) -> (drawn values {field: array}, LoopParams)``: pure, traceable."""
    cfg = sw.sim.config
    extra = ("task.constraint",) if sw.constraint_follows_k_a else ()
    build = config_lib.param_builder(cfg, sw.spec.paths + extra)
    draw = scenarios.make_sampler(sw.spec, sw.sim.params.constraint.dtype)
    k_scenario, _ = _keys(sw.sim.seed)

    def scenario(index):
        values = draw(k_scenario, index)
        follow = {"task.constraint": values["controller.k_a"]} if extra else {}
        return values, build({**values, **follow})

    return scenario


def rollout_fn(sw: Sweep, *, trajectory: bool = False):
    """``one(index) -> (drawn values, RolloutResult)``: rollout ``index`` of the sweep, pure."""
    scenario = scenario_fn(sw)
    _, k_noise = _keys(sw.sim.seed)

    def one(index):
        values, params = scenario(index)
        return values, core.rollout(sw.sim.loop, params, jax.random.fold_in(k_noise, index),
                                    trajectory=trajectory)

    return one


class Rerun(NamedTuple):
    values: dict  # the drawn field values of the rollout
    metrics: dict  # its kept metrics, bit for bit those of the sweep
    trajectory: core.StepRecord | None  # with trajectory=True: the recorded run ...
    trajectory_metrics: dict | None  # ... and all its metrics (a different program, see rerun)


def rerun(sw: Sweep, index: int, *, devices: int = 1, trajectory: bool = False) -> Rerun:
    """Re-run rollout ``index`` alone.

    The metrics come from the sweep's own program (``sweep.batch`` lanes per device, every lane
    set to ``index``) on ``devices`` devices: pass the row's ``devices`` entry (the mesh size it
    was computed on) and they equal the sweep's row bit for bit.  With ``trajectory=True`` the
    rollout is also run once with its trajectory recorded; that is another XLA program, so in
    float32 its numbers agree only to rounding amplified by the loop (see the module doc).
    """
    n = sw.options["n"]
    if not (isinstance(index, (int, np.integer)) and not isinstance(index, bool) and 0 <= index < n):
        raise ConfigError(f"rollout index must be an integer in [0, {n}), got {index!r}")
    mesh = device_mesh(devices)
    width = sw.options["batch"] * mesh.size
    compiled, sharded = _chunk_fn(sw, mesh, width)
    values, mets = compiled(jax.device_put(np.full(width, index, np.int32), sharded))
    lane0 = lambda d: {k: np.asarray(v)[0] for k, v in d.items()}
    traj = traj_metrics = None
    if trajectory:
        _, res = jax.block_until_ready(trajectory_fn(sw)(jnp.asarray(index, jnp.int32)))
        traj, traj_metrics = res.trajectory, res.metrics
    return Rerun(lane0(values), lane0(mets), traj, traj_metrics)


def trajectory_fn(sw: Sweep):
    """jitted ``index -> (values, RolloutResult with trajectory)`` (sampled every run.save_every)."""
    return jax.jit(rollout_fn(sw, trajectory=True))


# ----------------------------------------------------------------------------------------------
# The sweep.


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh ("batch") over ``devices``: None = all (global) devices, an int = the first
    that many local devices (single process), or a sequence of devices."""
    if devices is None:
        devs = jax.devices()
    elif isinstance(devices, int):
        local = jax.local_devices()
        if jax.process_count() > 1:
            raise ConfigError("devices: a multi-process sweep always uses every device")
        if not 1 <= devices <= len(local):
            raise ConfigError(f"devices must be between 1 and {len(local)} (the local "
                              f"{local[0].platform} devices), got {devices}")
        devs = local[:devices]
    else:
        devs = list(devices)
    return Mesh(np.asarray(devs), ("batch",))


def _chunk_fn(sw: Sweep, mesh: Mesh, width: int):
    """Compiled vmap of the rollout over ``width`` indices, batch axis sharded over the mesh."""
    one = rollout_fn(sw)
    keep = sw.metrics

    def batch(indices):
        values, res = jax.vmap(one)(indices)
        return values, {k: res.metrics[k] for k in keep}

    sharded = NamedSharding(mesh, PartitionSpec("batch"))
    fn = jax.jit(batch, in_shardings=sharded, out_shardings=NamedSharding(mesh, PartitionSpec()))
    return fn.lower(jax.ShapeDtypeStruct((width,), jnp.int32, sharding=sharded)).compile(), sharded


def sweep(sw: Sweep, out=None, *, resume: bool = False, devices=None, progress: bool = True,
          plots: bool = True) -> SweepResult | None:
    """Run (or, with ``resume``, finish) the sweep; results in memory and, with ``out``, on disk.

    Without ``out`` the rows are collected in memory (nothing to resume from).  ``devices``: see
    :func:`device_mesh`.  Returns None on processes other than 0 of a multi-process run.
    """
    from tqdm import tqdm

    n = sw.options["n"]
    mesh = device_mesh(devices)
    lead = jax.process_index() == 0
    store = _Store(Path(out), sw) if out is not None else None
    start, refusal = 0, None
    if store and lead:
        try:
            start = store.open(resume)
        except CheckpointError as exc:
            start, refusal = -1, exc
    if store and jax.process_count() > 1:  # every process learns where to start (or to stop)
        from jax.experimental import multihost_utils
        start = int(multihost_utils.broadcast_one_to_all(np.int64(start)))
    if start < 0:
        raise refusal or CheckpointError(f"process 0 refused the output folder {out}")
    memory: list[dict] = []
    timing = {"devices": int(mesh.size), "platform": mesh.devices.flat[0].platform,
              "processes": jax.process_count(), "rollouts": n - start}
    if start < n:
        width = sw.options["batch"] * mesh.size
        t0 = time.perf_counter()
        compiled, sharded = _chunk_fn(sw, mesh, width)
        timing["compile_s"] = time.perf_counter() - t0
        status = np.zeros(3, np.int64)
        bar = tqdm(total=n, initial=start, unit="rollout", dynamic_ncols=True,
                   desc="sweep", disable=not (progress and lead), smoothing=0.1)
        t0 = time.perf_counter()
        for lo in range(start, n, width):
            hi = min(lo + width, n)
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
            status += np.bincount(rows["metric/status"], minlength=3)[:3]
            bar.update(hi - lo)
            bar.set_postfix({metrics_lib.STATUS_NAMES[s]: int(c) for s, c in enumerate(status)}, refresh=False)
        bar.close()
        timing["run_s"] = time.perf_counter() - t0
        timing["rollouts_per_s"] = (n - start) / timing["run_s"]
    if not lead:
        return None
    rollouts = store.merge() if store else {k: np.concatenate([r[k] for r in memory]) for k in memory[0]}
    summary = summarize(sw, rollouts)
    traj = worst_trajectories(sw, rollouts, summary)
    if store:
        store.finish(rollouts, summary, traj, timing, plots)
    return SweepResult(rollouts, summary, traj, timing)


# ----------------------------------------------------------------------------------------------
# Checkpoint store.

_CHUNK = re.compile(r"^(\d+)-(\d+)\.npz$")


class _Store:
    """The output folder: manifest, chunk files appended atomically, final results."""

    def __init__(self, out: Path, sw: Sweep):
        self.out, self.sw = out, sw
        self.chunks = out / "chunks"
        self.manifest = out / "sweep.json"

    def _spans(self) -> list[tuple[int, int]]:
        if not self.chunks.is_dir():
            return []
        spans = sorted((int(m[1]), int(m[2])) for p in self.chunks.iterdir() if (m := _CHUNK.match(p.name)))
        end = 0
        for lo, hi in spans:
            if lo != end:
                raise CheckpointError(f"{self.chunks}: chunk {lo}-{hi} does not follow rollout {end} "
                                      f"(damaged checkpoint)")
            end = hi
        return spans

    def open(self, resume: bool) -> int:
        """Check the folder against this sweep; returns the first rollout still to run."""
        if self.manifest.exists():
            if not resume:
                raise CheckpointError(f"{self.out} already holds a sweep: pass --resume to finish it "
                                      f"or choose another output folder")
            old = json.loads(self.manifest.read_text())
            if old.get("fingerprint") != self.sw.fingerprint:
                diff = _first_difference(_results_config(old.get("config", {})),
                                         _results_config(self.sw.sim.config))
                raise CheckpointError(f"refusing to resume: {self.manifest} was written by a different "
                                      f"config" + (f" ({diff})" if diff else ""))
        elif self.out.exists() and any(self.out.iterdir()):
            raise CheckpointError(f"{self.out} has files but no sweep.json: not a sweep folder "
                                  f"(choose a new or empty one)")
        else:
            common.write_json(self.manifest, {
                "format": FORMAT, "fingerprint": self.sw.fingerprint, "n": self.sw.options["n"],
                **common.provenance(self.sw.sim), "sessions": []})
        if (self.out / "rollouts.npz").exists():
            return self.sw.options["n"]
        for folder in (self.out, self.chunks):
            for p in folder.glob(".*.tmp") if folder.is_dir() else ():  # writes cut short by a kill
                p.unlink()
        spans = self._spans()
        return spans[-1][1] if spans else 0

    def _chunk(self, lo: int, hi: int) -> Path:
        return self.chunks / f"{lo:010d}-{hi:010d}.npz"

    def write_chunk(self, lo: int, hi: int, rows: dict):
        common.write_npz(self._chunk(lo, hi), **rows)

    def merge(self) -> dict:
        path = self.out / "rollouts.npz"
        if path.exists():
            data = common.read_npz(path)
        else:
            parts = [common.read_npz(self._chunk(lo, hi)) for lo, hi in self._spans()]
            data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        n = self.sw.options["n"]
        if not np.array_equal(data["index"], np.arange(n)):
            raise CheckpointError(f"{self.out}: the stored rollouts are not exactly 0..{n - 1}")
        if not path.exists():
            common.write_npz(path, **data)
        shutil.rmtree(self.chunks, ignore_errors=True)
        return data

    def finish(self, rollouts, summary, traj, timing, plots: bool):
        common.write_json(self.out / "summary.json", summary)
        if traj:
            common.write_npz(self.out / "trajectories.npz", **traj)
        if plots:
            from diffctrl.plots import sweep as sweep_plots
            sweep_plots.all_figures(self.out, rollouts, summary, traj, self.sw.options["rank_by"])
        manifest = json.loads(self.manifest.read_text())
        manifest["sessions"].append({"finished": datetime.datetime.now().isoformat(timespec="seconds"),
                                     **timing})
        common.write_json(self.manifest, manifest)


def stored_rollout(out, sw: Sweep, index: int) -> dict | None:
    """Row ``index`` ({"param/...", "metric/..."} -> value) of this sweep's results in ``out``
    (finished or still running); None if ``out`` holds no such row of this very sweep."""
    out = Path(out)
    try:
        if json.loads((out / "sweep.json").read_text()).get("fingerprint") != sw.fingerprint:
            return None
    except (OSError, ValueError):
        return None
    files = [out / "rollouts.npz"] if (out / "rollouts.npz").exists() else []
    if (out / "chunks").is_dir():
        files += [p for p in (out / "chunks").iterdir()
                  if (m := _CHUNK.match(p.name)) and int(m[1]) <= index < int(m[2])]
    for f in files:
        data = common.read_npz(f)
        hit = np.flatnonzero(data["index"] == index)
        if hit.size:
            return {k: v[hit[0]] for k, v in data.items() if k != "index"}
    return None


# ----------------------------------------------------------------------------------------------
# Summary.


def columns(data: dict, prefix: str) -> dict[str, np.ndarray]:
    """Split the (n, ...) arrays under ``prefix`` into named 1-D columns: ``name`` or ``name[j]``."""
    out = {}
    for key, v in data.items():
        if not key.startswith(prefix):
            continue
        name = key[len(prefix):]
        v = np.asarray(v)
        if v.ndim == 1:
            out[name] = v
        else:
            for j in range(v.shape[1]):
                out[f"{name}[{j}]"] = v[:, j]
    return out


def stats(x: np.ndarray) -> dict:
    """mean, std, min/max with their rollout indices, quantiles; non-finite values counted."""
    x = np.asarray(x, np.float64)
    ok = np.isfinite(x)
    out = {"n_finite": int(ok.sum()), "n_nonfinite": int((~ok).sum())}
    if not ok.any():
        return out
    v, idx = x[ok], np.flatnonzero(ok)
    out.update(mean=float(v.mean()), std=float(v.std()), min=float(v.min()), argmin=int(idx[v.argmin()]),
               max=float(v.max()), argmax=int(idx[v.argmax()]))
    out.update({f"q{round(100 * q):02d}": float(y) for q, y in zip(QUANTILES, np.quantile(v, QUANTILES))})
    return out


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1, ties sharing their mean rank."""
    order = np.argsort(x, kind="stable")
    _, first, counts = np.unique(x[order], return_index=True, return_counts=True)
    r = np.empty(len(x))
    r[order] = np.repeat(first + (counts - 1) / 2.0, counts)
    return r


def influence(x: np.ndarray, y: np.ndarray, bins: int = 10) -> dict:
    """How much parameter column ``x`` drives ``y`` (+inf allowed: a failure ranks worst).

    ``spearman``: rank correlation (monotone effects, with their sign).  ``eta2``: correlation
    ratio of the ranks of y over the ``bins`` quantile bins of x, Var(E[rank y | bin]) /
    Var(rank y), which also catches non-monotone effects (bias ~ (bins - 1) / n).  None where
    undefined (fewer than 3 rows, or a constant column).
    """
    ok = ~np.isnan(x) & ~np.isnan(y)
    if ok.sum() < 3:
        return {"spearman": None, "eta2": None}
    rx, ry = _ranks(x[ok]), _ranks(y[ok])
    if rx.std() == 0 or ry.std() == 0:
        return {"spearman": None, "eta2": None}
    dy = ry - ry.mean()
    rho = np.mean((rx - rx.mean()) * dy) / (rx.std() * ry.std())
    b = np.minimum((rx * bins / len(rx)).astype(int), bins - 1)
    counts = np.bincount(b, minlength=bins)
    means = np.bincount(b, weights=dy, minlength=bins) / np.maximum(counts, 1)
    eta2 = np.sum(counts * means ** 2) / np.sum(dy ** 2)
    return {"spearman": float(rho), "eta2": float(eta2)}


def rank_values(data: dict, rank_by: str) -> np.ndarray:
    """The ranking metric per rollout: max over joints; non-finite rollouts rank worst (+inf)."""
    v = np.asarray(data[f"metric/{rank_by}"], np.float64)
    v = v.reshape(len(v), -1).max(axis=1)
    nonfinite = data["metric/status"] == metrics_lib.STATUS_NONFINITE
    return np.where(nonfinite | ~np.isfinite(v), np.inf, v)


def worst_indices(data: dict, rank_by: str, k: int) -> np.ndarray:
    """The k worst rollouts that finished finite (largest ranking value first, ties by index)."""
    v = rank_values(data, rank_by)
    order = np.lexsort((data["index"], -v))
    return order[np.isfinite(v[order])][:k]


def summarize(sw: Sweep, data: dict) -> dict:
    """summary.json: status and saturation counts, statistics, influence, worst cases.

    ``worst`` are the worst rollouts that stayed finite (the non-finite ones are counted and
    their first indices listed under ``failures``)."""
    opts = sw.options
    n = len(data["index"])
    status = data["metric/status"]
    counts = {name: int(np.sum(status == s)) for s, name in metrics_lib.STATUS_NAMES.items()}
    sat = np.asarray(data["metric/sat_frac"]).reshape(n, -1).max(axis=1)
    rank = rank_values(data, opts["rank_by"])
    params = columns(data, "param/")
    infl = {k: influence(v, rank) for k, v in params.items()}
    order = sorted(infl, key=lambda k: -(infl[k]["eta2"] if infl[k]["eta2"] is not None else -1.0))
    worst = []
    for i in worst_indices(data, opts["rank_by"], opts["worst"]):
        worst.append({"index": int(data["index"][i]), opts["rank_by"] + "_max": float(rank[i]),
                      "status": metrics_lib.STATUS_NAMES[int(status[i])],
                      "params": {k[6:]: data[k][i] for k in data if k.startswith("param/")},
                      "metrics": {k[7:]: data[k][i] for k in data if k.startswith("metric/") and k != "metric/status"}})
    examples = {name: data["index"][status == s][:opts["worst"]] for s, name in metrics_lib.STATUS_NAMES.items()
                if s != metrics_lib.STATUS_OK}
    return {
        "n": n,
        "seed": sw.sim.seed,
        "fingerprint": sw.fingerprint,
        "status": counts,
        "failures": {"non-finite": counts["non-finite"], "barrier breached": counts["barrier breached"],
                     "fraction": (n - counts["ok"]) / n, "first_indices": examples},
        "exceedance": {"on": f"max over joints of {opts['rank_by']} (non-finite rollouts exceed every level)",
                       "rollouts_over": {f"{lvl:g}": int(np.sum(rank > lvl)) for lvl in opts["levels"]}},
        "saturation": {"rollouts_saturated_over": {f"{lvl:g}": int(np.sum(sat > lvl)) for lvl in SATURATION_LEVELS},
                       "max_joint_sat_frac": stats(sat)},
        "metrics": {k: stats(v) for k, v in columns(data, "metric/").items() if k != "status"},
        "params": {k: stats(v) for k, v in params.items()},
        "influence": {"on": f"max over joints of {opts['rank_by']} (non-finite rollouts rank worst)",
                      "by_param": {k: infl[k] for k in order}},
        "worst": worst,
        "provenance": common.provenance(sw.sim),
    }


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
