"""Gradient, population-of-gradients and CMA-ES tuning at equal budget on the exact objective:
held-out quality against training rollouts and against wall-clock.

    PYTHONPATH=. python experiments/tune_vs_cmaes.py [--config diffctrl/configs/tune_two_link.toml]
        [--budget N] [--cmaes-budget M] [--methods gradient,population,cmaes] [--set KEY=VALUE ...] [--tag NAME]
        [--x64]

The numerics are those of ``diffctrl tune`` (float64 off) unless ``--x64``.

Every method runs ``diffctrl.tune.tune`` on the same problem (the config's training, validation
and evaluation scenarios, loss and exact implicit-observer loop) with ``tune.method`` set and
``tune.budget`` = N training rollouts (default: the config's own steps x batch; CMA-ES: M, e.g.
3 N, so that the 1/3 question can be asked — CMA-ES has no budget-dependent schedule, so its
curve up to N is that of a run with budget N), so the accounting is the driver's (history: cumulative training rollouts and wall time, compilation
included).  Validation runs every ``tune.val_every`` x ``tune.batch`` training rollouts for
every method (rounded to whole steps of that method).  At every validation step the point a user would get if the run stopped there (the
best by validation so far) is run on the held-out evaluation batch (the config's own [run]: the
full 20 s case, exact loop); its held-out score is the larger of the two joints' mean steady MAE
(deg), or "fail" unless every held-out rollout is ok.  Target: the gradient-based methods reach
CMA-ES's final held-out score with <= 1/3 of CMA-ES's rollouts.

Prints a table; writes ``experiments/results/tune_vs_cmaes/{TAG,tune_vs_cmaes}.json`` and ``.png``.  Timings
are as measured on the machine it ran on (say if it was loaded).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()  # first, before jax is imported: the CLI's XLA flags

import sys  # noqa: E402

import jax  # noqa: E402

if "--x64" in sys.argv:  # the CLI's numerics by default (diffctrl tune does not enable float64)
    jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from diffctrl import config, io  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402
from diffctrl.plots import tune as plots  # noqa: E402
from diffctrl.tune.methods import method_class  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def held_out(problem, gains_list):
    """Held-out (evaluation batch) summary of each set of gains (:func:`diffctrl.tune.held_out_summary`:
    per joint mean steady MAE over ok rollouts, n ok, the score and the peak torque)."""
    return [tuning.held_out_summary(e["held_out"]) for e in tuning.evaluate(problem, gains_list)]


def selected_points(problem, res):
    """(step, rollouts, wall, gains) of the best-by-validation point at every validation step."""
    rows = res.history.rows
    best, pts = np.inf, []
    for i, v in enumerate(rows["val_loss"]):
        if np.isnan(v):
            continue
        if v < best:
            best, pick = v, i
        pts.append((i + 1, rows["rollouts"][i], rows["wall"][i], pick))
    return pts


def first_reach(curve, target):
    """The first point whose score is <= target, or None."""
    for r, s, q in zip(curve["rollouts"], curve["seconds"], curve["score"]):
        if q <= target:
            return r, s
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(config.packaged_config("tune_two_link.toml")))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--budget", type=int, default=0, help="training rollouts per method (0: the config's)")
    ap.add_argument("--cmaes-budget", type=int, default=0, help="CMA-ES's budget (0: --budget)")
    ap.add_argument("--methods", default="gradient,population,cmaes")
    ap.add_argument("--tag", default="", help="name of the result files (default tune_vs_cmaes)")
    ap.add_argument("--x64", action="store_true", help="enable float64 (a float64 config; not the CLI's numerics)")
    ap.add_argument("--load-note", default="", help="recorded with the timings, e.g. 'loaded: 4 jobs on 2 cores'")
    args = ap.parse_args()
    name = args.tag or "tune_vs_cmaes"
    out = ROOT / "experiments" / "results" / "tune_vs_cmaes"

    curves, runs, t_all = {}, {}, time.perf_counter()
    problem = None
    for method in args.methods.split(","):
        budget = args.cmaes_budget if method == "cmaes" and args.cmaes_budget else args.budget
        sets = args.set + [f'tune.method="{method}"'] + ([f"tune.budget={budget}"] if budget else [])
        cfg = config.validate(config.load_raw(args.config, sets), extra_sections=("tune",))
        problem = tuning.make_problem(cfg)
        s = problem.settings  # validation every val_every x batch rollouts, in this method's steps
        cost = method_class(method).step_cost(problem)
        every = max(1, round(s.val_every * s.batch / cost))
        cfg = config.validate(config.load_raw(args.config, sets + [f"tune.val_every={every}"]),
                              extra_sections=("tune",))
        problem = tuning.make_problem(cfg)
        print(f"\n{method}: budget {problem.settings.total_budget()} training rollouts", flush=True)
        res = tuning.tune(problem, progress=True)
        pts = selected_points(problem, res)
        picks = sorted({p[3] for p in pts})  # distinct selected steps, each evaluated once
        ev = dict(zip(picks, held_out(problem, [{p: res.history.gains[p][i] for p in problem.shapes} for i in picks])))
        evals = [ev[p[3]] for p in pts]
        curves[method] = dict(rollouts=[p[1] for p in pts], seconds=[p[2] for p in pts],
                              score=[e["score"] for e in evals], step=[p[0] for p in pts])
        runs[method] = dict(rollouts=res.rollouts, wall=res.history.rows["wall"][-1], selected_step=res.selected_step,
                            tuned=res.gains, final=evals[-1], points=evals, history=res.history.rows,
                            skipped=res.skipped, backtracked=res.backtracked)
    initial = held_out(problem, [res.initial_gains])[0]

    print(f"\nHeld-out evaluation batch ({initial['n']} scenarios, exact loop, config's [run]); score = max over "
          f"joints of the mean steady MAE (deg), 'fail' unless all ok.  Initial gains: score {initial['score']:.3g}, "
          f"{initial['n_ok']}/{initial['n']} ok.\n")
    print("| method | rollouts | wall (s) | held-out mean steady MAE j1 / j2 (deg) | ok | score | x below initial |")
    print("|---|---|---|---|---|---|---|")
    for m, r in runs.items():
        f = r["final"]
        mae = " / ".join(io.fmt(x, ".3g") for x in f["mae_steady_deg_mean"])
        print(f"| {m} | {r['rollouts']} | {r['wall']:.0f} | {mae} | {f['n_ok']}/{f['n']} | {f['score']:.3g} | "
              f"{initial['score'] / f['score']:.2f} |")
    verdict = {}
    if "cmaes" in runs:
        target, budget = runs["cmaes"]["final"]["score"], runs["cmaes"]["rollouts"]
        print(f"\nCMA-ES's final held-out score {target:.3g} after {budget} rollouts.")
        for m in runs:
            if m == "cmaes":
                continue
            hit = first_reach(curves[m], target)
            verdict[m] = None if hit is None else dict(rollouts=hit[0], seconds=hit[1], fraction=hit[0] / budget)
            msg = ("never reaches it" if hit is None else
                   f"reaches it after {hit[0]} rollouts ({hit[0] / budget:.2f} of CMA-ES's; "
                   f"{'meets' if hit[0] <= budget / 3 else 'misses'} the <= 1/3 target), {hit[1]:.0f} s")
            print(f"  {m}: {msg}")
    plots.tuner_comparison(out / f"{name}.png", {m: dict(rollouts=c["rollouts"], seconds=c["seconds"],
                                                        best=c["score"]) for m, c in curves.items()},
                           ylabel="held-out score (deg)")
    io.write_json(out / f"{name}.json", {**io.provenance(problem.cfg, problem.cfg["run"]["seed"]),
                                         "tune": args.set, "x64": bool(jax.config.jax_enable_x64), "args": vars(args), "load_note": args.load_note, "initial": initial,
                                         "runs": runs, "curves": curves, "verdict": verdict,
                                         "total_wall": time.perf_counter() - t_all})
    print(f"written {out / name}.json, .png")


if __name__ == "__main__":
    main()
