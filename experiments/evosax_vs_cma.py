"""evosax's CMA-ES (the whole generation loop one jitted ``lax.scan``, no host round trip) against
the ``cma`` package (diffctrl's ``tune.method = "cmaes"``: ask / tell on the host per
generation) in the same run, on the same problem and fitness.

The problem is the tune config's (default: the packaged ``tune_two_link.toml``, 8 shared gains,
32 training scenarios of 4 s, implicit observer, dt = 2e-3).  Both searches start at the
config's gains in θ with its ``tune.cmaes.sigma0`` and population (``popsize`` x ``batch``
rollouts per generation, forward only, through ``diffctrl.tune.base.make_fitness``) for
``--generations`` generations, once per search seed.  Each run's best candidate (lowest training
loss) is then run on the held-out evaluation batch (the config's own [run]: the full 20-s case,
exact loop); its score is the larger of the joints' held-out mean steady MAE (deg), "fail"
unless every held-out rollout is ok, ``ratio`` the start's score over it, and the printed ×
(``worse_joint_ratio``) the smaller of the joints' start / tuned ratios, as docs/tuning.md
counts "× on the worse joint".  Wall-clock: each
search's whole loop, its own compile included (cma: the method's jitted fitness; evosax: the
scan with the fitness inside).

    PYTHONPATH=. python experiments/evosax_vs_cma.py [--seeds 1 2 3] [--generations 36]
        [--set KEY=VALUE ...] [--json experiments/results/evosax_vs_cma/evosax_vs_cma.json] [--smoke]

Needs ``pip install evosax`` (not a dependency of diffctrl; evosax 0.3 imports flax, msgpack
and rich).  Prints a table; writes the JSON with provenance.  Timings are those of the machine
it ran on (say if it was loaded: ``--load-note``).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from diffctrl import config, io  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402
from diffctrl.tune.base import default_popsize, make_fitness  # noqa: E402
from diffctrl.tune.cmaes import CMAES  # noqa: E402
from diffctrl.tune.loss import initial_scales  # noqa: E402

SMOKE = ["tune.batch=2", "tune.eval_batch=2", "tune.val_batch=0", "tune.run.horizon=0.4", "tune.run.steady_start=0.2",
         "run.horizon=0.6", "run.steady_start=0.2", "tune.cmaes.popsize=4", "task.track_tol_deg=360"]


def score(problem, gains_list):
    """Held-out summary of each gain set (:func:`diffctrl.tune.held_out_summary`; its score: the
    larger joint's mean steady MAE, deg, inf unless all ok)."""
    return [tuning.held_out_summary(e["held_out"]) for e in tuning.evaluate(problem, gains_list)]


def run_cma(problem, scales, generations, seed):
    """diffctrl's CMA-ES method, step by step as the tune driver runs it."""
    problem = problem._replace(settings=dataclasses.replace(
        problem.settings, cmaes=tuple((k, seed if k == "seed" else v) for k, v in problem.settings.cmaes)))
    m = CMAES(problem, scales, generations)
    state = m.init(problem.initial_theta())
    t0 = time.perf_counter()
    for _ in range(generations):
        state, _ = m.step(state)
    wall = time.perf_counter() - t0
    g, i = np.unravel_index(int(np.argmin(state["f"])), state["f"].shape)
    return dict(best_loss=float(state["f"][g, i]), x=state["X"][g, i], wall_s=wall,
                best_per_gen=np.minimum.accumulate(state["f"].min(axis=1)).tolist())


def run_evosax(problem, scales, generations, seed, popsize, sigma0):
    """evosax's CMA_ES: init, then every generation's ask -> fitness -> tell in one jitted scan."""
    from evosax.algorithms import CMA_ES

    fitness, _ = make_fitness(problem, scales)
    x0 = jnp.asarray(ravel_pytree(problem.initial_theta())[0])
    es = CMA_ES(population_size=popsize, solution=x0)
    params = es.default_params.replace(std_init=sigma0)

    @jax.jit
    def search(key):
        state = es.init(key, x0, params)

        def gen(state, k):
            ka, kt = jax.random.split(k)
            X, state = es.ask(ka, state, params)
            f, _ = fitness(X)
            f = jnp.where(jnp.isfinite(f), f, 1e30)
            state, _ = es.tell(kt, X, f, state, params)
            return state, jnp.min(f)

        state, fmin = jax.lax.scan(gen, state, jax.random.split(key, generations))
        return state.best_solution, state.best_fitness, fmin

    t0 = time.perf_counter()
    x, f, fmin = jax.block_until_ready(search(jax.random.key(seed)))
    wall = time.perf_counter() - t0
    return dict(best_loss=float(f), x=np.asarray(x), wall_s=wall,
                best_per_gen=np.minimum.accumulate(np.asarray(fmin, np.float64)).tolist())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "diffctrl/configs/tune_two_link.toml"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="search seeds (each run of both)")
    ap.add_argument("--generations", type=int, default=36)
    ap.add_argument("--set", action="append", default=[], metavar="K=V")
    ap.add_argument("--json", default=str(ROOT / "experiments/results/evosax_vs_cma/evosax_vs_cma.json"))
    ap.add_argument("--load-note", default="", help="recorded with the timings, e.g. 'loaded: the suite beside it'")
    ap.add_argument("--smoke", action="store_true", help="tiny problem, 2 generations, one seed, no JSON")
    args = ap.parse_args(argv)
    sets = args.set + (SMOKE if args.smoke else [])
    if args.smoke:
        args.seeds, args.generations = args.seeds[:1], 2
    try:
        import evosax  # noqa: F401
    except ImportError:
        print("error: this needs evosax: pip install evosax", file=sys.stderr)
        return 2
    cfg = config.validate(config.load_raw(args.config, sets), extra_sections=("tune",))
    problem = tuning.make_problem(cfg)
    s = problem.settings
    opts = dict(s.cmaes)
    dim = problem.n_params
    popsize = opts["popsize"] or default_popsize(dim)
    scales = initial_scales(problem)
    fitness, unravel = make_fitness(problem, {k: jnp.asarray(v, problem.dtype) for k, v in scales.items()})
    x0 = np.asarray(ravel_pytree(problem.initial_theta())[0])
    t0 = time.perf_counter()
    jax.block_until_ready(fitness(jnp.tile(jnp.asarray(x0, problem.dtype), (popsize, 1))))
    compile_s = time.perf_counter() - t0
    print(f"{dim} parameters, popsize {popsize} x batch {s.batch} = {popsize * s.batch} rollouts per generation, "
          f"{args.generations} generations, sigma0 {opts['sigma0']}; fitness compiled and run once in {compile_s:.1f} s",
          flush=True)
    gains_of = lambda x: problem.gains(unravel(jnp.asarray(x, problem.dtype)))
    start = score(problem, [gains_of(x0)])[0]
    runs = []
    for seed in args.seeds:
        for name, fn in (("cma", lambda: run_cma(problem, scales, args.generations, seed)),
                         ("evosax", lambda: run_evosax(problem, scales, args.generations, seed, popsize, opts["sigma0"]))):
            r = fn()
            held = score(problem, [gains_of(r["x"])])[0]
            per_joint = (np.asarray(start["mae_steady_deg_mean"]) / np.asarray(held["mae_steady_deg_mean"])
                         if np.isfinite(held["score"]) else np.zeros(len(held["mae_steady_deg_mean"])))
            r.update(method=name, seed=seed, held_out=held, x=np.asarray(r["x"]).tolist(),
                     ratio=start["score"] / held["score"] if np.isfinite(held["score"]) else 0.0,
                     ratio_per_joint=per_joint.tolist(), worse_joint_ratio=float(per_joint.min()))
            runs.append(r)
            print(f"  {name:7s} seed {seed}: best training loss {r['best_loss']:.4g}, held-out "
                  f"{held['n_ok']}/{held['n']} ok, x {r['worse_joint_ratio']:.2f} on the worse joint, {r['wall_s']:.1f} s", flush=True)
    print(f"\nstart: held-out score {start['score']:.3g} deg ({start['n_ok']}/{start['n']} ok)")
    print(f"{'method':8s} {'seed':>4s} {'train loss':>11s} {'held-out x':>11s} {'ok':>7s} {'wall (s)':>9s}")
    for r in runs:
        print(f"{r['method']:8s} {r['seed']:4d} {r['best_loss']:11.4g} {r['ratio']:11.2f} "
              f"{r['held_out']['n_ok']:>3d}/{r['held_out']['n']:<3d} {r['wall_s']:9.1f}")
    if not args.smoke:
        io.write_json(Path(args.json), {**io.provenance(problem.cfg, problem.cfg["run"]["seed"]), "args": vars(args),
                                        "load_note": args.load_note, "popsize": popsize, "dim": dim,
                                        "fitness_compile_s": compile_s, "start": start, "runs": runs})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
