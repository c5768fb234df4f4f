"""Evaluation of tuned gains on the full evaluation config (the config's own ``[run]``, the
exact observer): the nominal case and the held-out batch; the tuned config for ``tuned.toml``."""
from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import core, io, metrics as metrics_lib
from diffctrl.tune.problem import Problem, memo, memo_jit


EVAL_WIDTH = 2  # gain sets per pass of the evaluation program: the start and the result


def _program(problem: Problem):
    """The evaluation program (one per problem object): jitted (V, K, G) -> rollouts of every gain
    set of G (EVAL_WIDTH) on every scenario of V / K, with trajectories; and its rows so far."""
    def make():
        setter, loop = problem.setters["eval"], problem.loop_eval
        one = lambda v, k, gv: core.rollout(loop, setter.params({**v, **gv}), k, trajectory=True)
        return jax.jit(jax.vmap(jax.vmap(one, in_axes=(0, 0, None)), in_axes=(None, None, 0)))

    return memo_jit(problem, ("eval",), make), memo(problem).setdefault("eval_rows", {})


def _scenarios(problem: Problem):
    """(values, keys, n held-out, n validation): the nominal case (the config's own scenario fields
    and ``run.seed``'s key), the held-out batch, then the validation batch."""
    (vals, keys), (vv, kv) = problem.sets["eval"], problem.sets["val"]
    config_values = problem.setters["eval"].config_values
    nominal = {p: jnp.broadcast_to(jnp.asarray(config_values[p], v.dtype), v.shape[1:]) for p, v in vals.items()}
    V = {p: jnp.concatenate([nominal[p][None], v, vv[p]]) for p, v in vals.items()}
    K = jnp.concatenate([jax.random.PRNGKey(problem.cfg["run"]["seed"])[None], keys, kv])
    return V, K, keys.shape[0], kv.shape[0]


def _shape(problem: Problem, path: str) -> tuple:
    """A gain's shape as the config holds it: (joints,) for a per-joint field (a shared tuned value
    broadcast, as tuned.toml writes it), else ()."""
    n = problem.setters["eval"].sizes[path]
    return (n,) if n else ()


def rows(problem: Problem, gains_list: list[dict]) -> list[dict]:
    """Each gain set's rollouts on the evaluation config: {"nominal": metrics, "held_out" and
    "val": batched metrics, "trajectory": StepRecord of the nominal case}.  Every gain set and
    scenario (the nominal case, the held-out batch, the validation batch) runs in one vmapped
    call of the evaluation program, EVAL_WIDTH gain sets at a time: one compile per problem, and
    one pass of the scan for the driver's final check on the validation scenarios and the
    report's evaluation together (the scan's steps are sequential, so on a GPU a pass costs about
    the same for 1 or 100 rollouts).  Rows already computed for this problem are not run again."""
    run, done = _program(problem)
    G = [{p: jnp.broadcast_to(jnp.asarray(v, problem.dtype), _shape(problem, p)) for p, v in g.items()}
         for g in gains_list]
    key = lambda g: tuple((p, np.asarray(v).tobytes()) for p, v in sorted(g.items()))
    todo = list({key(g): g for g in G if key(g) not in done}.items())
    if todo:
        V, K, n_eval, n_val = _scenarios(problem)
    for i in range(0, len(todo), EVAL_WIDTH):
        chunk = todo[i:i + EVAL_WIDTH]
        sets = [g for _, g in chunk] + [chunk[0][1]] * (EVAL_WIDTH - len(chunk))
        res = jax.device_get(run(V, K, jax.tree.map(lambda *x: jnp.stack(x), *sets)))
        for j, (k, _) in enumerate(chunk):
            m = jax.tree.map(lambda x: x[j], res.metrics)
            done[k] = {"nominal": jax.tree.map(lambda x: x[0], m),
                       "held_out": jax.tree.map(lambda x: x[1:1 + n_eval], m),
                       "val": jax.tree.map(lambda x: x[1 + n_eval:], m),
                       "trajectory": jax.tree.map(lambda x: x[j, 0], res.trajectory)}
    return [done[key(g)] for g in G]


def evaluate(problem: Problem, gains_list: list[dict], *, trajectory: bool = False) -> list[dict]:
    """For each set of gains: metrics of the nominal evaluation case and of the held-out batch.

    Each result is {"nominal": metrics, "held_out": batched metrics (if eval_batch > 0),
    "trajectory": StepRecord of the nominal case (with ``trajectory=True``)}, from :func:`rows`
    (gain sets the tuner's final check ran are not run again).
    """
    out = []
    for r in rows(problem, gains_list):
        e = {"nominal": r["nominal"]}
        if trajectory:
            e["trajectory"] = r["trajectory"]
        if problem.sets["eval"][1].shape[0]:
            e["held_out"] = r["held_out"]
        out.append(e)
    return out


def tuned_params(problem: Problem, gains: dict):
    """The evaluation config's LoopParams with ``gains`` set (a replace of their leaves)."""
    return problem.setters["eval"].params({p: np.asarray(v, np.float64) for p, v in gains.items()})


def gains_from_params(problem: Problem, params, gains: dict) -> dict:
    """The tuned fields' values as ``params`` (:func:`tuned_params`) holds them, shaped like the
    config's fields (lists per joint), in the evaluation config's dtype (the numbers its rollouts
    ran with): what ``tuned.toml`` writes (:meth:`~diffctrl.config.FieldSetter.read`; a field the
    build derives other leaves from takes its value in ``gains``)."""
    return problem.setters["eval"].read(params, gains)


def tuned_config(problem: Problem, gains: dict) -> dict:
    """The evaluation config with the tuned gains (with task.follow_k_a the constraint is the
    tuned k_a: it is left for validation to fill in)."""
    cfg = copy.deepcopy(problem.cfg)
    for path, v in gains.items():
        sec, _, key = path.partition(".")
        cfg[sec][key] = v
    if cfg["task"]["follow_k_a"]:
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
