"""``diffctrl compare``: the proposed controller against the baselines on one case (the paper's
Table 3 and Figures 7–8 by default; library: :mod:`diffctrl.compare`).  ``--tuned``: every method
tuned by the same tuner at the same budget first (library: :mod:`diffctrl.compare.tuned`)."""
from __future__ import annotations

import logging
from pathlib import Path

from diffctrl.jobs.literal import literal

log = logging.getLogger(__name__)
HELP = "Compare the proposed controller with the baselines (paper Table 3, Figures 7-8)."


def add_arguments(p) -> None:
    # the library's defaults, read without importing it: --help loads no jax
    default_config = literal("diffctrl.compare.run", "DEFAULT_CONFIG")  # the module that assigns it
    tuned_out = literal("diffctrl.compare.tuned", "DEFAULT_OUT")
    p.add_argument("--config", default=None,
                   help=f"compare config (TOML); default: the packaged {default_config}")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. compare.nn_adaptive.controller.gamma=100 (repeatable)")
    p.add_argument("--out", default=None,
                   help=f"output directory (default: results/compare, with --tuned {tuned_out})")
    p.add_argument("--fresh", action="store_true", help="recompute every method, replacing results in --out")
    p.add_argument("--tuned", action="store_true",
                   help="tune every method with the shared [compare.tune] settings first, then compare paper "
                        "and tuned gains on the same held-out scenarios (a killed run continues when rerun)")
    p.add_argument("--no-progress", action="store_true", help="--tuned: no progress bars")


def main(args) -> int:
    from diffctrl import compare, config

    path = args.config if args.config is not None else compare.default_config_path()
    raw = config.load_raw(path, args.set)
    if args.tuned:
        from diffctrl.compare import tuned

        tuned.enable_float64_if_asked(raw)
        out = args.out if args.out is not None else tuned.DEFAULT_OUT
        report = tuned.compare_tuned(raw, out, fresh=args.fresh, config_file=path, progress=not args.no_progress)
        files = report.files
    else:
        out = args.out if args.out is not None else "results/compare"
        report = compare.compare(raw, out, fresh=args.fresh, config_file=path, figures=figures)  # drawn in the held folder
        files = report.files
    log.info(getattr(report, "table", report.markdown))  # its warning is logged once, to stderr
    log.info(f"compare: wrote {out}/" + ", ".join(files))
    return 0


def figures(report, out) -> list[str]:
    """Draw Figures 7-8 of a comparison (:func:`diffctrl.compare.compare`'s report) into ``out``;
    returns the names written."""
    from diffctrl.plots import compare as plots

    names = {"fig7_trajectories.png": plots.figure7, "fig8_errors.png": plots.figure8}
    for name, draw in names.items():
        draw(report.trajectories, report.labels, report.steady_start, Path(out) / name)
    return list(names)
