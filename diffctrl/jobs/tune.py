"""``diffctrl tune``: tune observer/controller gains by gradient (library logic in
:mod:`diffctrl.tuning`).

Writes to ``--out`` (default ``results/tune/``): ``checkpoint.npz`` (every
``tune.checkpoint_every`` steps; ``--resume`` continues from it), ``history.json``,
``tuned.toml`` (the evaluation config with the tuned gains: ``diffctrl simulate --config
tuned.toml`` runs it), ``result.json`` (before/after evaluation on the nominal case and the
held-out scenarios, with provenance), ``loss.png`` and ``tracking.png``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from diffctrl import config, tuning
from diffctrl.jobs import common
from diffctrl.plots import tune as plots

HELP = "tune observer and controller gains by gradient over randomized scenarios"


def add_arguments(p) -> None:
    p.add_argument("--config", required=True, help="TOML config with a [tune] section")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set tune.steps=50 (repeatable)")
    p.add_argument("--out", default="results/tune", help="output directory (default: results/tune)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def summary(problem: tuning.Problem, res: dict) -> dict:
    """Plain-data report of one evaluation: the nominal case and the held-out batch."""
    steady = problem.cfg["run"]["steady_start"]
    traj = res["trajectory"]
    late = np.asarray(traj.t) >= steady
    # peak commanded torque in the steady window, from the saved samples (every run.save_every steps)
    out = {"nominal": common.metrics_report(res["nominal"]),
           "nominal_tau_cmd_peak_steady_sampled": np.abs(np.asarray(traj.tau_cmd)[late]).max(axis=0)}
    if "held_out" in res:
        h = {k: np.asarray(v) for k, v in res["held_out"].items()}
        ok = h["status"] == 0
        out["held_out"] = {
            "n": int(ok.size), "n_ok": int(ok.sum()),
            "status": h["status"].tolist(),
            "mae_steady_deg_mean": h["mae_steady_deg"][ok].mean(axis=0) if ok.any() else None,
            "mae_steady_deg_max": h["mae_steady_deg"][ok].max(axis=0) if ok.any() else None,
            "mae_steady_deg": h["mae_steady_deg"],
            "tau_peak_max": h["tau_peak"].max(axis=0),
            "constraint_ratio_max": h["constraint_ratio"].max(axis=0),
            "breached": int(np.sum(h["status"] == 2)),
        }
    return common.to_jsonable(out)


def main(args) -> int:
    cfg = config.validate(config.load_raw_for_cli(args.config, args.set), extra_sections=("tune",))
    problem = tuning.make_problem(cfg)
    out = Path(args.out)
    if (out / "checkpoint.npz").exists() and not args.resume:
        from diffctrl.cli import UserError
        raise UserError(f"{out / 'checkpoint.npz'} exists: pass --resume to continue it, or another --out")
    print(f"tuning {problem.n_params} parameters ({', '.join(problem.shapes)}) by {problem.grad_mode} mode "
          f"on {problem.settings.batch} scenarios; output in {out}")
    result = tuning.tune(problem, out=out, resume=args.resume, progress=not args.no_progress)

    print("evaluating initial and tuned gains on the evaluation config (exact observer) ...")
    before, after = tuning.evaluate(problem, [result.initial_gains, result.gains], trajectory=True)
    sim = config.build(problem.cfg)
    prov = common.provenance(sim._replace(config=cfg))
    report = {**prov, "grad_mode": problem.grad_mode, "n_params": problem.n_params, "scales": result.scales,
              "skipped_steps": int(result.state.skipped),
              "backtracked_steps": int(result.state.backtracked), "selected_step": result.selected_step,
              "initial_gains": result.initial_gains,
              "tuned_gains": result.gains, "before": summary(problem, before), "after": summary(problem, after)}
    common.write_json(out / "history.json", {**prov, "rows": result.history.rows, "gains": result.history.gains,
                                             "scales": result.scales})
    common.write_json(out / "result.json", report)
    header = (f"Tuned by `diffctrl tune --config {args.config}` ({problem.settings.steps} steps, "
              f"{problem.grad_mode} mode); run it with `diffctrl simulate --config tuned.toml`.")
    common.write_text(out / "tuned.toml", config.to_toml(tuning.tuned_config(problem, result.gains), header))
    plots.loss_curves(out / "loss.png", result.history.rows)
    plots.tracking(out / "tracking.png", before["trajectory"], after["trajectory"], problem.cfg["run"]["steady_start"])

    print(f"{'':28s}{'initial':>22s}{'tuned':>22s}")
    rows = [("nominal mae_steady (deg)", lambda r: r["nominal"]["mae_steady_deg"]),
            ("nominal tau_peak (N·m)", lambda r: r["nominal"]["tau_peak"]),
            ("nominal status", lambda r: r["nominal"]["status"])]
    if "held_out" in report["after"]:
        rows += [("held-out mean mae_steady", lambda r: r["held_out"]["mae_steady_deg_mean"]),
                 ("held-out ok / n", lambda r: f"{r['held_out']['n_ok']} / {r['held_out']['n']}")]
    fmt = lambda v: " ".join(f"{x:.3g}" for x in v) if isinstance(v, list) else str(v)
    for name, get in rows:
        print(f"{name:28s}{fmt(get(report['before'])):>22s}{fmt(get(report['after'])):>22s}")
    return 0
