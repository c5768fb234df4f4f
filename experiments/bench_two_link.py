"""Closed-loop env-steps/s of the 2-DOF paper case on this machine, against plain NumPy.

    python experiments/bench_two_link.py [--steps 2000] [--batches 1,8,64,512,1024,4096,8192]
    python experiments/bench_two_link.py --set "observer.discretization='explicit'" --set run.dt=1e-4

Measures, in one run: the JAX closed loop (metrics-only, jit + vmap) for each batch size
(compile excluded, best of --repeat), one NumPy rollout stepped in a Python loop, and a NumPy
time loop vectorised over a batch of 1024.  The loop timed is the config's (``--config``, default
the packaged paper case, with ``--set``): its observer and run.dt, ``--steps`` control steps per
rollout (run.horizon = steps x run.dt); the NumPy loop (diffctrl.numpy_loop) runs the explicit
observer at the same run.dt.  Both loops are printed and written to the JSON with a table of both
ratios (default experiments/results/bench_two_link/bench_two_link.json).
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
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_two_link" / "bench_two_link.json"))
    args = ap.parse_args()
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
    n_single = max(200, steps // 4)
    numpy_side = {"observer": "explicit", "dt": P.dt, "steps_single": n_single, "steps_batch": max(100, steps // 4)}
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
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
