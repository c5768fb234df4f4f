"""Evaluation of tuned gains on the full evaluation config (the config's own ``[run]``, the
exact observer): the nominal case and the held-out batch; the tuned config for ``tuned.toml``."""
from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import config as config_lib
from diffctrl import core, io, metrics as metrics_lib
from diffctrl.tune.problem import Problem


def evaluate(problem: Problem, gains_list: list[dict], *, trajectory: bool = False) -> list[dict]:
    """For each set of gains: metrics of the nominal evaluation case and of the held-out batch.

    Each result is {"nominal": metrics, "held_out": batched metrics (if eval_batch > 0),
    "trajectory": StepRecord of the nominal case (with ``trajectory=True``)}.
    """
    build = config_lib.param_builder(problem.cfg, list(problem.spec.paths) + list(problem.shapes),
                                  partial=True)  # the nominal case: the config's scenario fields
    loop = problem.loop_eval
    key = jax.random.PRNGKey(problem.cfg["run"]["seed"])
    one = jax.jit(lambda gv: core.rollout(loop, build(gv), key, trajectory=trajectory))
    batch = jax.jit(jax.vmap(lambda v, k, gv: core.rollout(loop, build({**v, **gv}), k).metrics,
                             in_axes=(0, 0, None)))
    vals, keys = problem.sets["eval"]
    results = []
    for gains in gains_list:
        g = {p: jnp.asarray(v, problem.dtype) for p, v in gains.items()}
        res = jax.block_until_ready(one(g))
        r = {"nominal": res.metrics}
        if trajectory:
            r["trajectory"] = res.trajectory
        if keys.shape[0]:
            r["held_out"] = jax.block_until_ready(batch(vals, keys, g))
        results.append(r)
    return results


def tuned_config(problem: Problem, gains: dict) -> dict:
    """The evaluation config with the tuned gains (with task.follow_k_a the constraint is the
    tuned k_a: it is left for validation to fill in)."""
    cfg = copy.deepcopy(problem.cfg)
    for path, v in gains.items():
        sec, _, key = path.partition(".")
        cfg[sec][key] = v
    if config_lib.constraint_follows_k_a(cfg):
        cfg["task"].pop("constraint")
    return cfg


def held_out_summary(held: dict) -> dict:
    """A held-out batch's metrics (:func:`evaluate`'s ``held_out``) in a few plain numbers: n, n
    ok, the per-joint mean steady MAE (deg) over the ok rollouts (NaN where none is ok), the
    score (the larger joint's mean; inf unless every rollout is ok: what the tuning experiments
    rank gain sets by) and the per-joint peak |τ|."""
    h = {k: np.asarray(v) for k, v in held.items()}
    ok = h["status"] == 0
    mae = h["mae_steady_deg"][ok].mean(axis=0) if ok.any() else np.full(h["mae_steady_deg"].shape[1], np.nan)
    return {"n": int(ok.size), "n_ok": int(ok.sum()), "mae_steady_deg_mean": mae.tolist(),
            "score": float(mae.max()) if ok.all() else float("inf"), "tau_peak_max": h["tau_peak"].max(axis=0).tolist()}


def report(problem: Problem, res: dict) -> dict:
    """Plain-data report of one :func:`evaluate` result: the nominal case and the held-out batch."""
    steady = problem.cfg["run"]["steady_start"]
    traj = res["trajectory"]
    late = np.asarray(traj.t) >= steady
    # peak commanded torque in the steady window, from the saved samples (every run.save_every steps)
    out = {"nominal": io.metrics_report(res["nominal"]),  # tau_cmd_peak_steady: every step
           "nominal_tau_cmd_peak_steady_sampled": np.abs(np.asarray(traj.tau_cmd)[late]).max(axis=0)}
    if "held_out" in res:
        h = {k: np.asarray(v) for k, v in res["held_out"].items()}
        ok = h["status"] == 0
        s = held_out_summary(h)
        out["held_out"] = {
            "n": s["n"], "n_ok": s["n_ok"],
            "status": h["status"].tolist(),
            "mae_steady_deg_mean": s["mae_steady_deg_mean"] if ok.any() else None,
            "mae_steady_deg_max": h["mae_steady_deg"][ok].max(axis=0) if ok.any() else None,
            "mae_steady_deg": h["mae_steady_deg"],
            "tau_peak_max": s["tau_peak_max"],
            # peak commanded torque in the steady window, every step (metrics.tau_cmd_peak_steady)
            "tau_cmd_peak_steady_max": h["tau_cmd_peak_steady"][ok].max(axis=0) if ok.any() else None,
            "constraint_ratio_max": h["constraint_ratio"].max(axis=0),
            "breached": int(np.sum(h["status"] == metrics_lib.STATUS_BREACHED)),
            # any status but ok, with its exact 95 % interval (the sweep's and compare --tuned's function)
            "failed": metrics_lib.failure_rate(int(ok.size - ok.sum()), int(ok.size)),
        }
    return io.to_jsonable(out)
