"""The JAKA at the paper's rates under each timing model (issue 27, item 1): steady mean |e| per
joint of diffctrl/configs/jaka_paper.toml (100 Hz control, 20 Hz sampling, 20 s, t >= 5 s) with
the loop's timing and observer switched per row, and, where a row diverges, when each joint's
error first exceeds 1 and 10 deg (which joint goes first).

Each row is one rollout with its trajectory recorded, as `diffctrl reproduce jaka --set ...`
runs it (float32; the 20 Hz loop's per-joint figures move by up to ~20 % with rounding alone,
docs/jaka.md).

    PYTHONPATH=. python experiments/jaka_timing.py [--rows NAME,...] [--out experiments/results/jaka_timing/jaka_timing.json]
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

ROOT = Path(__file__).resolve().parents[1]
RECORD = ["run.reference_time='sample'"]  # the timing the JAKA configs had before issue 27
ROWS = {  # name -> overrides of jaka_paper.toml
    "record": RECORD,
    "consistent": ["run.reference_time='estimate'"],  # the prediction for t_k+1 against x_d(t_k+1)
    "aligned": RECORD + ["observer.aligned=true"],  # the explicit observer's a-priori estimate for t_k
    "delay1": ["run.delay=1", "run.reference_time='estimate'"],  # one period of computation delay
    "implicit_record": RECORD + ["observer.discretization='implicit'"],
    "implicit_consistent": ["run.reference_time='estimate'", "observer.discretization='implicit'"],
    "implicit_aligned": ["observer.discretization='implicit'", "observer.aligned=true"],
}
ONSET_DEG = (1.0, 10.0)


def run_row(overrides: list[str]) -> dict:
    sim = config.load(config.packaged_config("jaka_paper.toml"), overrides)
    t0 = time.perf_counter()
    res = runner.run(sim, trajectory=True)
    wall = time.perf_counter() - t0
    m, tr = res.metrics, res.trajectory
    e = np.degrees(np.asarray(tr.q) - np.asarray(tr.xd))
    t = np.asarray(tr.t)
    onset = {}
    for lim in ONSET_DEG:
        bad = ~(np.abs(e) <= lim)  # NaN counts as past it
        onset[f"{lim:g}"] = [float(t[np.argmax(bad[:, j])]) if bad[:, j].any() else None for j in range(e.shape[1])]
    return {"overrides": overrides, "status": int(m["status"]),
            "mae_steady_deg": np.asarray(m["mae_steady_deg"]).tolist(), "mae_deg": np.asarray(m["mae_deg"]).tolist(),
            "tau_peak": np.asarray(m["tau_peak"]).tolist(), "onset_s": onset,
            "timing": {k: sim.config["run"][k] for k in ("delay", "reference_time")},
            "observer": {k: sim.config["observer"][k] for k in ("discretization", "aligned")}, "wall_s": wall}


def fmt(v):
    return " ".join(f"{x:7.4f}" if (x is not None and math.isfinite(x) and abs(x) < 1e3) else "  (div)" for x in v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default=",".join(ROWS), help="comma-separated row names")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/jaka_timing/jaka_timing.json"))
    args = ap.parse_args()
    rows = {}
    for name in args.rows.split(","):
        r = run_row(ROWS[name])
        rows[name] = r
        onset = "".join(f"  |e| > {lim} deg first at t = " + " ".join("—" if x is None else f"{x:.2f}" for x in ts)
                        for lim, ts in r["onset_s"].items())
        print(f"{name:20s} {'ok' if r['status'] == 0 else 'FAIL':4s} {fmt(r['mae_steady_deg'])}  ({r['wall_s']:.0f} s){onset}",
              flush=True)
    io.write_json(args.out, {"rows": rows, "onset_deg": ONSET_DEG,
                             "provenance": io.provenance(config.load(config.packaged_config("jaka_paper.toml")).config, 0)})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
