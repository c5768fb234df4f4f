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
    from diffctrl.plots import tune as plots
    from diffctrl.tune.checkpoint import CHECKPOINT

    cfg = config.validate(config.load_raw_for_cli(args.config, args.set), extra_sections=("tune",))
    problem = tuning.make_problem(cfg)
    with tuning.open_folder(problem, args.out, resume=args.resume, fresh=args.fresh) as folder:
        out = folder.path
        if args.resume and not (folder.resumed and (out / CHECKPOINT).exists()):
            log.warning("nothing to resume in %s (no %s of this run): starting from step 0",
                                                  out, CHECKPOINT)
        s = problem.settings
        how = {"cmaes": "CMA-ES", "lm": "Levenberg-Marquardt, forward-mode Jacobians",
               "cmaes_lm": "CMA-ES, then Levenberg-Marquardt"}.get(s.method, f"gradient, {problem.grad_mode} mode")
        log.info(f"tuning {problem.n_params} parameters ({', '.join(problem.shapes)}) by tune.method = "
                 f"{s.method!r} ({how}) on {s.batch} scenarios, budget {s.total_budget()} rollouts; output in {out}")
        result = tuning.tune(problem, out=folder, progress=not args.no_progress)
        if result.selected_step == 0:
            log.warning("no point the tuner reached beat the starting values on the validation scenarios%s: "
                        "the result is the starting values", " with the evaluation's loop" if result.final_check else "")

        log.info("evaluating initial and tuned gains on the evaluation config (exact observer) ...")
        before, after = tuning.evaluate(problem, [result.initial_gains, result.gains], trajectory=True)
        prov = io.provenance(cfg, cfg["run"]["seed"])
        report = {**prov, "method": result.method, "grad_mode": problem.grad_mode, "n_params": problem.n_params,
                  "scales": result.scales, "rollouts": result.rollouts, "skipped_steps": result.skipped,
                  "backtracked_steps": result.backtracked, "selected_step": result.selected_step,
                  "method_report": result.method_report, "final_check": result.final_check,
                  "initial_gains": result.initial_gains, "tuned_gains": result.gains,
                  "before": tuning.report(problem, before), "after": tuning.report(problem, after)}
        io.write_json(out / "history.json", {**prov, "rows": result.history.rows, "gains": result.history.gains,
                                             "scales": result.scales})
        io.write_json(out / "result.json", report)
        header = (f"Tuned by `{prov['command']}` ({result.method}, {len(result.history.rows['step'])} steps, "
                  f"{result.rollouts} training rollouts); "
                  f"run it with `diffctrl simulate --config tuned.toml`.")
        tuned_text = config.to_toml(tuning.tuned_config(problem, result.gains), header)
        refused = _refused(tuned_text)
        if refused is None:  # a tuner never writes a tuned.toml that the project refuses
            io.write_text(out / "tuned.toml", tuned_text)
        plots.loss_curves(out / "loss.png", result.history.rows, smoothing=problem.cfg_train["observer"]["smooth"],
                          method=result.method)
        act = problem.cfg["actuator"]
        plots.tracking(out / "tracking.png", before["trajectory"], after["trajectory"],
                       problem.cfg["run"]["steady_start"], tau_max=act["tau_max"] if act["saturation"] else None)
    print_report(report)
    if refused is not None:
        raise config.ConfigError(f"tuned.toml not written: the tuned gains give a config diffctrl refuses ({refused}); "
                                 f"result.json and history.json in {out} hold the run")
    return 0


def _refused(text: str) -> str | None:
    """Why ``diffctrl simulate --config`` would refuse this tuned config (None: it would not)."""
    import tomllib

    from diffctrl import config

    try:
        config.validate(tomllib.loads(text))
    except config.ConfigError as exc:
        return str(exc)
    return None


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
