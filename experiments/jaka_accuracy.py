"""Per-joint tracking accuracy of the JAKA Zu 7 configs (paper section 4.2, Figure 9).

Runs diffctrl/configs/jaka_1khz.toml and diffctrl/configs/jaka_paper.toml (100 Hz control / 20 Hz sampling),
prints MAE per joint (whole run and steady window), status, peak torque against the effort
limits and the barrier ratio, writes a JSON of the numbers and the Figure 9 PNG of each.

    PYTHONPATH=. python3 experiments/jaka_accuracy.py
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()  # first, before jax is imported: the CLI's XLA flags

import jax  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core, io, metrics  # noqa: E402
from diffctrl.plots import jaka as plots_jaka  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"1kHz": ROOT / "diffctrl/configs/jaka_1khz.toml", "100Hz/20Hz": ROOT / "diffctrl/configs/jaka_paper.toml"}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "experiments/results/jaka_accuracy"), help="output folder")
    ap.add_argument("--set", action="append", default=[], help="config override key=value (both configs)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {}
    for name, path in CONFIGS.items():
        sim = config.load(path, args.set)
        t0 = time.perf_counter()
        res = jax.jit(lambda p: core.rollout(sim.loop, p, trajectory=True))(sim.params)
        m = jax.tree.map(np.asarray, res.metrics)
        wall = time.perf_counter() - t0
        traj = jax.tree.map(np.asarray, res.trajectory)
        png = plots_jaka.figure_9(traj, out / f"figure_9_{name.replace('/', '_')}.png")
        limits = np.asarray(sim.config["actuator"]["tau_max"])
        report[name] = {
            "config": str(path.relative_to(ROOT)), "status": metrics.STATUS_NAMES[int(m["status"])],
            "mae_deg": m["mae_deg"].tolist(), "mae_steady_deg": m["mae_steady_deg"].tolist(),
            "constraint_ratio": m["constraint_ratio"].tolist(), "tau_peak": m["tau_peak"].tolist(),
            "tau_limit": limits.tolist(), "sat_frac": m["sat_frac"].tolist(), "wall_s": wall,
            "figure": str(png),
        }
        with np.printoptions(precision=4, suppress=True, linewidth=120):
            print(f"== {name} ({path.name}), {wall:.1f} s incl. compile, status {report[name]['status']}")
            print("  MAE (deg)          ", m["mae_deg"])
            print(f"  MAE t>={sim.config['run']['steady_start']:g} s (deg)  ", m["mae_steady_deg"])
            print("  max|q|/k_a         ", m["constraint_ratio"])
            print("  peak |tau| (N.m)   ", m["tau_peak"], " limits", limits)
    report["provenance"] = io.provenance(None, None)  # each row names its config
    (out / "jaka_accuracy.json").write_text(json.dumps(io.to_jsonable(report), indent=2))
    print(f"wrote {out / 'jaka_accuracy.json'}")


if __name__ == "__main__":
    main()
