"""The gradient tuner against CMA-ES (and random search as a floor) on the same loss and the same
training scenarios.

    PYTHONPATH=. python3 experiments/tune_vs_cmaes.py [--config diffctrl/configs/tune_two_link.toml]

The common objective is the tuner's training-batch loss J(θ) (``tuning.batch_loss``: same
scenarios, weights, normalisation, failure penalty) at the final smoothing ``tune.eps_end``.

* gradient: ``tuning.tune`` as configured (no validation batch, last step kept); it spends
  ``batch`` rollouts per step.  J is evaluated afterwards at every iterate for the curves
  (reporting only: neither counted nor timed);
* CMA-ES (``cma``): each generation's population is evaluated as one vmapped batch of
  popsize x batch rollouts;
* random search: θ0 + U(-1, 1) per entry (gains within a factor e of the initial ones), in
  batches of popsize, with the same number of rollouts as CMA-ES.

Wall-clock includes compilation for every tuner.  The best gains of each tuner are then run on
the evaluation config (the paper case, exact observer) for the nominal case and the held-out
scenarios.  Prints two tables, writes ``results/tune_vs_cmaes/{comparison.json,
comparison.png}``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()  # first, before jax is imported: the CLI's XLA flags

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import cma  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from diffctrl import config
from diffctrl import tune as tuning  # noqa: E402
from diffctrl import io  # noqa: E402
from diffctrl.plots import tune as plots  # noqa: E402


def best_so_far(x):
    return np.minimum.accumulate(np.asarray(x, np.float64)).tolist()


def first_reach(curve, target):
    """Index of the first point whose best-so-far is <= target (None if never)."""
    hit = np.nonzero(np.asarray(curve["best"]) <= target)[0]
    return int(hit[0]) if hit.size else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="diffctrl/configs/tune_two_link.toml")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--generations", type=int, default=100)
    ap.add_argument("--popsize", type=int, default=0, help="0: CMA-ES default 4 + 3 ln(dim)")
    ap.add_argument("--sigma0", type=float, default=0.3, help="CMA-ES initial step (in log-gain)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="results/tune_vs_cmaes")
    args = ap.parse_args()
    out = Path(args.out)

    sets = args.set + ["tune.val_batch=0", 'tune.select="last"']
    cfg = config.validate(config.load_raw(args.config, sets), extra_sections=("tune",))
    problem = tuning.make_problem(cfg)
    s = problem.settings
    theta0 = problem.theta({p: config.get_field(problem.cfg, p) for p in problem.shapes})
    x0, unravel = ravel_pytree(theta0)
    scales = tuning.initial_scales(problem)
    sc = {k: jnp.asarray(v, problem.dtype) for k, v in scales.items()}
    J_pop = jax.jit(jax.vmap(lambda x: tuning.batch_loss(problem, unravel(x), s.eps_end, sc)[0]))
    curves = {}

    # gradient tuner
    t0 = time.perf_counter()
    res = tuning.tune(problem, progress=True)
    wall = time.perf_counter() - t0
    steps = np.asarray(res.history.rows["step"])
    seconds = np.cumsum(res.history.rows["step_time"])
    thetas = [ravel_pytree(problem.theta({p: res.history.gains[p][k] for p in problem.shapes}))[0]
              for k in range(len(steps))]
    J = np.concatenate([np.asarray(J_pop(jnp.stack(thetas[i:i + 16]))) for i in range(0, len(thetas), 16)])
    curves["gradient (Adam)"] = dict(rollouts=(steps * s.batch).tolist(), seconds=seconds.tolist(),
                                     best=best_so_far(J), wall=wall)
    best_x = {"gradient (Adam)": thetas[int(np.argmin(J))]}

    # CMA-ES
    es = cma.CMAEvolutionStrategy(np.asarray(x0), args.sigma0,
                                  {"seed": args.seed, "verbose": -9, **({"popsize": args.popsize} if args.popsize else {})})
    pop = es.popsize
    vals, secs, t0 = [], [], time.perf_counter()
    for g in range(args.generations):
        X = es.ask()
        f = np.asarray(J_pop(jnp.asarray(np.stack(X))), np.float64)
        f = np.where(np.isfinite(f), f, 1e30)
        es.tell(X, f.tolist())
        if not vals or f.min() < min(vals):
            best_x["CMA-ES"] = X[int(np.argmin(f))]
        vals.append(f.min())
        secs.append(time.perf_counter() - t0)
    curves["CMA-ES"] = dict(rollouts=[(g + 1) * pop * s.batch for g in range(args.generations)], seconds=secs,
                            best=best_so_far(vals), wall=secs[-1], popsize=pop)

    # random search
    rng = np.random.default_rng(args.seed)
    vals, secs, t0 = [], [], time.perf_counter()
    for g in range(args.generations):
        X = np.asarray(x0)[None] + rng.uniform(-1.0, 1.0, (pop, x0.size))
        f = np.asarray(J_pop(jnp.asarray(X)))
        if not vals or np.nanmin(f) < min(vals):
            best_x["random search"] = X[int(np.nanargmin(f))]
        vals.append(float(np.nanmin(f)))
        secs.append(time.perf_counter() - t0)
    curves["random search"] = dict(rollouts=[(g + 1) * pop * s.batch for g in range(args.generations)],
                                   seconds=secs, best=best_so_far(vals), wall=secs[-1])

    target = curves["CMA-ES"]["best"][-1]
    cma_rollouts = curves["CMA-ES"]["rollouts"][-1]
    print(f"\nSame loss J (training batch of {s.batch} scenarios, eps = {s.eps_end}), "
          f"{problem.n_params} parameters, initial J = {float(J_pop(x0[None])[0]):.4f}\n")
    print("| tuner | rollouts used | wall-clock (s) | final best J | rollouts to reach CMA-ES final | "
          "wall-clock to reach (s) |")
    print("|---|---|---|---|---|---|")
    summary = {}
    for name, c in curves.items():
        i = first_reach(c, target)
        reach_r = c["rollouts"][i] if i is not None else None
        reach_s = c["seconds"][i] if i is not None else None
        summary[name] = dict(rollouts=c["rollouts"][-1], seconds=c["seconds"][-1], final_best=c["best"][-1],
                             rollouts_to_cma_final=reach_r, seconds_to_cma_final=reach_s)
        fmt = lambda v, f: "never" if v is None else format(v, f)
        print(f"| {name} | {c['rollouts'][-1]} | {c['seconds'][-1]:.0f} | {c['best'][-1]:.4f} | "
              f"{fmt(reach_r, 'd')} | {fmt(reach_s, '.0f')} |")
    g = summary["gradient (Adam)"]
    if g["rollouts_to_cma_final"] is not None:
        print(f"\ngradient tuner reaches CMA-ES's final best ({target:.4f}) with {g['rollouts_to_cma_final']} "
              f"rollouts = 1/{cma_rollouts / g['rollouts_to_cma_final']:.1f} of CMA-ES's {cma_rollouts} "
              f"(each of its rollouts also carries a backward pass)")

    # the best gains of each tuner on the paper case and the held-out scenarios
    names = ["initial"] + list(best_x)
    gains = [res.initial_gains] + [tuning.gains_report(problem, unravel(jnp.asarray(best_x[n]))) for n in best_x]
    evals = tuning.evaluate(problem, gains)
    print("\nBest gains of each tuner on the evaluation config (exact observer): steady-state MAE (deg)\n")
    print("| gains | nominal joint 1 | nominal joint 2 | held-out mean j1 | held-out mean j2 | held-out ok |")
    print("|---|---|---|---|---|---|")
    for name, g, e in zip(names, gains, evals):
        h = {k: np.asarray(v) for k, v in e["held_out"].items()}
        ok = h["status"] == 0
        nom = np.asarray(e["nominal"]["mae_steady_deg"])
        mean = h["mae_steady_deg"][ok].mean(axis=0) if ok.any() else [np.nan, np.nan]
        print(f"| {name} | {nom[0]:.5f} | {nom[1]:.5f} | {mean[0]:.5f} | {mean[1]:.5f} | {ok.sum()}/{ok.size} |")
        summary.setdefault(name, {}).update(gains=g, nominal=io.metrics_report(e["nominal"]),
                                            held_out_status=h["status"].tolist(),
                                            held_out_mae_steady_deg=h["mae_steady_deg"].tolist())
    plots.tuner_comparison(out / "comparison.png", curves)
    io.write_json(out / "comparison.json", {"config": cfg, "versions": io.versions(), "args": vars(args),
                                                "target": target, "summary": summary, "curves": curves})
    print(f"written {out}/comparison.json, comparison.png")


if __name__ == "__main__":
    main()
