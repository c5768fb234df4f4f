"""What sets the JAKA's floor at 100 Hz control / 20 Hz sampling (issue 27, targets): the steady
mean |e| per joint of a config (default diffctrl/configs/jaka_paper_kf.toml, the Kalman observer)
with each cause switched off in turn, and all of them at once.

Rows (overrides of the config; each one rollout of 20 s as `diffctrl reproduce` runs it, t >= 5 s):

* ``config``: as packaged;
* ``sampling``: true positions every control step (``run.sample_every = 1``; the Kalman gain is
  then the DARE's for the control period);
* ``delay``: the loop has none to remove (``run.delay = 0``, the estimate at t_k regulated against
  x_d(t_k)); the row adds one period (``run.delay = 1``) to show what it would cost;
* ``control_1khz``: the 100 Hz zero-order hold of the torque removed (control at 1 kHz, physics
  1 ms, sampling still 20 Hz: ``sample_every = 50``);
* ``disturbance``: the disturbance exactly known, i.e. absent (``disturbance.amplitude = 0``: a
  known disturbance compensated exactly through the exactly inverted actuator is the same loop);
* ``model``: the exact model (``plant.mass_error = inertia_error = 0``, no friction: the nominal
  model has none);
* ``masses``, ``friction``, ``coulomb``: the two parts of ``model`` alone (the Coulomb term alone);
* ``none``: all of sampling, disturbance and model off (what the controller leaves at 100 Hz).

The share of a cause on a joint is (config − row) / config.

    PYTHONPATH=. python experiments/jaka_causes.py [--config jaka_paper_kf.toml] [--rows NAME,...]
        [--set KEY=VALUE ...] [--out experiments/results/jaka_causes/NAME.json]
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from diffctrl import xla_flags

xla_flags.apply_defaults()

import numpy as np  # noqa: E402

from diffctrl import config, io, runner  # noqa: E402
from diffctrl.plants.mjx_arm import rate_overrides  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLING = ["run.sample_every=1"]
DISTURBANCE = ["disturbance.amplitude=0.0"]
MASSES = ["plant.mass_error=0.0", "plant.inertia_error=0.0"]
FRICTION = ["plant.viscous=0.0", "plant.coulomb=0.0"]
MODEL = MASSES + FRICTION
ROWS = {
    "config": [],
    "sampling": SAMPLING,
    "delay": ["run.delay=1"],
    "control_1khz": rate_overrides(1000, 20)[:3],
    "disturbance": DISTURBANCE,
    "model": MODEL,
    "masses": MASSES,
    "friction": FRICTION,
    "coulomb": ["plant.coulomb=0.0"],
    "none": SAMPLING + DISTURBANCE + MODEL,
}


def run_row(path, overrides: list[str]) -> dict:
    sim = config.load(path, overrides)
    t0 = time.perf_counter()
    m = runner.run(sim).metrics
    return {"overrides": overrides, "status": int(m["status"]), "mae_steady_deg": np.asarray(m["mae_steady_deg"]).tolist(),
            "wall_s": time.perf_counter() - t0}


def fmt(v):
    return " ".join(f"{x:7.4f}" if (x is not None and math.isfinite(x) and abs(x) < 1e3) else "  (div)" for x in v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="jaka_paper_kf.toml", help="a packaged config name or a path")
    ap.add_argument("--rows", default=",".join(ROWS), help="comma-separated row names: " + ", ".join(ROWS))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an override of every row")
    ap.add_argument("--out", default=None, help="default experiments/results/jaka_causes/<config stem>.json")
    args = ap.parse_args()
    path = Path(args.config) if Path(args.config).is_file() else config.packaged_config(args.config)
    out = args.out or str(ROOT / "experiments/results/jaka_causes" / f"{path.stem}.json")
    rows = {}
    for name in args.rows.split(","):
        r = run_row(path, args.set + ROWS[name])
        rows[name] = r
        print(f"{name:14s} {'ok' if r['status'] == 0 else 'FAIL':4s} {fmt(r['mae_steady_deg'])}  ({r['wall_s']:.0f} s)",
              flush=True)
    if "config" in rows:
        base = np.asarray(rows["config"]["mae_steady_deg"])
        worst = int(np.argmax(base))
        print(f"share of each cause on the worse joint q{worst + 1} ({base[worst]:.4f} deg):")
        for name, r in rows.items():
            if name != "config":
                r["share"] = ((base - np.asarray(r["mae_steady_deg"])) / base).tolist()
                print(f"  {name:14s} {r['share'][worst]:+.2f}")
    io.write_json(out, {"config": str(path.name), "rows": rows, "common_overrides": args.set,
                        "provenance": io.provenance(config.load(path, args.set).config, 0)})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
