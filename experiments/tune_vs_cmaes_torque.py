"""Torque smoothness and peaks of the final gains of experiments/tune_vs_cmaes.py (so that no
tuner wins by chattering): held-out mean rms torque change per step in the steady window
(sqrt(chatter_steady), N·m) and the nominal peak commanded torque for t >= steady_start.

    PYTHONPATH=. python experiments/tune_vs_cmaes_torque.py [--tag NAME]
"""
from __future__ import annotations

import argparse
from pathlib import Path

from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from diffctrl import config, io  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    d = io.read_json(ROOT / "experiments" / "results" / "tune_vs_cmaes" / f"{args.tag or 'tune_vs_cmaes'}.json")
    raw = config.load_raw(config.packaged_config("tune_two_link.toml"), d["tune"])
    problem = tuning.make_problem(config.validate(raw, extra_sections=("tune",)))
    names = ["initial"] + list(d["runs"])
    gains = [tuning.gains_report(problem, problem.initial_theta())] + [d["runs"][m]["tuned"] for m in d["runs"]]
    res = tuning.evaluate(problem, gains, trajectory=True)
    print("| gains | held-out rms Δτ per step, steady (N·m) j-mean | held-out max steady MAE (deg) | "
          "nominal peak commanded |τ| t >= steady_start (N·m) |")
    print("|---|---|---|---|")
    out = {}
    for n, r in zip(names, res):
        rep = tuning.report(problem, r)
        h = {k: np.asarray(v) for k, v in r["held_out"].items()}
        rms = float(np.sqrt(h["chatter_steady"]).mean())
        worst = np.asarray(rep["held_out"]["mae_steady_deg_max"])
        peak = rep["nominal_tau_cmd_peak_steady_sampled"]
        out[n] = dict(rms_dtau_steady=rms, mae_steady_deg_max=worst.tolist(), tau_cmd_peak_steady=peak)
        print(f"| {n} | {rms:.3g} | {' / '.join(f'{x:.3g}' for x in worst)} | {' / '.join(f'{x:.3g}' for x in peak)} |")
    out["provenance"] = io.provenance(problem.cfg, problem.cfg["run"]["seed"])
    io.write_json(ROOT / "experiments" / "results" / "tune_vs_cmaes_torque" / f"{args.tag or 'tune_vs_cmaes_torque'}.json", out)


if __name__ == "__main__":
    main()
