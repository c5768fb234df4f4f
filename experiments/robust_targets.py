"""Issue 15's robustness target, measured: failure fractions of the paper's and tuned gains on
held-out draws of a tune config's envelope (``[tune.vary]``), one table printed.

    python experiments/robust_targets.py --tuned results/tune_robust/result.json \
        [--config diffctrl/configs/tune_two_link_robust.toml] [--n 1024] [--set KEY=VALUE ...]

The draws are the tune config's held-out evaluation set (fold 2 of run.seed: never seen by the
tuner's training or validation batches) with ``tune.eval_batch = --n``, run on the config's
evaluation loop (its own [run], exact observer): the paper's gains (the config's values) and
the tuned gains of ``result.json`` on the same rollouts.  A rollout *fails* at level L when
max over joints of its steady MAE exceeds L degrees or its status is not ok.  ``--set`` changes
the loop (e.g. ``run.dt=1e-4``, ``observer.discretization="explicit"``: the sweep's own loop).

The second table describes the rollouts that still fail at 1 deg: their disturbance amplitude
and frequency, model errors, and whether the command saturates in the steady window
(``tau_cmd_peak_steady`` against ``actuator.tau_max``): what sets the floor.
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
import numpy as np  # noqa: E402

from diffctrl import config, metrics  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402

LEVELS = (0.1, 1.0, 10.0)


def failure_table(name: str, h: dict) -> dict:
    status = np.asarray(h["status"])
    mae = np.asarray(h["mae_steady_deg"], np.float64).max(axis=1)
    bad = status != metrics.STATUS_OK
    row = {"gains": name, "n": int(status.size), "non_finite": float(np.mean(status == metrics.STATUS_NONFINITE)),
           "not_ok": float(np.mean(bad))}
    for lv in LEVELS:
        row[f"> {lv:g} deg"] = float(np.mean(bad | ~(mae <= lv)))  # NaN counts as failed
    ok = ~bad
    row["median MAE (deg)"] = float(np.median(mae[ok])) if ok.any() else float("nan")
    row["p99 MAE (deg)"] = float(np.quantile(mae[ok], 0.99)) if ok.any() else float("nan")
    cmd = np.asarray(h["tau_cmd_peak_steady"], np.float64).max(axis=1)
    row["max steady |tau_cmd| (N.m)"] = float(np.max(cmd[ok])) if ok.any() else float("nan")
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(config.packaged_config("tune_two_link_robust.toml")))
    ap.add_argument("--tuned", required=True, help="result.json of a diffctrl tune run")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--json", help="write the tables here")
    args = ap.parse_args(argv)

    res = json.loads(Path(args.tuned).read_text())
    tuned = res["tuned_gains"]
    sets = [f"tune.eval_batch={args.n}", f"tune.fields={json.dumps(list(tuned))}"] + args.set
    cfg = config.validate(config.load_raw(args.config, sets), extra_sections=("tune",))
    problem = tuning.make_problem(cfg)
    paper = {p: config.get_field(problem.cfg, p) for p in tuned}
    t0 = time.perf_counter()
    before, after = tuning.evaluate(problem, [paper, tuned])
    wall = time.perf_counter() - t0
    rows = [failure_table("paper", before["held_out"]), failure_table("tuned", after["held_out"])]
    run = problem.cfg["run"]
    print(f"\n{args.n} held-out draws of {args.config}'s [tune.vary]; loop: {problem.cfg['observer']['discretization']}"
          f" observer, NDO {problem.cfg['observer']['ndo_discretization']}, dt = {run['dt']:g} s, {run['horizon']:g} s,"
          f" steady t >= {run['steady_start']:g} s ({wall:.0f} s for both)")
    keys = list(rows[0])
    print(" | ".join(f"{k}" for k in keys))
    for r in rows:
        print(" | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys))

    # what the rollouts that still fail at 1 deg have in common
    vals, _ = problem.sets["eval"]
    out = {"rows": rows, "n": args.n, "config": args.config, "set": args.set, "tuned": tuned}
    tau_max = np.max(np.asarray(problem.cfg["actuator"]["tau_max"], np.float64))
    print(f"\nrollouts failing at 1 deg against all draws (per-scenario value: max over joints; tau_max = {tau_max:g})")
    for name, h in (("paper", before["held_out"]), ("tuned", after["held_out"])):
        status = np.asarray(h["status"])
        mae = np.asarray(h["mae_steady_deg"], np.float64).max(axis=1)
        fail = (status != 0) | ~(mae <= 1.0)
        cmd = np.asarray(h["tau_cmd_peak_steady"], np.float64).max(axis=1)
        desc = {"count": int(fail.sum()),
                "steady command at the limit": int(np.sum(fail & (cmd >= 0.999 * tau_max)))}
        for k, v in vals.items():
            v = np.asarray(v, np.float64).reshape(args.n, -1).max(axis=1)
            # where the failures sit in the envelope: their median against the median of all draws
            desc[k] = f"median {np.median(v[fail]):.3g} (all {np.median(v):.3g})" if fail.any() else "-"
        out[f"failing_{name}"] = desc
        print(f"{name}: " + "; ".join(f"{k}: {v}" for k, v in desc.items()))
    if args.json:
        from diffctrl import io
        io.write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
