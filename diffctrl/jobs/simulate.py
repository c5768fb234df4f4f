"""``diffctrl simulate --config FILE [--set key=value ...] [--out DIR]``: run any config once,
write ``metrics.json`` (with config, seed and versions) and the paper's Figures 2–6."""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from diffctrl import io

log = logging.getLogger(__name__)
HELP = "run one closed-loop rollout of a config; write metrics.json and figures"


def add_config_arguments(p, default_out: str):
    p.add_argument("--config", metavar="FILE", help="TOML config (default: the paper's 2-DOF case)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config field, e.g. --set controller.k1=50 (repeatable)")
    p.add_argument("--out", metavar="DIR", default=default_out, help=f"output folder (default {default_out})")


def add_arguments(p):
    add_config_arguments(p, "results/simulate")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")


def summary(sim, m: dict) -> dict:
    """The metrics.json payload: the headline metrics, all metrics, and provenance."""
    rep = io.metrics_report(m)
    k_a = getattr(sim.params.controller, "k_a", None)
    head = {key: rep[key] for key in ("mae_deg", "mae_steady_deg", "rmse_deg", "rmse_steady_deg",
                                       "max_abs_q", "constraint_violated", "tau_peak", "status",
                                       "first_nonfinite_step", "first_nonfinite_t", "nonfinite_metrics")}
    head["k_a"] = io.to_jsonable(k_a if k_a is not None else sim.params.constraint)
    head["steady_window"] = [sim.config["run"]["steady_start"], sim.config["run"]["horizon"]]
    return {**head, "metrics": rep, **io.provenance(sim.config, sim.seed)}


def simulate(sim, out_dir, *, plots: bool = True, figures=None) -> dict:
    """Run ``sim`` with its trajectory recorded; write metrics.json and figures
    (``figures(traj, out_dir) -> [names]``; default the paper's Figures 2–6).  The folder is
    checked writable and locked before the rollout is compiled."""
    with io.RunFolder.open(out_dir, job="simulate") as folder:
        return _simulate(sim, folder.path, plots, figures)


def _simulate(sim, out: Path, plots: bool, figures) -> dict:
    from diffctrl import runner  # here: the job's --help imports no jax

    t0 = time.perf_counter()
    result = runner.run(sim, trajectory=True)
    wall = time.perf_counter() - t0
    payload = summary(sim, result.metrics)
    payload["wall_time_s"] = wall
    io.write_json(out / "metrics.json", payload)
    if plots:
        from diffctrl.plots import paper

        traj = type(result.trajectory)(*(np.asarray(x) for x in result.trajectory))
        if figures is None:
            payload["figures"] = paper.paper_figures(traj, out, tau_max=sim.config["actuator"]["tau_max"],
                                                     steady_start=sim.config["run"]["steady_start"],
                                                     mass_matrix=paper.nominal_mass_matrix(sim))
        else:
            payload["figures"] = figures(traj, out)
    return payload


def print_metrics(p: dict):
    n = len(p["mae_deg"])
    log.info(f"{'':28s}" + "".join(f"{'joint ' + str(j + 1):>14s}" for j in range(n)))
    rows = [("mae_deg", "MAE (deg)"), ("mae_steady_deg", "MAE steady (deg)"), ("rmse_deg", "RMSE (deg)"),
            ("max_abs_q", "max |q| (rad)")]
    # metrics.json's "k_a" is the controller's barrier bound, or the task's constraint for a
    # controller without one (pd_gravity, ...): the row says which it is
    has_k_a = "k_a" in (p.get("config", {}).get("controller") or {})
    rows += [("k_a", "bound k_a (rad)" if has_k_a else "constraint |q| < (rad)"), ("tau_peak", "peak |tau| (N.m)")]
    for key, label in rows:
        log.info(f"{label:28s}" + "".join(f"{io.fmt(v, '14.6g', '—'):>14s}" for v in p[key]))
    log.info(f"status: {p['status']}   constraint violated: {p['constraint_violated']}   "
             f"rollout: {p['wall_time_s']:.1f} s (compile + run; the whole wait is the last line)")
    note = io.divergence_note(p)
    if note:
        log.info(note)


def main(args) -> int:
    from diffctrl import config

    sim = config.load_for_cli(args.config, args.overrides)
    p = simulate(sim, args.out, plots=not args.no_plots)
    print_metrics(p)
    log.info(f"wrote {Path(args.out) / 'metrics.json'}")
    return 0
