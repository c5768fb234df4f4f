"""JAKA Zu 7 closed loop on CPU: first-compile time and env-steps/s against batch size.

One env-step is one control step of the whole loop (observer, BLF controller, actuator and
``substeps`` MJX physics steps) for one scenario.  Batches vmap over scenarios (true-plant mass
error and controller gain drawn per member).  The first compile is measured first, in a fresh
process, before anything else is traced.

    PYTHONPATH=. python3 experiments/bench_jaka.py

Writes a table to stdout and JSON to experiments/results/bench_jaka/bench_jaka.json (or --out).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()  # first, before jax is imported: the CLI's XLA flags

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core, io  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "diffctrl/configs/jaka_1khz.toml"))
    ap.add_argument("--horizon", type=float, default=0.1, help="simulated seconds per rollout")
    ap.add_argument("--batches", default="1,4,16,64,256,1024")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per batch (best is reported)")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/bench_jaka/bench_jaka.json"))
    args = ap.parse_args()

    cfg = config.validate(config.load_raw(args.config, [f"run.horizon={args.horizon}", "run.steady_start=0.0",
                                                         "run.save_every=1"]))
    loop = config.build_loop(cfg)
    n_steps = loop.config.n_steps
    make = config.param_builder(cfg, ["plant.mass_error", "controller.k1"])
    k1 = float(cfg["controller"]["k1"][0])

    def rollout(v):
        return core.rollout(loop, make(v)).metrics["mae_deg"]

    def scenarios(b):
        rng = np.random.default_rng(0)
        return {"plant.mass_error": jnp.asarray(rng.uniform(-0.2, 0.2, b), jnp.float32),
                "controller.k1": jnp.asarray(k1 * rng.uniform(0.8, 1.2, b), jnp.float32)}

    single = {k: v[0] for k, v in scenarios(1).items()}
    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(single).compile()
    first_compile = time.perf_counter() - t0
    jax.block_until_ready(compiled(single))
    print(f"first compile of the closed-loop rollout ({Path(args.config).name}, {n_steps} steps): "
          f"{first_compile:.1f} s")

    rows = []
    for b in (int(x) for x in args.batches.split(",")):
        vals = scenarios(b)
        t0 = time.perf_counter()
        run = jax.jit(jax.vmap(rollout)).lower(vals).compile()
        compile_s = time.perf_counter() - t0
        out = jax.block_until_ready(run(vals))  # warm-up
        assert np.all(np.isfinite(np.asarray(out))), f"non-finite rollout at batch {b}"
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run(vals))
            times.append(time.perf_counter() - t0)
        best = min(times)
        rows.append({"batch": b, "compile_s": compile_s, "run_s": best, "steps_per_s": b * n_steps / best})
        print(f"  batch {b:5d}: compile {compile_s:6.1f} s, run {best:7.3f} s, "
              f"{rows[-1]['steps_per_s']:10.0f} env-steps/s")

    print("\n| batch | env-steps/s | run (s) | compile (s) |\n|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['batch']} | {r['steps_per_s']:.0f} | {r['run_s']:.3f} | {r['compile_s']:.1f} |")
    result = {
        "config": os.path.relpath(args.config, ROOT), "dt": loop.config.dt,
        "substeps": cfg["run"]["substeps"], "n_steps": n_steps, "first_compile_s": first_compile, "rows": rows,
        "machine": {"cpu_count": os.cpu_count(), "load_avg_at_end": os.getloadavg(), "platform": platform.platform(),
                    "jax": jax.__version__, "backend": jax.default_backend(),
                    "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")},
        "provenance": io.provenance(cfg, cfg["run"]["seed"]),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
