"""Issue 15's 2-DOF target with the peak-torque condition: a table of `diffctrl tune` runs (the
default config with --set overrides, one run folder each) against the three conditions on the
held-out set: mean steady MAE >= 10x below the paper gains' on both joints, 16/16 ok, and the
held-out max steady commanded torque per joint (``held_out.tau_cmd_peak_steady_max``, the
statistic `diffctrl tune` prints) <= the paper gains' on the same rollouts.

    diffctrl tune --config diffctrl/configs/tune_two_link.toml --out /tmp/pk/NAME --no-progress --set ...
    PYTHONPATH=. python experiments/tune_limits.py NAME=/tmp/pk/NAME ... [--out experiments/results/tune_limits/tune_limits.json]

Reads each folder's result.json and history.json (run.json for the overrides); prints a markdown
table and writes the rows as JSON (atomically).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from diffctrl import io

ROOT = Path(__file__).resolve().parents[1]


def row(name: str, folder: Path) -> dict:
    r = io.read_json(folder / "result.json")
    h = io.read_json(folder / "history.json")
    b, a = r["before"]["held_out"], r["after"]["held_out"]
    mb, ma = np.asarray(b["mae_steady_deg_mean"]), np.asarray(a["mae_steady_deg_mean"])
    pb, pa = np.asarray(b["tau_cmd_peak_steady_max"]), np.asarray(a["tau_cmd_peak_steady_max"])
    ratio = mb / ma
    out = {
        "name": name, "folder": str(folder), "command": r.get("command"), "method": r["method"],
        "rollouts": r["rollouts"], "tuner_wall_s": h["rows"]["wall"][-1], "selected_step": r["selected_step"],
        "backtracked": r["backtracked_steps"], "ratio": ratio.tolist(),
        "mae_paper_deg": mb.tolist(), "mae_tuned_deg": ma.tolist(), "n_ok": a["n_ok"], "n": a["n"],
        "peak_paper": pb.tolist(), "peak_tuned": pa.tolist(), "peak_change": (pa / pb - 1).tolist(),
        "tuned_gains": r["tuned_gains"],
    }
    out["met"] = {"ratio": bool(np.all(ratio >= 10)), "ok": a["n_ok"] == a["n"], "peak": bool(np.all(pa <= pb))}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=FOLDER")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "tune_limits/tune_limits.json"))
    args = ap.parse_args()
    rows = []
    for spec in args.runs:
        name, _, folder = spec.partition("=")
        if not folder:
            raise SystemExit(f"error: runs: expected NAME=FOLDER, got {spec!r}")
        rows.append(row(name, Path(folder)))
    print("| run | method | training rollouts | tuner wall (s) | × below paper j1 / j2 | ok | "
          "held-out max steady τ_cmd j1 / j2 (N·m) | vs paper | all met |")
    print("|---|---|---|---|---|---|---|---|---|")
    for x in rows:
        ch = " / ".join(f"{100 * c:+.2f} %" for c in x["peak_change"])
        print(f"| {x['name']} | {x['method']} | {x['rollouts']:,} | {x['tuner_wall_s']:.0f} | "
              f"{x['ratio'][0]:.2f}× / {x['ratio'][1]:.2f}× | {x['n_ok']} / {x['n']} | "
              f"{x['peak_tuned'][0]:.4f} / {x['peak_tuned'][1]:.4f} | {ch} | {'yes' if all(x['met'].values()) else 'no'} |")
    if rows:
        print(f"paper gains: held-out mean steady MAE {rows[0]['mae_paper_deg'][0]:.5f} / "
              f"{rows[0]['mae_paper_deg'][1]:.5f} deg, max steady τ_cmd {rows[0]['peak_paper'][0]:.4f} / "
              f"{rows[0]['peak_paper'][1]:.4f} N·m")
    io.write_json(args.out, {"rows": rows, "provenance": io.provenance(None, None)})


if __name__ == "__main__":
    main()
