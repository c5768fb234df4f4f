"""Closed-loop env-steps/s of the 2-DOF paper case on this machine, against plain NumPy.

    python experiments/bench_two_link.py [--steps 2000] [--batches 1,8,64,512,1024,4096,8192]
    python experiments/bench_two_link.py --set "observer.discretization='explicit'" --set run.dt=1e-4
    python experiments/bench_two_link.py --steps 1000 --batches 1,64,1024,4096 --repeat 2 --table3
    python experiments/bench_two_link.py --smoke --table3          # seconds: tiny sizes, no file

Measures, in one run: the JAX closed loop (metrics-only, jit + vmap) for each batch size
(compile excluded, best of --repeat), one NumPy rollout stepped in a Python loop, and a NumPy
time loop vectorised over a batch of 1024.  The loop timed is the config's (``--config``, default
the packaged paper case, with ``--set``): its observer and run.dt, ``--steps`` control steps per
rollout (run.horizon = steps x run.dt); the NumPy loop (diffctrl.numpy_loop) runs the explicit
observer at the same run.dt.  Both loops are printed and written to the JSON with a table of both
ratios (default experiments/results/bench_two_link/bench_two_link.json).

``--table3`` adds, in the same run, simulated seconds per wall second at Table 3's accuracy: the
JAX loop above (the packaged case: implicit observer, dt = 2e-3, within 2 % of Table 3's record)
against the paper-style NumPy loop at the step its explicit observer needs for that accuracy,
``--numpy-set run.dt=1e-4`` by default (docs/observer.md "Paper case steady MAE", docs/paper-notes.md
"Time step [11]"), one rollout and the vectorised batch; each loop's observer, dt and steps are
read from its config and printed.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()  # first, before jax is imported: the CLI's XLA flags

import jax  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config  # noqa: E402
from diffctrl import io, numpy_loop, runner  # noqa: E402


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None, help="the config whose loop is timed (default: the packaged paper case)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config field, e.g. --set run.dt=1e-4 (repeatable)")
    ap.add_argument("--steps", type=int, default=2000, help="control steps per rollout at the config's run.dt")
    ap.add_argument("--batches", default="1,8,64,512,1024,4096,8192")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--numpy-batch", type=int, default=1024)
    ap.add_argument("--out", default=None,
                    help="JSON written (default experiments/results/bench_two_link/bench_two_link.json; --smoke: none)")
    ap.add_argument("--table3", action="store_true",
                    help="add simulated s per wall s at Table 3's accuracy: the NumPy loop at --numpy-set's step too")
    ap.add_argument("--numpy-set", action="append", default=None, metavar="KEY=VALUE",
                    help="with --table3: overrides of the NumPy loop's config on top of --set "
                         "(default run.dt=1e-4, the explicit observer's Table-3 step)")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (20 steps, batches 1 and 4, repeat 1): the test's")
    args = ap.parse_args()
    if args.smoke:
        args.steps, args.batches, args.repeat, args.numpy_batch = 20, "1,4", 1, 4
    if args.out is None and not args.smoke:
        args.out = str(Path(__file__).parent / "results" / "bench_two_link" / "bench_two_link.json")
    np_floor = 20 if args.smoke else 200  # NumPy steps timed at least (one rollout)
    batches = [int(b) for b in args.batches.split(",")]
    dt = config.load(args.config, args.set).config["run"]["dt"]
    sim = config.load(args.config, [*args.set, f"run.horizon={args.steps * dt!r}", "run.steady_start=0.0",
                                    "run.save_every=1"])
    lc, obs = sim.loop.config, sim.config["observer"]["discretization"]
    steps, dt = lc.n_steps, lc.dt  # what the rollout runs, read back from the built loop
    loop = {"config": args.config or "two_link_paper.toml (packaged)", "set": args.set, "observer": obs,
            "dt": dt, "steps": steps, "dtype": sim.config["run"]["dtype"]}
    print(f"JAX loop: {loop['config']}{''.join(' --set ' + x for x in args.set)}: observer {obs}, dt = {dt:g} s, "
          f"{steps} steps per rollout, {loop['dtype']}", flush=True)
    fn = runner.jitted_batch(sim.loop)

    rows = []
    for B in batches:
        params = jax.tree.map(lambda x: np.broadcast_to(x, (B,) + np.shape(x)), sim.params)
        keys = jax.random.split(jax.random.PRNGKey(0), B)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, keys))
        compile_s = time.perf_counter() - t0
        sec = best_of(lambda: jax.block_until_ready(fn(params, keys)), args.repeat)
        rows.append({"batch": B, "seconds": sec, "env_steps_per_s": B * steps / sec,
                     "first_call_s": compile_s})
        print(f"jax batch {B:6d}: {B * steps / sec:12.4g} env-steps/s", flush=True)

    P = numpy_loop.Paper(sim.config)
    n_single = max(np_floor, steps // 4)
    numpy_side = {"observer": "explicit", "dt": P.dt, "steps_single": n_single,
                  "steps_batch": max(np_floor // 2, steps // 4)}
    print(f"NumPy loop: observer explicit (the one diffctrl.numpy_loop implements), dt = {P.dt:g} s, {n_single} steps "
          f"(one rollout), {numpy_side['steps_batch']} steps (batch {args.numpy_batch})", flush=True)
    t_single = best_of(lambda: numpy_loop.run(P, 1, n_single), 1)
    np_single = n_single / t_single
    n_vec = numpy_side["steps_batch"]
    t_vec = best_of(lambda: numpy_loop.run(P, args.numpy_batch, n_vec), 1)
    np_vec = args.numpy_batch * n_vec / t_vec

    best = max(rows, key=lambda r: r["env_steps_per_s"])
    at_1024 = next((r for r in rows if r["batch"] == args.numpy_batch), None)
    result = {"machine": {"cpus": os.cpu_count(), "backend": jax.default_backend()},
              "steps_per_rollout": steps, "dt": dt, "loop": loop, "numpy_loop": numpy_side, "jax": rows,
              "numpy_single_env_steps_per_s": np_single,
              f"numpy_batch{args.numpy_batch}_env_steps_per_s": np_vec,
              "ratio_best_jax_vs_numpy_single": best["env_steps_per_s"] / np_single,
              "ratio_jax_vs_numpy_same_batch": (at_1024["env_steps_per_s"] / np_vec) if at_1024 else None,
              "versions": io.versions(), "provenance": io.provenance(sim.config, sim.seed)}
    if args.table3:
        result["table3"] = table3(args, sim, loop, rows, np_floor)
    if args.out:
        io.write_json(args.out, result)

    print(f"\n2-DOF closed loop, {steps} steps/rollout, dt = {dt:g} s, JAX observer {obs} (NumPy: explicit), "
          f"{os.cpu_count()} CPUs ({jax.default_backend()})")
    if obs != "explicit":
        print(f"note: the two loops differ in their observer ({obs} vs explicit); "
              "--set \"observer.discretization='explicit'\" times the same loop")
    print(f"{'implementation':34s}{'batch':>8s}{'env-steps/s':>14s}{'vs NumPy loop':>15s}{'vs NumPy vec':>14s}")
    print(f"{'NumPy, one rollout, Python loop':34s}{1:8d}{np_single:14.4g}{1.0:15.1f}{np_single / np_vec:14.3f}")
    print(f"{'NumPy, time loop over a batch':34s}{args.numpy_batch:8d}{np_vec:14.4g}{np_vec / np_single:15.1f}{1.0:14.3f}")
    for r in rows:
        print(f"{'JAX jit+vmap, metrics only':34s}{r['batch']:8d}{r['env_steps_per_s']:14.4g}"
              f"{r['env_steps_per_s'] / np_single:15.1f}{r['env_steps_per_s'] / np_vec:14.3f}")
    print(f"best JAX / NumPy single-rollout loop: {result['ratio_best_jax_vs_numpy_single']:.0f}x "
          f"(batch {best['batch']})")
    if at_1024:
        print(f"JAX / NumPy vectorised at batch {args.numpy_batch}: {result['ratio_jax_vs_numpy_same_batch']:.2f}x")
    if args.table3:
        print_table3(result["table3"])
    if args.out:
        print(f"wrote {args.out}")


def table3(args, sim, loop, rows, np_floor):
    """Simulated seconds per wall second, each loop at the step its Table-3 accuracy needs: the JAX
    rows above (their config's loop) and the NumPy loop on the same config with --numpy-set."""
    sets = args.numpy_set if args.numpy_set is not None else ["run.dt=1e-4"]
    cfg = config.load(args.config, [*args.set, *sets]).config
    P = numpy_loop.Paper(cfg)  # the explicit observer (the only one diffctrl.numpy_loop implements), cfg's run.dt
    n = np_floor if args.smoke else max(np_floor, int(round(0.05 / P.dt)))  # >= 0.05 simulated s: 500 steps at 1e-4
    n_vec = max(np_floor // 2, n // 5)
    print(f"\nTable-3 NumPy loop: {loop['config']}{''.join(' --set ' + x for x in [*args.set, *sets])}: "
          f"observer explicit, dt = {P.dt:g} s, {n} steps (one rollout), {n_vec} steps (batch {args.numpy_batch}), "
          f"float64", flush=True)
    t1 = best_of(lambda: numpy_loop.run(P, 1, n), 1)
    tv = best_of(lambda: numpy_loop.run(P, args.numpy_batch, n_vec), 1)
    jax_dt = loop["dt"]
    out = {"jax_loop": {k: loop[k] for k in ("observer", "dt", "steps", "dtype")},
           "numpy_loop": {"observer": "explicit", "set": sets, "dt": P.dt, "steps_single": n, "steps_batch": n_vec,
                          "dtype": "float64"},
           "numpy_single_sim_s_per_s": n * P.dt / t1,
           f"numpy_batch{args.numpy_batch}_sim_s_per_s": args.numpy_batch * n_vec * P.dt / tv,
           "jax": [{"batch": r["batch"], "sim_s_per_s": r["env_steps_per_s"] * jax_dt} for r in rows],
           "numpy_batch": args.numpy_batch,
           "basis": "docs/observer.md: implicit at dt = 2e-3 within 2 % of the explicit form at 1e-4 (Table 3's record)"}
    return out


def print_table3(t3):
    """Markdown rows for docs/performance.md: simulated s per wall s (summed over the batch)."""
    j, nl, B = t3["jax_loop"], t3["numpy_loop"], t3["numpy_batch"]
    single = t3["numpy_single_sim_s_per_s"]
    print(f"\nSimulated seconds per wall second at Table 3's accuracy (summed over the batch): "
          f"JAX {j['observer']} dt = {j['dt']:g} s ({j['dtype']}) against NumPy explicit dt = {nl['dt']:g} s")
    print("| loop | observer, dt | batch | simulated s / wall s | vs NumPy one rollout |")
    print("| --- | --- | ---: | ---: | ---: |")
    print(f"| NumPy, one rollout, Python loop | explicit, {nl['dt']:g} | 1 | {single:.3g} | 1 |")
    vec = t3[f"numpy_batch{B}_sim_s_per_s"]
    print(f"| NumPy, time loop over the batch | explicit, {nl['dt']:g} | {B} | {vec:.3g} | {vec / single:.3g} |")
    for r in t3["jax"]:
        print(f"| JAX jit + vmap, metrics only | {j['observer']}, {j['dt']:g} | {r['batch']} | {r['sim_s_per_s']:.3g} | "
              f"{r['sim_s_per_s'] / single:.3g} |")


if __name__ == "__main__":
    main()
