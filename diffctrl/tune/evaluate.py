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
    "trajectory": StepRecord of the nominal case (with ``trajectory=True``)}.  Every gain set and
    scenario (the nominal case, i.e. the config's own scenario fields and ``run.seed``'s key, then
    the held-out batch) runs in one vmapped call: one compile, and one pass of the scan instead of
    two per gain set (the scan's steps are sequential, so on a GPU a pass costs about the same for
    1 or 100 rollouts).
    """
    vals, keys = problem.sets["eval"]
    build = config_lib.param_builder(problem.cfg, list(problem.spec.paths) + list(problem.shapes), partial=True)
    loop = problem.loop_eval
    nominal = {p: jnp.broadcast_to(jnp.asarray(config_lib.get_field(problem.cfg, p), v.dtype), v.shape[1:])
               for p, v in vals.items()}
    V = {p: jnp.concatenate([nominal[p][None], v]) for p, v in vals.items()}
    K = jnp.concatenate([jax.random.PRNGKey(problem.cfg["run"]["seed"])[None], keys])
    one = lambda v, k, gv: core.rollout(loop, build({**v, **gv}), k, trajectory=trajectory)
    run = jax.jit(jax.vmap(jax.vmap(one, in_axes=(0, 0, None)), in_axes=(None, None, 0)))
    G = jax.tree.map(lambda *x: jnp.stack(x), *[{p: jnp.asarray(v, problem.dtype) for p, v in g.items()}
                                                for g in gains_list])
    res = jax.block_until_ready(run(V, K, G))
    results = []
    for i in range(len(gains_list)):
        r = {"nominal": jax.tree.map(lambda x: x[i, 0], res.metrics)}
        if trajectory:
            r["trajectory"] = jax.tree.map(lambda x: x[i, 0], res.trajectory)
        if keys.shape[0]:
            r["held_out"] = jax.tree.map(lambda x: x[i, 1:], res.metrics)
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
