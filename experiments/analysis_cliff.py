"""Finite-time Lyapunov exponents along the two start-up cliffs of the paper's 2-DOF case
(docs/analysis.md): observer.ndo_c2 and controller.K scaled from the paper values, the full
case (disturbance (48), 2 rad start-up, dt = 2e-3), float64.  Per value: the exponent of the
start-up window (steps 0-1000) and of the steady window (steps 2500-7500) by
diffctrl.stability.lyapunov_exponent, beside the rollout's status and steady MAE.

    python experiments/analysis_cliff.py [--out experiments/results/analysis_cliff/analysis_cliff.json]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import diffctrl  # noqa: E402,F401  (first: applies the default XLA flags)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from diffctrl import config, io, metrics, runner, stability  # noqa: E402

SLICES = {"observer.ndo_c2": (1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0), "controller.K": (2.0, 4.0, 5.0, 6.0, 7.0, 8.0)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="experiments/results/analysis_cliff/analysis_cliff.json")
    args = p.parse_args(argv)
    sim = config.load(None, ["run.dtype=float64"])
    rows = []
    print(f"{'gain':18s}{'x':>6s}{'start-up 1/s':>14s}{'steady 1/s':>12s}  status              steady MAE (deg)")
    for field, factors in SLICES.items():
        build = config.param_builder(sim.config, [field])
        base = np.asarray(config.get_field(sim.config, field), np.float64)
        up = jax.jit(lambda v: stability.lyapunov_exponent(sim.loop, build({field: v}), 0, 1000, warmup=0))
        steady = jax.jit(lambda v: stability.lyapunov_exponent(sim.loop, build({field: v}), 2500, 5000))
        for x in factors:
            m = runner.run(sim._replace(params=build({field: base * x}))).metrics
            r = {"field": field, "factor": x, "startup": float(up(base * x)), "steady": float(steady(base * x)),
                 "status": metrics.STATUS_NAMES[int(m["status"])], "mae_steady_deg": np.asarray(m["mae_steady_deg"])}
            rows.append(r)
            print(f"{field:18s}{x:6g}{r['startup']:14.3f}{r['steady']:12.3f}  {r['status']:18s}  "
                  f"{np.round(r['mae_steady_deg'], 4).tolist()}", flush=True)
    io.write_json(args.out, io.to_jsonable({"rows": rows, **io.provenance(sim.config, sim.seed)}))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
