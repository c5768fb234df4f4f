"""CMA-ES tuning of the JAKA Zu 7 gains at the paper's rates, on the exact evaluation loop.

The gradient tuner (`diffctrl tune --config tune_jaka.toml`) trains the explicit observer on its
smoothed form, and compiling its forward-mode step through MJX takes minutes on 2 CPU cores;
this script searches the same fields with CMA-ES (the `cma` package) on the loop `diffctrl
reproduce jaka` evaluates (sign-driven observer, 100 Hz control, 20 Hz sampling): every
generation is one vmapped batch of (candidates x training scenarios) rollouts of `tune.run`'s
horizon.  Scenarios, their seeds and the held-out set are those of `tuning.make_problem`
(tune.vary of the config); the held-out evaluation uses the config's own 20 s run.

Search space: log of every tuned field; a per-joint vector field (controller.K) one log per joint,
the others one shared value.  Loss of a candidate: mean over the training scenarios of
mean_j(MAE_steady_j / MAE0_j) + chatter_weight x chatter / chatter0 + 10 x failed fraction
(MAE0, chatter0: the config's gains on the same scenarios), so every joint counts alike.

    PYTHONPATH=. python experiments/jaka_tune.py [--config tune_jaka.toml] [--gens 20] [--popsize 16]
        [--set observer.discretization=\\"implicit\\"] [--out experiments/results/jaka_tune/jaka_tune.json]
"""
from __future__ import annotations

import argparse
import copy
import math
import time
from pathlib import Path

from diffctrl import xla_flags

xla_flags.apply_defaults()

import cma  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core, io, scenarios  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("observer.l1", "observer.l2", "observer.l3", "observer.lipschitz", "observer.ndo_c1",
          "observer.ndo_c2", "controller.k1", "controller.K")
PER_JOINT = ("controller.K",)


def exact_train_loop(problem):
    """The tuning rollouts' config (tune.run) with the observer as evaluated (no smoothing)."""
    raw = copy.deepcopy(problem.cfg)
    raw["run"].update(dict(problem.settings.run))
    cfg = config.validate(raw)
    return cfg, config.build_loop(scenarios.static_config(cfg, problem.spec))


class Space:
    """x (unconstrained, log gains) <-> {path: value} for FIELDS."""

    def __init__(self, cfg, fields=FIELDS):
        self.fields, self.cfg = fields, cfg
        self.sizes = {f: (len(cfg["plant"]["q0"]) if f in PER_JOINT else 1) for f in fields}

    def x0(self, gains=None):
        out = []
        for f in self.fields:
            v = np.asarray(config.get_field(self.cfg, f) if gains is None else gains[f], np.float64).reshape(-1)
            out.append(np.log(v if self.sizes[f] > 1 else v[:1]))
        return np.concatenate(out)

    def gains(self, x):
        out, i = {}, 0
        for f in self.fields:
            n = self.sizes[f]
            v = np.exp(np.asarray(x[i:i + n], np.float64))
            out[f] = v.tolist() if n > 1 else float(v[0])
            i += n
        return out

    def arrays(self, xs):
        """(P, dim) -> {path: (P,) or (P, n)} float arrays (for vmap)."""
        out, i = {}, 0
        for f in self.fields:
            n = self.sizes[f]
            v = np.exp(np.asarray(xs[:, i:i + n]))
            out[f] = v if n > 1 else v[:, 0]
            i += n
        return out


def batched_metrics(cfg, loop, spec, fields, dtype):
    """jit(f(gains (P, ...), scenario values (B, ...), keys (B, 2))) -> metrics (P, B, ...)."""
    build = config.param_builder(cfg, list(spec.paths) + list(fields))
    one = lambda g, v, k: core.rollout(loop, build({**v, **g}), k).metrics
    over_s = jax.vmap(one, in_axes=(None, 0, 0))
    f = jax.vmap(over_s, in_axes=(0, None, None))
    return jax.jit(lambda g, v, k: f({p: jnp.asarray(a, dtype) for p, a in g.items()}, v, k))


