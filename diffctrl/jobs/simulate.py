"""``diffctrl simulate --config FILE [--set key=value ...] [--out DIR]``: run any config once,
write ``metrics.json`` (with config, seed and versions) and the paper's Figures 2–6."""
from __future__ import annotations

import logging
from pathlib import Path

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


def paper_figures(sim):
    """The figures callback of :func:`diffctrl.runner.simulate` that draws the paper's Figures 2–6."""
    from diffctrl.plots import paper

    return lambda traj, out: paper.paper_figures(traj, out, tau_max=sim.config["actuator"]["tau_max"],
                                                 steady_start=sim.config["run"]["steady_start"],
                                                 mass_matrix=paper.nominal_mass_matrix(sim))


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
    from diffctrl import config, runner

    sim = config.load_for_cli(args.config, args.overrides)
    p = runner.simulate(sim, args.out, figures=None if args.no_plots else paper_figures(sim))
    print_metrics(p)
    log.info(f"wrote {Path(args.out) / 'metrics.json'}")
    return 0
