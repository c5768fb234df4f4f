"""Long-time accuracy of the loop clock: steady MAE late in time, float32 against float64.

The run starts at step k0 = t0/dt (``LoopConfig.k0``: the plant starts from its initial state at
t0), so a window late in time is cheap to reach.  Before diffctrl.timebase, float32 time
``(k dt).astype(float32)`` gave 0.0214/0.0122° over [16000, 16400] s against 0.0094/0.0073° in
float64 (issue 14, full 16 400 s runs).

    python experiments/long_time.py                       # window [16000, 16400] s, dt = 1e-4
    python experiments/long_time.py --t0 15990 --horizon 20 --dt 1e-3
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import diffctrl  # noqa: F401
import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from diffctrl import config, core  # noqa: E402


def steady_mae(dtype: str, t0: float, horizon: float, steady: float, dt: float, extra=()):
    sim = config.load(None, [f"run.horizon={horizon}", f"run.dt={dt}", f"run.steady_start={steady}",
                             "run.save_every=1", f"run.dtype='{dtype}'", *extra])
    k0 = int(round(t0 / dt))
    loop = sim.loop._replace(config=dataclasses.replace(sim.loop.config, k0=k0))
    tic = time.perf_counter()
    m = jax.jit(lambda p: core.rollout(loop, p).metrics)(sim.params)
    mae = np.asarray(m["mae_steady_deg"])
    return mae, int(m["status"]), time.perf_counter() - tic


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t0", type=float, default=15990.0)
    ap.add_argument("--horizon", type=float, default=410.0)
    ap.add_argument("--steady", type=float, default=10.0, help="window start after t0 (s)")
    ap.add_argument("--dt", type=float, default=1e-4)
    ap.add_argument("--set", action="append", default=[], help="extra config override")
    a = ap.parse_args()
    print(f"window [{a.t0 + a.steady:g}, {a.t0 + a.horizon:g}] s, dt = {a.dt:g}")
    print(f"{'dtype':8s} {'MAE j1 (deg)':>13s} {'MAE j2 (deg)':>13s} {'status':>6s} {'wall (s)':>9s}")
    res = {}
    for dtype in ("float32", "float64"):
        mae, st, wall = steady_mae(dtype, a.t0, a.horizon, a.steady, a.dt, a.set)
        res[dtype] = mae
        print(f"{dtype:8s} {mae[0]:13.5f} {mae[1]:13.5f} {st:6d} {wall:9.1f}")
    rel = np.abs(res["float32"] / res["float64"] - 1.0)
    print(f"float32 / float64 - 1: {rel[0]:+.3%} / {rel[1]:+.3%}")


if __name__ == "__main__":
    main()
