"""Issue 15's robustness target, measured: failure fractions of the paper's and tuned gains on
held-out draws of a tune config's envelope (``[tune.vary]``), one table printed.

    python experiments/robust_targets.py --tuned results/tune_robust/result.json \
        [--tuned default=/tmp/d4/result.json ...] [--config diffctrl/configs/tune_two_link_robust.toml] \
        [--n 1024] [--set KEY=VALUE ...] [--floor experiments/results/robust_floor/robust_floor.json] \
        [--recheck 8] [--json experiments/results/robust_targets/robust_targets.json]

The draws are the tune config's held-out evaluation set (fold 2 of run.seed: never seen by the
tuner's training or validation batches) with ``tune.eval_batch = --n``, run on the config's
evaluation loop (its own [run], exact observer): the paper's gains (the config's values) and
the tuned gains of each ``result.json`` (``--tuned NAME=PATH``, or PATH for the name "tuned";
every result tunes the same fields) on the same rollouts.  A rollout *fails* at level L when
max over joints of its steady MAE exceeds L degrees or its status is not ok.  ``--set`` changes
the loop (e.g. ``run.dt=1e-4``, ``observer.discretization="explicit"``).

The second table describes the rollouts that still fail at 1 deg: their disturbance amplitude
and frequency, model errors, and whether the command saturates in the steady window
(``tau_cmd_peak_steady`` against ``actuator.tau_max``); with ``--floor`` (the JSON of
``experiments/robust_floor.py`` on the same config and --n) how many of them the oracle fails
too (inside the floor) and the failure fraction of the draws the oracle tracks.

``--recheck K`` reruns the first K non-finite rollouts of each gain set on finer loops (dt = 1e-4
with the config's observer, and dt = 1e-4 with the explicit observer): a rollout that is finite
and tracks there diverged numerically at the config's dt; one that still fails is physical.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import diffctrl  # noqa: E402,F401
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the robust config tunes in float64 (its draws are float64)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core, io, metrics  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from robust_floor import write_compact  # noqa: E402  (the floor's compact JSON, shared)

LEVELS = (0.1, 1.0, 10.0)


def failure_table(name: str, h: dict) -> dict:
    status = np.asarray(h["status"])
    mae = np.asarray(h["mae_steady_deg"], np.float64).max(axis=1)
    bad = status != metrics.STATUS_OK
    row = {"gains": name, "n": int(status.size), "non_finite": float(np.mean(status == metrics.STATUS_NONFINITE)),
           "not_ok": float(np.mean(bad))}
    row["not_ok, 95 % interval"] = _interval(int(bad.sum()), status.size)
    for lv in LEVELS:
        over = bad | ~(mae <= lv)  # NaN counts as failed
        row[f"> {lv:g} deg"] = float(np.mean(over))
        row[f"> {lv:g} deg, 95 % interval"] = _interval(int(over.sum()), status.size)
    ok = ~bad
    row["median MAE (deg)"] = float(np.median(mae[ok])) if ok.any() else float("nan")
    row["p99 MAE (deg)"] = float(np.quantile(mae[ok], 0.99)) if ok.any() else float("nan")
    cmd = np.asarray(h["tau_cmd_peak_steady"], np.float64).max(axis=1)
    row["max steady |tau_cmd| (N.m)"] = float(np.max(cmd[ok])) if ok.any() else float("nan")
    return row


def _interval(count: int, n: int) -> str:
    """The exact (Clopper-Pearson) 95 % interval of a failure rate, as "low-high" (diffctrl.metrics.failure_rate)."""
    r = metrics.failure_rate(count, n)
    return f"{r['low']:.3g}-{r['high']:.3g}" if n else "-"


RECHECK_SETS = {"dt 1e-4": ["run.dt=1e-4"],
                "dt 1e-4 explicit": ["run.dt=1e-4", 'observer.discretization="explicit"']}


def _print_rows(rows):
    keys = list(rows[0])
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys))


def _fails(h, level=1.0):
    status = np.asarray(h["status"])
    mae = np.asarray(h["mae_steady_deg"], np.float64).max(axis=1)
    return (status != metrics.STATUS_OK) | ~(mae <= level)


def recheck(args, sets, names, gains, held, k):
    """The first ``k`` non-finite rollouts of each gain set, rerun on the finer loops of
    RECHECK_SETS (same draws: the draws depend on the tuning dtype and seed, not on run.dt)."""
    base_cfg = config.validate(config.load_raw(args.config, sets), extra_sections=("tune",))
    base_vals, _ = tuning.make_problem(base_cfg).sets["eval"]
    out = {}
    for label, extra in RECHECK_SETS.items():
        cfg = config.validate(config.load_raw(args.config, sets + extra), extra_sections=("tune",))
        problem = tuning.make_problem(cfg)
        vals, keys = problem.sets["eval"]
        assert all(np.array_equal(np.asarray(vals[p]), np.asarray(base_vals[p])) for p in vals), "draws differ"
        build = config.param_builder(problem.cfg, list(problem.spec.paths) + list(problem.shapes))
        loop = problem.loop_eval
        batch = jax.jit(jax.vmap(lambda v, kk, gv: core.rollout(loop, build({**v, **gv}), kk).metrics,
                                 in_axes=(0, 0, None)))
        out[label] = {}
        for name in names:
            idx = np.flatnonzero(np.asarray(held[name]["status"]) == metrics.STATUS_NONFINITE)[:k]
            if idx.size == 0:
                continue
            g = {p: jnp.asarray(v, problem.dtype) for p, v in gains[name].items()}
            t0 = time.perf_counter()
            m = jax.device_get(batch(jax.tree.map(lambda x: x[idx], vals), keys[idx], g))
            mae = np.asarray(m["mae_steady_deg"], np.float64).max(axis=1)
            st = np.asarray(m["status"])
            out[label][name] = {"index": idx.tolist(), "status": st.tolist(), "mae_steady_deg": mae.tolist()}
            print(f"{label}, {name}: {idx.size} non-finite at the config's dt -> {int(np.sum(st == 0))} ok, "
                  f"{int(np.sum((st == 0) & (mae <= 1.0)))} ok and <= 1 deg, "
                  f"{int(np.sum(st == metrics.STATUS_NONFINITE))} non-finite; MAE "
                  + ", ".join(f"{x:.3g}" for x in mae) + f" ({time.perf_counter() - t0:.0f} s)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(config.packaged_config("tune_two_link_robust.toml")))
    ap.add_argument("--tuned", action="append", required=True,
                    help="result.json of a diffctrl tune run, or NAME=result.json (repeatable)")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--floor", help="robust_floor.py's JSON on the same config and --n")
    ap.add_argument("--recheck", type=int, default=0, help="rerun this many non-finite rollouts per gain set")
    ap.add_argument("--json", help="write the tables here")
    args = ap.parse_args(argv)

    results = {}
    for entry in args.tuned:
        name, _, path = entry.rpartition("=") if "=" in entry else ("tuned", "", entry)
        if name in results or name == "paper":
            print(f"error: --tuned: the name {name!r} is used twice (or is 'paper'): give NAME=PATH", file=sys.stderr)
            return 2
        results[name] = json.loads(Path(path).read_text())["tuned_gains"]
    fields = list(next(iter(results.values())))
    for name, g in results.items():
        if sorted(g) != sorted(fields):
            print(f"error: --tuned {name}: tunes {sorted(g)}, not the first result's {sorted(fields)}", file=sys.stderr)
            return 2
    sets = [f"tune.eval_batch={args.n}", f"tune.fields={json.dumps(fields)}"] + args.set
    cfg = config.validate(config.load_raw(args.config, sets), extra_sections=("tune",))
    problem = tuning.make_problem(cfg)
    gains = {"paper": {p: config.get_field(problem.cfg, p) for p in fields}, **results}
    names = list(gains)
    t0 = time.perf_counter()
    evals = tuning.evaluate(problem, [gains[nm] for nm in names])
    wall = time.perf_counter() - t0
    held = {nm: e["held_out"] for nm, e in zip(names, evals)}
    rows = [failure_table(nm, held[nm]) for nm in names]
    run = problem.cfg["run"]
    print(f"\n{args.n} held-out draws of {args.config}'s [tune.vary]; loop: {problem.cfg['observer']['discretization']}"
          f" observer, NDO {problem.cfg['observer']['ndo_discretization']}, dt = {run['dt']:g} s, {run['horizon']:g} s,"
          f" steady t >= {run['steady_start']:g} s ({wall:.0f} s for {len(names)} gain sets)")
    floor = None
    if args.floor:
        floor = json.loads(Path(args.floor).read_text())
        if floor["n"] != args.n or Path(floor["config"]).name != Path(args.config).name:
            print(f"error: --floor: {args.floor} is for {floor['n']} draws of {floor['config']}, not {args.n} of "
                  f"{args.config}", file=sys.stderr)
            return 2
        for fr in floor["rows"]:
            rows.append({"gains": f"floor ({fr['chain']} oracle)", "n": fr["n"], "non_finite": 0.0, "not_ok": float("nan"),
                         "not_ok, 95 % interval": "-",
                         **{k: v for lv in LEVELS for k, v in ((f"> {lv:g} deg", fr[f"floor > {lv:g} deg"]),
                                                               (f"> {lv:g} deg, 95 % interval", "-"))},
                         "median MAE (deg)": fr["best oracle median MAE (deg)"], "p99 MAE (deg)": float("nan"),
                         "max steady |tau_cmd| (N.m)": float("nan")})
    _print_rows(rows)

    # what the rollouts that still fail at 1 deg have in common
    vals, _ = problem.sets["eval"]
    out = {**io.provenance(problem.cfg, problem.cfg["run"]["seed"], config_file=args.config),
           "rows": rows, "n": args.n, "set": args.set, "gains": gains, "wall_s": wall}
    tau_max = np.max(np.asarray(problem.cfg["actuator"]["tau_max"], np.float64))
    print(f"\nrollouts failing at 1 deg against all draws (per-scenario value: max over joints; tau_max = {tau_max:g})")
    inside = None
    if floor:
        pd = floor["per_draw"]
        inside = {c: ~(np.asarray(pd[f"oracle_best_mae_{c}"], np.float64) <= 1.0) for c in ("physical", "chain")}
    for name in names:
        h = held[name]
        fail = _fails(h)
        cmd = np.asarray(h["tau_cmd_peak_steady"], np.float64).max(axis=1)
        status = np.asarray(h["status"])
        desc = {"count": int(fail.sum()), "non-finite": int(np.sum(status == metrics.STATUS_NONFINITE)),
                "steady command at the limit": int(np.sum(fail & (cmd >= 0.999 * tau_max)))}
        if inside is not None:
            for c, sel in inside.items():
                desc[f"inside the {c} floor"] = int(np.sum(fail & sel))
                desc[f"> 1 deg where the {c} oracle tracks"] = float(np.mean(fail[~sel])) if (~sel).any() else float("nan")
        for k, v in vals.items():
            v = np.asarray(v, np.float64).reshape(args.n, -1).max(axis=1)
            # where the failures sit in the envelope: their median against the median of all draws
            desc[k] = f"median {np.median(v[fail]):.3g} (all {np.median(v):.3g})" if fail.any() else "-"
        out[f"failing_{name}"] = desc
        print(f"{name}: " + "; ".join(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}" for k, v in desc.items()))
    out["per_draw"] = {nm: {"status": np.asarray(held[nm]["status"]),
                            "mae_steady_deg_max": np.asarray(held[nm]["mae_steady_deg"], np.float64).max(axis=1)}
                       for nm in names}
    if args.recheck:
        print(f"\nthe first {args.recheck} non-finite rollouts of each gain set, rerun on finer loops")
        out["recheck"] = recheck(args, sets, names, gains, held, args.recheck)
    if args.json:
        write_compact(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
