"""``diffctrl sweep``: a Monte-Carlo sweep of the closed loop (library: :mod:`diffctrl.sweep`).

    diffctrl sweep --config configs/sweep_two_link.toml [--out DIR] [--resume] [--devices N]
    diffctrl sweep --config configs/sweep_two_link.toml --rerun I     # rollout I alone

Several hosts (one process per host, shared output folder): run the same command on each with
``--distributed`` (cluster auto-detection: SLURM, Open MPI, TPU pods) or with
``--distributed --coordinator HOST0:PORT --num-processes P --process-id K``.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)
HELP = "Monte-Carlo sweep of the closed loop: chunked, resumable, sharded over devices"


def add_arguments(p):
    p.add_argument("--config", required=True, help="sweep config: a TOML config with a [sweep] section")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (TOML syntax), e.g. --set sweep.n=1000")
    p.add_argument("--out", help="output folder (default: results/<config name>)")
    p.add_argument("--resume", action="store_true", help="finish the sweep checkpointed in --out")
    p.add_argument("--fresh", action="store_true", help="replace the sweep held in --out")
    p.add_argument("--rerun", type=int, metavar="I",
                   help="re-run rollout I alone (on as many devices as its stored row) and print it")
    p.add_argument("--devices", type=int, metavar="N", help="use the first N local devices (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--distributed", action="store_true", help="multi-host: jax.distributed.initialize() first")
    p.add_argument("--coordinator", metavar="HOST:PORT", help="with --distributed: process 0's address")
    p.add_argument("--num-processes", type=int, metavar="P", help="with --distributed")
    p.add_argument("--process-id", type=int, metavar="K", help="with --distributed")


def main(args) -> int:
    from diffctrl.errors import UserError

    if (args.coordinator or args.num_processes is not None or args.process_id is not None) and not args.distributed:
        raise UserError("--coordinator, --num-processes and --process-id need --distributed")
    import jax

    if args.distributed:
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)

    from diffctrl import config, metrics
    from diffctrl import sweep as sweeps

    sw = sweeps.from_raw(config.load_raw_for_cli(args.config, args.set))
    out = Path(args.out) if args.out else Path("results") / Path(args.config).stem

    if args.rerun is not None:
        args.stdout_is_data = True  # the JSON alone on stdout (no end-to-end line after it)
        return _rerun(sw, args.rerun, out, args.devices)

    draw = None if args.no_plots else lambda res, folder: figures(sw, res, folder)  # in the folder, while it is held
    res = sweeps.sweep(sw, out, resume=args.resume, fresh=args.fresh, devices=args.devices,
                       progress=not args.no_progress, figures=draw)
    if res is None:  # not process 0
        return 0
    s, rank = res.summary, sw.options["rank_by"]
    t = res.timing
    if "run_s" in t:
        log.info(f"{t['rollouts']} rollouts on {t['devices']} {t['platform']} device(s): compile {t['compile_s']:.1f} s, "
              f"run {t['run_s']:.1f} s, {t['rollouts_per_s']:.1f} rollouts/s")
    log.info("status: " + ", ".join(f"{k} {v}" for k, v in s["status"].items()))
    for name, r in s["failures"]["rates"].items():  # each failure status, with its exact 95 % interval
        log.info(f"  {'failed (any status but ok)' if name == 'any' else name}: {metrics.rate_text(r)}")
    d = s.get("diverged") or {}
    if d.get("n"):
        log.info(f"diverged (state non-finite): {d['n']} rollouts, the earliest from t = {d['earliest_t']:.6g} s "
              f"(rollout {d['rollout']}; --rerun {d['rollout']} shows it)")
    for lvl, r in s["exceedance"]["rates_over"].items():
        log.info(f"max over joints of {metrics.label(rank)} > {lvl}: {metrics.rate_text(r)}")
    for key in (k for k in s["metrics"] if k == rank or k.startswith(rank + "[")):
        m = s["metrics"][key]
        if m["n_finite"]:
            log.info(f"{metrics.label(key)}: median {m['q50']:.4g}, p99 {m['q99']:.4g}, max {m['max']:.4g} (rollout {m['argmax']})")
    log.info(f"results in {out}")
    return 0


def figures(sw, res, out) -> None:
    """Draw a sweep's figures (:func:`diffctrl.sweep.sweep`'s result) into ``out``:
    metrics_hist.png, metrics_cdf.png, influence.png and (if it kept any) worst_cases.png."""
    from diffctrl.plots import sweep as sweep_plots
    from diffctrl.sweep import summary as stats
    from diffctrl.sweep.run import param_labels

    rank_by = sw.options["rank_by"]
    columns = stats.columns(res.rollouts, "param/")
    labels, log_cols = param_labels(sw, columns)
    sweep_plots.all_figures(out, res.rollouts, columns, stats.rank_values(res.rollouts, rank_by),
                            res.summary["influence"]["by_param"], res.trajectories, rank_by,
                            param_labels=labels, log_params=log_cols)


def _rerun(sw, index, out: Path, devices) -> int:
    from diffctrl import sweep as sweeps

    print(json.dumps(sweeps.rerun_report(sw, index, out, devices), indent=2))
    return 0
