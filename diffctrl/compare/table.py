"""Tables of ``diffctrl compare --tuned`` (:mod:`diffctrl.compare.tuned`): per method its given
("paper") gains' and its tuned gains' held-out error, the paper's Table 3 row, and the torque
chatter and peak torque beside the errors, so that no method wins by chattering."""
from __future__ import annotations

import csv
import io as _io

import numpy as np

from diffctrl import io, metrics

# (key, header, digits); per-joint cells print "q1 / q2"
COLUMNS = (
    ("paper_mae", "held-out steady MAE, paper gains (deg)", ".4f"),
    ("paper_ok", "ok", ""),
    ("tuned_mae", "held-out steady MAE, tuned (deg)", ".4f"),
    ("tuned_ok", "ok", ""),
    ("gain", "paper / tuned (x)", ".2f"),
    ("vs_proposed", "tuned / proposed tuned", ".2f"),
    ("table3", "paper Table 3 (deg)", ".4f"),
    ("paper_chatter", "steady chatter, paper", ".2e"),
    ("tuned_chatter", "steady chatter, tuned", ".2e"),
    ("paper_tau_steady", "peak steady tau_cmd, paper (N.m)", ".1f"),
    ("tuned_tau_steady", "peak steady tau_cmd, tuned (N.m)", ".1f"),
)
PER_JOINT = ("paper_mae", "tuned_mae", "gain", "vs_proposed", "table3", "paper_tau_steady", "tuned_tau_steady",
             "paper_nominal_mae", "tuned_nominal_mae", "paper_tau_peak", "tuned_tau_peak")
SCALARS = ("paper_ok", "tuned_ok", "paper_chatter", "tuned_chatter")


def _ratio(a, b):
    if a is None or b is None:
        return None
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.asarray(a, float) / np.asarray(b, float)
    return [float(x) if np.isfinite(x) else None for x in r]


def _side(ev: dict, which: str) -> dict:
    rep = ev[which]
    h = rep.get("held_out", {})
    n, n_ok = h.get("n", 0), h.get("n_ok", 0)
    return {"mae": h.get("mae_steady_deg_mean"), "ok": f"{n_ok}/{n}", "failed": metrics.failure_rate(n - n_ok, n),
            "chatter": h.get("chatter_steady_mean"), "tau_steady": rep["nominal_tau_cmd_peak_steady_sampled"],
            "tau_peak": h.get("tau_peak_max"), "nominal_mae": rep["nominal"]["mae_steady_deg"],
            "nominal_status": rep["nominal"]["status"]}


def rows(plan, evals: dict) -> list[dict]:
    """One row per method (plain data); ratios against the first method's tuned error."""
    ref = _side(evals[plan.methods[0].method.name], "tuned")["mae"]
    ref_paper = _side(evals[plan.methods[0].method.name], "paper")["mae"]
    out = []
    for tm in plan.methods:
        m, ev = tm.method, evals[tm.method.name]
        p, t = _side(ev, "paper"), _side(ev, "tuned")
        out.append({
            "method": m.name, "label": m.label, "kind": m.sim.config["controller"]["kind"],
            "fields": list(tm.fields), "tuned_gains": ev["tuned_gains"], "initial_gains": ev["initial_gains"],
            "selected_step": ev["selected_step"], "budget": ev["budget"],
            "paper_mae": p["mae"], "paper_ok": p["ok"], "tuned_mae": t["mae"], "tuned_ok": t["ok"],
            "gain": _ratio(p["mae"], t["mae"]), "vs_proposed": _ratio(t["mae"], ref),
            "paper_vs_proposed": _ratio(p["mae"], ref_paper), "table3": m.paper_mae_deg,
            "paper_chatter": p["chatter"], "tuned_chatter": t["chatter"],
            "paper_tau_steady": p["tau_steady"], "tuned_tau_steady": t["tau_steady"],
            "paper_tau_peak": p["tau_peak"], "tuned_tau_peak": t["tau_peak"],
            "paper_nominal_mae": p["nominal_mae"], "tuned_nominal_mae": t["nominal_mae"],
            "paper_nominal_status": p["nominal_status"], "tuned_nominal_status": t["nominal_status"],
            "paper_failed": p["failed"], "tuned_failed": t["failed"],  # held-out failures: rate, exact 95 % interval
        })
    return out


def _cell(v, spec: str) -> str:
    if v is None:
        return "—"
    if isinstance(v, list):
        return " / ".join(io.fmt(x, spec) for x in v)
    return io.fmt(v, spec) if spec else str(v)


def tuner_text(s) -> str:
    """The tuner that ran, from its settings (method and rollout budget)."""
    n = s.total_budget()
    if s.method == "gradient":
        return f"{n // s.batch} gradient steps x {s.batch} training scenarios = {n} training rollouts"
    return f"tune.method = {s.method}, {n} training rollouts on {s.batch} training scenarios"


def markdown(plan, rows: list[dict]) -> str:
    head = ["Method"] + [h for _, h, _ in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([r["label"]] + [_cell(r[k], d) for k, _, d in COLUMNS]) + " |")
    lines.append("")
    lines.append("Held-out failures (any status but ok), paper / tuned gains, with the exact 95 % interval of the "
                 "rate: " + "; ".join(f"{r['label']} {metrics.rate_text(r['paper_failed'])} / "
                                      f"{metrics.rate_text(r['tuned_failed'])}" for r in rows) + ".")
    cfg = plan.base.config
    run, obs = cfg["run"], cfg["observer"]
    s = plan.methods[0].problem.settings
    train = dict(s.run)
    lines.append("")
    lines.append(f"Loop (every method, paper and tuned gains): {obs['discretization']} observer, NDO "
                 f"{obs['ndo_discretization']}, dt = {run['dt']:g} s, {run['horizon']:g} s, steady window "
                 f"t >= {run['steady_start']:g} s, {run['dtype']}. Tuner: {tuner_text(s)} per method "
                 f"({train.get('horizon', run['horizon']):g} s at dt = {train.get('dt', run['dt']):g} s, "
                 f"{train.get('dtype', run['dtype'])}), selected by the loss on {s.val_batch} validation "
                 f"scenarios; the same {s.eval_batch} held-out scenarios (never seen by the tuner) for every "
                 f"method and both gain sets.")
    lines.append("")
    lines.append("Per-joint values are q1 / q2. Steady MAE: mean over the held-out scenarios that finished ok "
                 "(ok = no non-finite value, no breach, tracking kept, steady mean error within task.track_tol_deg). \"paper / tuned\": how much tuning "
                 "lowered the error; \"tuned / proposed tuned\": below 1, the method beats the tuned proposed "
                 f"method ({plan.methods[0].method.label}). Steady chatter: held-out mean of the mean squared "
                 "per-step change of the commanded torque over the steady window, (N.m)^2. Peak steady "
                 "tau_cmd: the nominal case's largest commanded |torque| in the steady window (saved samples); "
                 "the applied torque saturates at the limit in every method's start-up. \"paper gains\": the "
                 "gains of the compare config (the paper's for the proposed method, the grid-chosen ones "
                 "for the baselines).")
    return "\n".join(lines) + "\n"


def csv_text(rows: list[dict], n: int) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "label", "kind"] + [f"{k}_q{j + 1}" for k in PER_JOINT for j in range(n)] + list(SCALARS))
    for r in rows:
        vals = []
        for k in PER_JOINT:
            v = r[k]
            vals += [""] * n if v is None else ["" if x is None else x for x in v]
        vals += ["" if r[k] is None else r[k] for k in SCALARS]
        w.writerow([r["method"], r["label"], r["kind"]] + vals)
    return buf.getvalue()
