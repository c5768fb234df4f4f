"""Cost of the monodromy of the paper's 2-DOF loop over one period of the reference (51)
(diffctrl.analysis.periodic_case: the reference alone, dt rounded to T/N, the disturbance off),
float64, forward mode: one jax.jacfwd of the step per step, d tangents (d = the state
dimension of diffctrl.linear.layout).

    python experiments/analysis_cost.py [--smoke] [--out experiments/results/analysis_cost/analysis_cost.json]

Prints one row per loop (observer discretization, dt, steps N, d, seconds with the compile and
seconds of a second, compiled call) and writes the rows with provenance.  ``--smoke``: a coarse
dt (5e-3 s: N = 2513 steps) and a 1 s start, for the test suite; it writes nothing unless --out is given.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import diffctrl  # noqa: E402,F401  (first: applies the default XLA flags)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from diffctrl import analysis, config, io, linear, stability  # noqa: E402

LOOPS = {  # name -> overrides of the paper case
    "implicit observer, Euler NDO (paper config)": [],
    "implicit observer, exact NDO (tune config)": ["observer.ndo_discretization='exact'"],
}


def measure(overrides: list[str]) -> dict:
    raw = config.load_raw(None, overrides)
    sim, start, N = analysis.periodic_case(raw)
    d = linear.layout(sim.loop, sim.params).dim
    t0 = time.perf_counter()
    fl = stability.monodromy(sim.loop, sim.params, start, N)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    stability.monodromy(sim.loop, sim.params, start, N)
    second = time.perf_counter() - t0
    return {"dt": sim.loop.config.dt, "steps": N, "start_step": start, "state_dim": d, "seconds_first": first,
            "seconds_compiled": second, "margin_step": fl.margin_step, "slowest_exponent": float(fl.exponents[0])}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--smoke", action="store_true", help="coarse dt, short start (seconds)")
    p.add_argument("--out", default=None, help="JSON of the rows (default experiments/results/analysis_cost/analysis_cost.json; "
                                                 "none with --smoke)")
    args = p.parse_args(argv)
    smoke = ["run.dt=5e-3", "run.steady_start=1.0"] if args.smoke else []
    loops = dict(list(LOOPS.items())[:1]) if args.smoke else LOOPS
    rows = []
    print(f"{'loop':46s}{'dt (s)':>12s}{'steps':>7s}{'d':>4s}{'s (1st)':>9s}{'s (2nd)':>9s}{'margin/step':>13s}")
    for name, over in loops.items():
        r = {"loop": name, **measure(over + smoke)}
        rows.append(r)
        print(f"{name:46s}{r['dt']:12.6g}{r['steps']:7d}{r['state_dim']:4d}{r['seconds_first']:9.2f}"
              f"{r['seconds_compiled']:9.2f}{r['margin_step']:13.5f}")
    out = args.out or (None if args.smoke else "experiments/results/analysis_cost/analysis_cost.json")
    if out:
        io.write_json(out, io.to_jsonable({"rows": rows, "smoke": args.smoke, **io.provenance({}, 0)}))
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
