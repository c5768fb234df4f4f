"""Throughput and peak memory of `diffctrl sweep` against the number of devices.

    python experiments/bench_sweep.py --devices 1 2 4                    # forced CPU devices
    python experiments/bench_sweep.py --platform gpu --devices 1 8 --batch 4096 --n 1000000
    python experiments/bench_sweep.py --devices 2 --n 100000 --dt 1e-3   # the full-size run

Each device count runs in its own process (XLA_FLAGS=--xla_force_host_platform_device_count
must be set before jax is imported), through the whole job: sweeps.sweep into a fresh output
folder, with checkpoint chunks, summary and worst-case trajectories, then the job's figures
(diffctrl.jobs.sweep.figures; --no-plots skips them).  Reported:
compile time, run time of the chunks, rollouts/s and rollout steps/s over the chunks, the
total wall time, the process's peak resident memory, and the load average of the machine
(numbers taken on a shared machine are only as good as its load: ``--repeat R`` interleaves R
runs of every device count and the table shows the best and the median).  Prints a table,
writes JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from diffctrl import xla_flags

ROOT = Path(__file__).resolve().parents[1]


def child(args) -> dict:
    from diffctrl import sweep as sweeps
    from diffctrl import io
    from diffctrl.jobs import sweep as sweep_job

    overrides = [f"sweep.n={args.n}", f"sweep.batch={args.batch}", f"run.dt={args.dt}",
                 f"run.horizon={args.horizon}", f"run.steady_start={min(2.0, args.horizon / 2)}", *args.set]
    sw = sweeps.load(args.config, overrides)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp) / f"devices_{args.child}"
        draw = None if args.no_plots else lambda res, folder: sweep_job.figures(sw, res, folder)
        res = sweeps.sweep(sw, out, devices=args.child, progress=args.progress, figures=draw)  # as `diffctrl sweep`
    total = time.perf_counter() - t0
    t = res.timing
    steps = sw.sim.loop.config.n_steps  # the loop timed, read back from the built sweep
    return {"devices": t["devices"], "platform": t["platform"], "n": args.n, "batch": args.batch,
            "dt": sw.sim.loop.config.dt, "horizon": args.horizon, "steps": steps,
            "observer": sw.sim.config["observer"]["discretization"], "config": args.config, "compile_s": t["compile_s"], "run_s": t["run_s"],
            "rollouts_per_s": t["rollouts_per_s"], "steps_per_s": t["rollouts_per_s"] * steps,
            "total_s": total, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "load_avg_1min": [load0, os.getloadavg()[0]], "status": res.summary["status"],
            "versions": io.versions()}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--platform", choices=("cpu", "gpu"), default="cpu",
                   help="cpu: force N host devices; gpu: use the first N GPUs")
    p.add_argument("--config", default=str(ROOT / "diffctrl" / "configs" / "sweep_two_link.toml"))
    p.add_argument("--n", type=int, default=2048)
    p.add_argument("--batch", type=int, default=64, help="rollouts per device per call")
    p.add_argument("--dt", type=float, default=1e-4)
    p.add_argument("--horizon", type=float, default=5.0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", help="keep the sweep outputs here (default: a temporary folder)")
    p.add_argument("--repeat", type=int, default=1, help="interleaved runs per device count")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--progress", action="store_true")
    p.add_argument("--json", default=str(ROOT / "experiments" / "results" / "bench_sweep" / "bench_sweep.json"))
    p.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.out and args.repeat > 1:
        p.error("--out keeps one run per device count: use it with --repeat 1")
    if args.child is not None:
        print(json.dumps(child(args)))
        return

    rows = []
    for rep in range(args.repeat):
        for d in args.devices:
            flags = os.environ.get("XLA_FLAGS", xla_flags.default_flags())
            env = {**os.environ, "PYTHONPATH": str(ROOT)}
            if args.platform == "cpu":
                env.update(XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count={d}", JAX_PLATFORMS="cpu")
            else:
                env["XLA_FLAGS"] = flags
            cmd = [sys.executable, __file__, "--child", str(d), *sys.argv[1:]]
            out = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True, check=True).stdout
            rows.append(json.loads(out.strip().splitlines()[-1]))
            print(f"  run {rep + 1}: {d} device(s): {rows[-1]['rollouts_per_s']:.1f} rollouts/s "
                  f"(load {rows[-1]['load_avg_1min'][0]:.1f})", file=sys.stderr)

    r0 = rows[0]
    print(f"loop: {r0['config']}: observer {r0['observer']}, dt = {r0['dt']:g} s, {r0['steps']} steps per rollout")
    best = {d: max(r["rollouts_per_s"] for r in rows if r["devices"] == d) for d in args.devices}
    base = best[args.devices[0]] / args.devices[0]
    print(f"{'devices':>7} {'n':>8} {'steps':>6} {'runs':>4} {'compile s':>9} {'best r/s':>9} {'median r/s':>10} "
          f"{'Msteps/s':>8} {'speed-up':>8} {'total s':>8} {'peak MB':>8} {'load':>9}")
    for d in args.devices:
        rs = [r for r in rows if r["devices"] == d]
        b = max(rs, key=lambda r: r["rollouts_per_s"])
        loads = [x for r in rs for x in r["load_avg_1min"]]
        print(f"{d:>7} {b['n']:>8} {b['steps']:>6} {len(rs):>4} {b['compile_s']:>9.1f} {b['rollouts_per_s']:>9.1f} "
              f"{np.median([r['rollouts_per_s'] for r in rs]):>10.1f} {b['steps_per_s'] / 1e6:>8.2f} "
              f"{b['rollouts_per_s'] / base:>8.2f} {b['total_s']:>8.1f} {max(r['peak_rss_mb'] for r in rs):>8.0f} "
              f"{min(loads):>4.1f}-{max(loads):<4.1f}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    from diffctrl import provenance  # here: the parent imports no jax before its children ran
    Path(args.json).write_text(json.dumps({"argv": sys.argv[1:], "cpu_count": os.cpu_count(), "rows": rows,
                                           "provenance": provenance.provenance(None, None)}, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