def summarise(m):
    m = {k: np.asarray(v) for k, v in m.items()}
    ok = (m["status"] == 0) & np.all(np.isfinite(m["mae_steady_deg"]), axis=-1)
    return m, ok


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="tune_jaka.toml")
    ap.add_argument("--set", action="append", default=[], help="config override key=value")
    ap.add_argument("--gens", type=int, default=20)
    ap.add_argument("--popsize", type=int, default=16)
    ap.add_argument("--sigma", type=float, default=0.3, help="initial step in log-gain")
    ap.add_argument("--chatter", type=float, default=0.01, help="weight of the normalised chatter")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "experiments/results/jaka_tune/jaka_tune.json"))
    args = ap.parse_args()

    cfg = config.validate(config.load_raw_for_cli(args.config, args.set), extra_sections=("tune",))
    problem = tuning.make_problem(cfg)
    cfg_t, loop_t = exact_train_loop(problem)
    space = Space(problem.cfg)
    f_train = batched_metrics(cfg_t, loop_t, problem.spec, FIELDS, problem.dtype)
    vals, keys = problem.sets["train"]

    t0 = time.perf_counter()
    x0 = space.x0()
    m0, ok0 = summarise(f_train(space.arrays(x0[None]), vals, keys))
    if not ok0.all():
        print(f"warning: the config's gains fail on {int((~ok0).sum())} training scenarios")
    mae0 = np.where(ok0[0][:, None], m0["mae_steady_deg"][0], np.nan)
    mae0 = np.nanmean(mae0, axis=0) if ok0.any() else np.ones(len(space.cfg["plant"]["q0"]))
    ch0 = float(np.nanmean(np.where(ok0[0], m0["chatter"][0], np.nan))) if ok0.any() else 1.0
    print(f"compile + first batch {time.perf_counter() - t0:.1f} s; MAE0 (deg) {np.round(mae0, 4)}")

    def losses(xs):
        m, ok = summarise(f_train(space.arrays(np.asarray(xs)), vals, keys))
        rel = np.mean(m["mae_steady_deg"] / mae0, axis=-1) + args.chatter * m["chatter"] / ch0
        mean_ok = np.where(ok, rel, 0.0).sum(1) / np.maximum(ok.sum(1), 1)
        return mean_ok + 10.0 * (1.0 - ok.mean(1)), ok

    es = cma.CMAEvolutionStrategy(x0, args.sigma, {"popsize": args.popsize, "seed": args.seed, "verbose": -9})
    rows, best = [], (losses(x0[None])[0][0], x0)
    for g in range(args.gens):
        t1 = time.perf_counter()
        xs = es.ask()
        ls, ok = losses(np.stack(xs))
        es.tell(xs, ls.tolist())
        i = int(np.argmin(ls))
        if ls[i] < best[0]:
            best = (float(ls[i]), np.asarray(xs[i]))
        rows.append(dict(gen=g + 1, rollouts=(g + 1) * args.popsize * keys.shape[0], best=best[0],
                         gen_best=float(ls[i]), n_ok=int(ok[i].sum()), wall_s=time.perf_counter() - t1))
        print(f"gen {g + 1:3d}  best {best[0]:.4f}  gen-best {ls[i]:.4f}  ok {int(ok[i].sum())}/{ok.shape[1]}"
              f"  {rows[-1]['wall_s']:.1f} s", flush=True)
        io.write_json(args.out, {"config": args.config, "set": args.set, "rows": rows,
                                 "best_loss": best[0], "tuned_gains": space.gains(best[1])})

    # held-out scenarios on the full evaluation run (20 s), config gains vs tuned
    f_eval = batched_metrics(problem.cfg, problem.loop_eval, problem.spec, FIELDS, problem.dtype)
    ev, ek = problem.sets["eval"]
    xs = np.stack([x0, best[1]])
    me, oke = summarise(f_eval(space.arrays(xs), ev, ek))
    sim = config.load(config.packaged_config("jaka_paper.toml"), [o for o in args.set if not o.startswith("tune.")])
    build = config.param_builder(sim.config, list(FIELDS))
    nominal = [jax.tree.map(np.asarray, jax.jit(lambda g: core.rollout(sim.loop, build(g)).metrics)(
        {p: jnp.asarray(a[j], problem.dtype) for p, a in space.arrays(xs).items()})) for j in range(2)]
    report = {}
    for j, name in enumerate(("config", "tuned")):
        okj = oke[j]
        report[name] = {
            "gains": space.gains(xs[j]),
            "nominal_mae_steady_deg": nominal[j]["mae_steady_deg"].tolist(),
            "nominal_mae_deg": nominal[j]["mae_deg"].tolist(),
            "nominal_status": int(nominal[j]["status"]), "nominal_tau_peak": nominal[j]["tau_peak"].tolist(),
            "nominal_chatter": float(nominal[j]["chatter"]),
            "held_out_n_ok": f"{int(okj.sum())}/{okj.size}",
            "held_out_mae_steady_deg_mean": (me["mae_steady_deg"][j][okj].mean(0).tolist() if okj.any() else None),
            "held_out_mae_steady_deg_max": (me["mae_steady_deg"][j][okj].max(0).tolist() if okj.any() else None),
        }
        with np.printoptions(precision=4, suppress=True, linewidth=140):
            print(f"{name:7s} nominal MAE t>=5 s {nominal[j]['mae_steady_deg']}  status {int(nominal[j]['status'])}"
                  f"  held-out ok {report[name]['held_out_n_ok']}  mean {np.asarray(report[name]['held_out_mae_steady_deg_mean'])}")
    io.write_json(args.out, {"config": args.config, "set": args.set, "popsize": args.popsize, "gens": args.gens,
                             "sigma": args.sigma, "rows": rows, "best_loss": best[0],
                             "tuned_gains": space.gains(best[1]), "report": report,
                             "wall_s": time.perf_counter() - t0, "provenance": io.provenance(None, 0)})
    print(f"wrote {args.out}")
    return 0 if math.isfinite(best[0]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
