"""``diffctrl reproduce [CASE]``: the paper's experiments.

* ``two_link`` (default): the 2-DOF simulation of section 4.1 — Figures 2–6, ``metrics.json``
  and a table against Table 3's "Proposed" row;
* ``jaka``: the JAKA Zu 7 experiment of section 4.2 in MJX at the paper's rates (controller
  100 Hz, position sampling 20 Hz) — Figure 9 and ``metrics.json``;
* ``jaka_tuned``: ``jaka`` with the tuned gains of ``jaka_paper_tuned.toml`` (docs/jaka.md);
* ``jaka_kf``: ``jaka`` with the multi-rate Kalman observer of ``jaka_paper_kf.toml``;
* ``jaka_1khz``: the same at 1 kHz control and sampling.
"""
from __future__ import annotations

import logging

from pathlib import Path

from diffctrl import io
from diffctrl.jobs import simulate as sim_job

log = logging.getLogger(__name__)
HELP = "reproduce the paper's simulation (default: the 2-DOF case, Figures 2-6, Table 3)"

# Table 3 of the paper, "Proposed Control" row: MAE in degrees (its "q3, q4" are joints 1, 2).
TABLE3_PROPOSED = (0.0114, 0.0087)
# case -> packaged config (None: the default paper case)
CASES = {"two_link": None, "jaka": "jaka_paper.toml", "jaka_tuned": "jaka_paper_tuned.toml",
         "jaka_1khz": "jaka_1khz.toml", "jaka_kf": "jaka_paper_kf.toml"}
JAKA_CLAIM_DEG = 0.01  # section 4.2: "for all joints, the average tracking error is within 0.01 degree"


def add_arguments(p):
    p.add_argument("case", nargs="?", default="two_link",
                   help="which experiment: two_link (default), jaka (100 Hz / 20 Hz), jaka_tuned (the same, "
                        "tuned gains), jaka_kf (the same, Kalman observer), jaka_1khz")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config field (repeatable)")
    p.add_argument("--out", metavar="DIR", default=None, help="output folder (default results/CASE)")


def print_table3(p: dict):
    log.info("\nAgainst the paper's Table 3 (Proposed Control), steady-state MAE over t >= "
          f"{p['steady_window'][0]:g} s:")
    log.info(f"{'':14s}{'paper (deg)':>14s}{'diffctrl (deg)':>16s}{'full-run MAE':>14s}{'met':>6s}")
    for j, target in enumerate(TABLE3_PROPOSED):
        got = p["mae_steady_deg"][j]
        met = "—" if got is None else "yes" if got <= target else "no"
        log.info(f"{'joint ' + str(j + 1):14s}{target:14.4f}{io.fmt(got, '.4f'):>16s}{io.fmt(p['mae_deg'][j], '.4f'):>14s}"
              f"{met:>6s}")


def print_jaka_claim(p: dict):
    log.info(f"\nAgainst section 4.2's claim (mean absolute error within {JAKA_CLAIM_DEG} deg on every joint):")
    for j, (full, steady) in enumerate(zip(p["mae_deg"], p["mae_steady_deg"])):
        verdict = "diverged" if full is None else "within" if full <= JAKA_CLAIM_DEG else "above"
        log.info(f"  q{j + 1}: MAE {io.fmt(full, '.5f')} deg, steady {io.fmt(steady, '.5f')} deg  {verdict}")


def main(args) -> int:
    from diffctrl import config
    from diffctrl.errors import UserError

    if args.case not in CASES:
        raise UserError(f"reproduce: unknown case {args.case!r} (known: {', '.join(CASES)})")
    out = Path(args.out or f"results/{args.case}")
    path = CASES[args.case] and config.packaged_config(CASES[args.case])
    sim = config.load_for_cli(path, args.overrides)
    from diffctrl import runner

    if args.case == "two_link":
        p = runner.simulate(sim, out, figures=sim_job.paper_figures(sim))
    else:
        from diffctrl.plots import jaka

        k_a = sim.config["controller"].get("k_a")
        steady = sim.config["run"]["steady_start"]
        p = runner.simulate(sim, out, figures=lambda traj, d: [jaka.figure_9(
            traj, Path(d) / "figure9_jaka.png", k_a=k_a, steady_start=steady).name])
    sim_job.print_metrics(p)
    if args.case == "two_link":
        print_table3(p)
    else:
        print_jaka_claim(p)
    log.info(f"\nwrote {out}/metrics.json and {len(p.get('figures', []))} figures")
    return 0
