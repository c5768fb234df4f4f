"""Compiled rollouts of a built config, cached per loop: what the jobs, tests and experiments
use to run a :class:`diffctrl.config.Sim` once or as a vmapped batch; and the engine of
``diffctrl simulate`` / ``reproduce`` (:func:`simulate`: one rollout into a run folder)."""
from __future__ import annotations

import functools
import time
from typing import Callable

import jax
import numpy as np

from diffctrl import core, io


@functools.lru_cache(maxsize=32)
def jitted_rollout(loop: core.Loop, trajectory: bool):
    """One compiled rollout per (loop, mode); a second call with new params does not recompile."""
    return jax.jit(lambda params, key: core.rollout(loop, params, key, trajectory=trajectory))


@functools.lru_cache(maxsize=32)
def jitted_batch(loop: core.Loop, trajectory: bool = False):
    """vmap over a leading batch axis of params and keys."""
    return jax.jit(jax.vmap(lambda params, key: core.rollout(loop, params, key, trajectory=trajectory)))


def run(sim, *, trajectory: bool = False, key=None) -> core.RolloutResult:
    """Run one config's rollout (compiled once per loop)."""
    if key is None:
        key = jax.random.PRNGKey(sim.seed)
    return jax.block_until_ready(jitted_rollout(sim.loop, trajectory)(sim.params, key))


def summary(sim, m: dict) -> dict:
    """The metrics.json payload: the headline metrics, all metrics, and provenance."""
    rep = io.metrics_report(m)
    k_a = getattr(sim.params.controller, "k_a", None)
    head = {key: rep[key] for key in ("mae_deg", "mae_steady_deg", "rmse_deg", "rmse_steady_deg",
                                       "max_abs_q", "constraint_violated", "tau_peak", "status",
                                       "first_nonfinite_step", "first_nonfinite_t", "nonfinite_metrics")}
    head["k_a"] = io.to_jsonable(k_a if k_a is not None else sim.params.constraint)
    head["steady_window"] = [sim.config["run"]["steady_start"], sim.config["run"]["horizon"]]
    return {**head, "metrics": rep, **io.provenance(sim.config, sim.seed)}


def simulate(sim, out_dir, *, figures: Callable | None = None) -> dict:
    """Run ``sim`` once with its trajectory recorded into the run folder ``out_dir`` (checked
    writable and locked before the rollout is compiled): ``metrics.json`` (:func:`summary`, the
    wall time, the figures' names), and ``figures(traj, out_dir) -> [names]`` drawn inside the
    lock (``diffctrl simulate`` passes the paper's Figures 2–6).  Returns the payload."""
    with io.RunFolder.open(out_dir, job="simulate") as folder:
        t0 = time.perf_counter()
        result = run(sim, trajectory=True)
        payload = {**summary(sim, result.metrics), "wall_time_s": time.perf_counter() - t0}
        io.write_json(folder.path / "metrics.json", payload)
        if figures is not None:
            traj = type(result.trajectory)(*(np.asarray(x) for x in result.trajectory))
            payload["figures"] = figures(traj, folder.path)
        return payload
