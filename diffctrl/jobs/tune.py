"""``diffctrl tune``: tune config fields (observer/controller gains, any numeric field) by the
method of ``tune.method`` -- gradient, population or CMA-ES (library: :mod:`diffctrl.tune`).

Writes to ``--out`` (default ``results/tune/``): ``run.json`` (the run record), ``checkpoint.npz``
(every ``tune.checkpoint_every`` steps of the method; ``--resume`` continues from it, ``--fresh`` starts over),
``history.json``, ``tuned.toml`` (the evaluation config with the tuned gains: ``diffctrl simulate
--config tuned.toml`` runs it), ``result.json`` (before/after evaluation on the nominal case and
the held-out scenarios, with provenance), ``loss.png`` and ``tracking.png``.
"""
from __future__ import annotations

import logging

from diffctrl import io

log = logging.getLogger(__name__)
HELP = "tune config fields (gains) by gradient, population or CMA-ES over randomized scenarios"


def add_arguments(p) -> None:
    p.add_argument("--config", required=True, help="TOML config with a [tune] section")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set tune.steps=50 (repeatable)")
    p.add_argument("--out", default="results/tune", help="output directory (default: results/tune)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz")
    p.add_argument("--fresh", action="store_true", help="replace the run held in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args) -> int:
    from diffctrl import config
    from diffctrl import tune as tuning

    cfg = config.validate(config.load_raw_for_cli(args.config, args.set), extra_sections=("tune",))
    problem = tuning.make_problem(cfg)
    s = problem.settings
    how = {"cmaes": "CMA-ES", "lm": "Levenberg-Marquardt, forward-mode Jacobians",
           "cmaes_lm": "CMA-ES, then Levenberg-Marquardt"}.get(s.method, f"gradient, {problem.grad_mode} mode")
    log.info(f"tuning {problem.n_params} parameters ({', '.join(problem.shapes)}) by tune.method = "
             f"{s.method!r} ({how}) on {s.batch} scenarios, budget {s.total_budget()} rollouts; output in {args.out}")
    done = tuning.run(problem, args.out, config=cfg, resume=args.resume, fresh=args.fresh,
                      progress=not args.no_progress, figures=figures)
    print_report(done.report)
    if done.refused is not None:
        raise config.ConfigError(f"tuned.toml not written: the tuned gains give a config diffctrl refuses "
                                 f"({done.refused}); result.json and history.json in {done.out} hold the run")
    return 0


def figures(out, problem, result, before, after) -> None:
    """loss.png and tracking.png (diffctrl.plots.tune), drawn inside the run folder."""
    from diffctrl.plots import tune as plots

    plots.loss_curves(out / "loss.png", result.history.rows, smoothing=problem.cfg_train["observer"]["smooth"],
                      method=result.method)
    act = problem.cfg["actuator"]
    plots.tracking(out / "tracking.png", before["trajectory"], after["trajectory"],
                   problem.cfg["run"]["steady_start"], tau_max=act["tau_max"] if act["saturation"] else None)


def print_report(report: dict) -> None:
    from diffctrl import metrics

    rows = [("nominal mae_steady (deg)", lambda r: r["nominal"]["mae_steady_deg"]),
            ("nominal tau_peak (N·m)", lambda r: r["nominal"]["tau_peak"]),
            ("nominal status", lambda r: r["nominal"]["status"])]
    if "held_out" in report["after"]:
        rows += [("held-out mean mae_steady", lambda r: r["held_out"]["mae_steady_deg_mean"]),
                 ("held-out ok / n", lambda r: f"{r['held_out']['n_ok']} / {r['held_out']['n']}"),
                 ("held-out max steady tau_cmd", lambda r: r["held_out"]["tau_cmd_peak_steady_max"])]
    fmt = lambda v: " ".join(io.fmt(x, ".3g") for x in v) if isinstance(v, list) else io.fmt(v, "") if v is None else str(v)
    cells = [(name, fmt(get(report["before"])), fmt(get(report["after"]))) for name, get in rows]
    w = max(22, 2 + max(len(c) for _, *pair in cells for c in pair))  # a column per gain set, however many joints
    log.info(f"{'':28s}{'initial':>{w}s}{'tuned':>{w}s}")
    for name, before, after in cells:
        log.info(f"{name:28s}{before:>{w}s}{after:>{w}s}")
    if "held_out" in report["after"] and "failed" in report["after"]["held_out"]:
        rate = lambda which: metrics.rate_text(report[which]["held_out"]["failed"])
        log.info(f"held-out failures (any status but ok), initial / tuned gains: {rate('before')} / {rate('after')}")
    for which in ("before", "after"):
        note = io.divergence_note(report[which]["nominal"])
        if note:
            log.info(f"{'initial' if which == 'before' else 'tuned'} gains, nominal case: {note}")
