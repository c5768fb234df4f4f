"""``diffctrl reproduce [two_link]``: the paper's 2-DOF simulation (section 4.1): Figures 2–6,
``metrics.json`` and a table against Table 3's "Proposed" row."""
from __future__ import annotations

from pathlib import Path

from diffctrl.jobs import simulate as sim_job

HELP = "reproduce the paper's simulation (default: the 2-DOF case, Figures 2-6, Table 3)"

# Table 3 of the paper, "Proposed Control" row: MAE in degrees (its "q3, q4" are joints 1, 2).
TABLE3_PROPOSED = (0.0114, 0.0087)
CASES = {"two_link": None}  # case -> packaged config (None: the default paper case)


def add_arguments(p):
    p.add_argument("case", nargs="?", default="two_link", help="which experiment (default two_link)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config field (repeatable)")
    p.add_argument("--out", metavar="DIR", default=None, help="output folder (default results/CASE)")


def print_table3(p: dict):
    print("\nAgainst the paper's Table 3 (Proposed Control), steady-state MAE over t >= "
          f"{p['steady_window'][0]:g} s:")
    print(f"{'':14s}{'paper (deg)':>14s}{'diffctrl (deg)':>16s}{'full-run MAE':>14s}{'met':>6s}")
    for j, target in enumerate(TABLE3_PROPOSED):
        got = p["mae_steady_deg"][j]
        print(f"{'joint ' + str(j + 1):14s}{target:14.4f}{got:16.4f}{p['mae_deg'][j]:14.4f}"
              f"{'yes' if got <= target else 'no':>6s}")


def main(args) -> int:
    from diffctrl import cli, setup

    if args.case not in CASES:
        raise cli.UserError(f"reproduce: unknown case {args.case!r} (known: {', '.join(CASES)})")
    out = Path(args.out or f"results/{args.case}")
    sim = setup.load_for_cli(CASES[args.case], args.overrides)
    p = sim_job.simulate(sim, out)
    sim_job.print_metrics(p)
    if args.case == "two_link":
        print_table3(p)
    print(f"\nwrote {out}/metrics.json and {len(p.get('figures', []))} figures")
    return 0
