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
:func:`~diffctrl.sweep.rollouts.rerun` recomputes any rollout alone.

**Same numbers, bit for bit.**  In float32 the sliding-mode loop amplifies rounding: one
rollout compiled into another program (another batch width, which XLA vectorises differently,
or the SPMD-partitioned program of a multi-device mesh) ends with metrics that differ by
1e-4..1e-3 relative (median over rollouts; tens of % for chaotic ones; float64: ~1e-9).  So the programs
are pinned: every call is ``vmap`` over exactly ``sweep.batch`` lanes per device (the last
chunk is padded), and each row records the mesh size it ran on (``devices``).  Lanes are
independent, so a row does not depend on its lane, its neighbours, chunking or resuming, and
:func:`~diffctrl.sweep.rollouts.rerun` reproduces it exactly by running that program with every lane set to its index.
``sweep.batch`` is part of the fingerprint; a trajectory-recording run is a different program.

**Execution.**  Indices are processed in chunks of ``batch x devices``; a chunk is one call of
the compiled ``vmap(rollout)`` whose batch axis is sharded over a 1-D device mesh (``Mesh`` +
``NamedSharding``, axis ``"batch"``).  Only the per-rollout metrics leave the devices, so
memory does not grow with n or the horizon.  Each finished chunk is written as one NPZ,
atomically; a kill loses the chunk in flight and :func:`~diffctrl.sweep.run.sweep` with ``resume=True`` carries on
after the last complete chunk, on any number of devices.  Several hosts: call
``jax.distributed.initialize`` first (``diffctrl sweep --distributed``); the mesh then spans
all processes' devices, process 0 decides where to resume and alone writes files.

Files in the output folder::

    sweep.json             manifest: config, fingerprint, provenance, one record per session
    chunks/A-B.npz         rollouts A..B-1 while the sweep runs (merged and removed at the end)
    rollouts.npz           index, devices, param/<field>, metric/<name>: one row per rollout
    summary.json           statistics, status counts, influence, worst cases
    trajectories.npz       the worst cases re-run alone, full trajectories
    *.png                  histograms, CDFs, MAE against the most influential parameters, the
                           worst cases: drawn by ``diffctrl sweep`` (:func:`diffctrl.jobs.sweep.figures`
                           from the result), not by :func:`~diffctrl.sweep.run.sweep`

``sweep(..., on_chunk=f)`` calls ``f(done, n)`` after every stored chunk; returning False stops
the sweep there (what a kill would leave, without one).  A resume reads every stored chunk
first: a damaged one is removed with a warning and recomputed.

The package: :mod:`~diffctrl.sweep.spec` (validation), :mod:`~diffctrl.sweep.rollouts` (rollouts
by index, the device mesh), :mod:`~diffctrl.sweep.store` (the chunk store, via
:class:`diffctrl.io.RunFolder`), :mod:`~diffctrl.sweep.summary` (NumPy statistics) and
:mod:`~diffctrl.sweep.run` (the driver) and :mod:`~diffctrl.sweep.results` (a finished sweep's rows as
labelled arrays: ``load_results(out)``, also ``load(out)`` on a folder).
"""
from __future__ import annotations

from diffctrl.sweep.rollouts import Rerun, chunk_fn, device_mesh, rerun, rollout_fn, scenario_fn, trajectory_fn
from diffctrl.sweep.run import SweepResult, spans, sweep, worst_trajectories
from diffctrl.sweep.spec import (ALWAYS_KEPT, DEFAULT_METRICS, FORMAT, QUANTILES, RUNTIME_KEYS, SATURATION_LEVELS,
                                 SWEEP, Sweep, fingerprint, from_raw, identity, load, results_config)
from diffctrl.sweep.summary import (columns, influence, rank_values, stats, summarize, worst_indices)
from diffctrl.sweep.store import Store, rerun_report, stored_rollout
from diffctrl.sweep.results import SweepData, load_results

__all__ = [
    "ALWAYS_KEPT", "DEFAULT_METRICS", "FORMAT", "QUANTILES", "RUNTIME_KEYS", "Rerun", "SATURATION_LEVELS", "SWEEP",
    "Store", "Sweep", "SweepData", "SweepResult", "chunk_fn", "columns", "device_mesh", "fingerprint", "from_raw", "identity",
    "influence", "load", "load_results", "rank_values", "rerun", "rerun_report", "results_config", "rollout_fn", "scenario_fn", "spans", "stats",
    "stored_rollout", "summarize", "sweep", "trajectory_fn", "worst_indices", "worst_trajectories",
]
