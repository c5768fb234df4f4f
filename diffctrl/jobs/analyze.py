"""``diffctrl analyze [--config FILE] [--set key=value ...] [--out DIR] [--slices FIELD ...]``:
the linear analysis of a config (library: :mod:`diffctrl.analysis`; docs/analysis.md).  Writes
``analysis.json`` (Floquet multipliers and margin of the periodic orbit, the equilibrium's
eigenvalues and margin, the state names; with provenance), ``lti.npz`` (A, B, C, D, dt of the
equilibrium), ``bode.png``, ``eigenvalues.png`` and, with ``--slices``, ``slices.png``."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from diffctrl import io
from diffctrl.jobs.literal import literal

log = logging.getLogger(__name__)
HELP = "linear analysis of the closed loop: Floquet multipliers, margins, Bode and eigenvalue plots"


def add_arguments(p):
    gains = literal("diffctrl.analysis", "GAINS")  # no jax for --help

    p.add_argument("--config", metavar="FILE", help="TOML config (default: the paper's 2-DOF case)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config field, e.g. --set controller.K=10 (repeatable)")
    p.add_argument("--out", metavar="DIR", default="results/analyze", help="output folder (default results/analyze)")
    p.add_argument("--q-star", metavar="Q", type=float, nargs="+", default=None,
                   help="equilibrium joint angles (rad; default: the reference at the steady start)")
    p.add_argument("--slices", metavar="FIELD", nargs="*", default=None,
                   help=f"margin along x{{0.25 .. 16}} slices of these gains (no FIELD: {', '.join(gains)}; "
                        "all eight: 55 s end to end on 2 quiet cores, minutes on busy ones)")
    p.add_argument("--factors", metavar="X", type=float, nargs="+", default=None,
                   help="--slices: the gain factors (default 0.25 0.5 1 2 4 8 16)")


def main(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)  # the analysis runs in float64 (the entry point sets it)
    from diffctrl import analysis, config
    from diffctrl.plots import analysis as plots

    raw = config.load_raw_for_cli(args.config, args.overrides)
    slices = () if args.slices is None else tuple(args.slices) or analysis.GAINS
    with io.RunFolder.open(args.out, job="analyze") as folder:
        r = analysis.analyze(raw, q_star=args.q_star, slices=slices, factors=tuple(args.factors or analysis.FACTORS))
        eq = r.pop("lti")
        out = Path(folder.path)
        io.write_npz(out / "lti.npz", A=eq.A, B=eq.B, C=eq.C, D=eq.D, dt=np.asarray(eq.dt))
        plots.eigenvalues(out / "eigenvalues.png", r)
        plots.bode(out / "bode.png", r)
        files = ["analysis.json", "lti.npz", "eigenvalues.png", "bode.png"]
        if slices:
            plots.slices(out / "slices.png", r)
            files.append("slices.png")
        r.pop("bode")  # drawn; the model itself is in lti.npz
        io.write_json(out / "analysis.json", io.to_jsonable({**r, **io.provenance(raw, raw.get("run", {}).get("seed", 0))}))
    per, eqr = r["periodic"], r["equilibrium"]
    log.info(f"periodic orbit: T = {per['period_s']:.4f} s = {per['steps']} steps of {per['dt']:.6g} s from step "
             f"{per['start_step']}, state dimension {per['state_dim']}")
    log.info(f"  max |mu| = exp({per['log_abs_multipliers'][0]:.4g}); margin 1 - max|mu| = {per['margin']:.6g}; "
             f"per step 1 - max|mu|^(1/N) = {per['margin_step']:.6g}; slowest exponent "
             f"{per['floquet_exponents'][0]:.4g} 1/s")
    log.info(f"equilibrium q* = {np.round(eqr['q_star'], 4).tolist()} rad: 1 - max|lambda| = {eqr['margin']:.6g} "
             f"(residual {eqr['residual']:.2g})")
    for f, s in r.get("slices", {}).items():
        log.info(f"{f}: " + ", ".join(f"x{row['factor']:g} {row['margin_step']:.4f}"
                                     f"{'' if row['status'] == 0 else ' (failed)'}" for row in s["rows"]))
    log.info(f"wrote {args.out}/" + ", ".join(files))
    return 0
