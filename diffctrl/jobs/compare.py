"""``diffctrl compare``: the proposed controller against the baselines on one case (the paper's
Table 3 and Figures 7–8 by default; library: :mod:`diffctrl.compare`)."""
from __future__ import annotations

import logging

from diffctrl import compare, config

log = logging.getLogger(__name__)
HELP = "Compare the proposed controller with the baselines (paper Table 3, Figures 7-8)."


def add_arguments(p) -> None:
    p.add_argument("--config", default=None,
                   help=f"compare config (TOML); default: the packaged {compare.DEFAULT_CONFIG}")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. compare.nn_adaptive.controller.gamma=100 (repeatable)")
    p.add_argument("--out", default="results/compare", help="output directory (default: results/compare)")
    p.add_argument("--fresh", action="store_true", help="recompute every method, replacing results in --out")


def main(args) -> int:
    path = args.config if args.config is not None else compare.default_config_path()
    report = compare.compare(config.load_raw(path, args.set), args.out, fresh=args.fresh, config_file=path)
    log.info(report.markdown)
    log.info(f"compare: wrote {args.out}/" + ", ".join(report.files))
    return 0
