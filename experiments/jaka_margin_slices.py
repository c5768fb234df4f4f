"""The JAKA's margin along each gain at the paper's rates (issue 28, item 2): the largest
multiplier per sampling period of the linearised loop beside the full rollout's status.

For each of the tuner's gains (observer l1, l2, l3, lipschitz, ndo_c1, ndo_c2, controller k1,
K) times each factor (the others at diffctrl/configs/jaka_paper.toml's values, 100 Hz control,
20 Hz sampling) and each case (an observer variant of the config):

* **margin**: the monodromy Phi over one sampling period (S = run.sample_every = 5 control
  steps) about the held reference at rest, exactly as experiments/jaka_stability.py builds it
  (``held_case``, ``fixed_point``: reference held at x_d(5 s), disturbance, Coulomb friction and
  deadzone off, float64), by ``diffctrl.stability.period_jacobian`` (one jacfwd of the S-step
  scan, d tangents); max|mu| over the period, margin = 1 − max|mu|.  All gain values of a case
  are one vmapped call (one compile per case).
* **rollout**: the full 20 s case of jaka_paper.toml with the same observer variant (moving
  reference (54), disturbance, friction, deadzone and its inverse, saturation; float32 as the
  configs run), all gain values in one vmapped rollout: status and steady mean |e| (t >= 5 s).
* the **paper** row: the config's own sign-driven explicit observer, rolled out only (its sign
  terms linearise to zero at rest: no margin; jaka_stability.py's docstring).

Cases (--cases): ``implicit`` (observer.discretization = "implicit", the configs' timing,
aligned = false), ``smooth`` (the explicit observer with sgn -> tanh(x/eps), eps = 0.2 s: the
value docs/jaka.md gives for the tuner's training loop), ``paper`` (rollout only), and
``smooth_tuner`` (not in the default: the smoothed observer with the eps the tuner actually
uses, per variant: max(0.2 s, EPS_FLOOR dt S max(l1, l2, l3)) = 0.335 s at the config's
l2 = 3.354, diffctrl.tune.loss.smoothing).

    PYTHONPATH=. python experiments/jaka_margin_slices.py [--cases implicit,smooth,paper]
        [--fields F,...] [--factors 0.25 0.5 2 4] [--out experiments/results/jaka_margin_slices] [--smoke]

Writes ``slices.json`` (every row, with provenance), ``slices.md`` (the table) and
``slices.png`` (max|mu| per sampling period against the factor, one panel per case, the
marker the rollout's status).  Cost on 2 CPU cores: one compile of the period Jacobian per
case (minutes: 84 tangents through 5 MJX control steps of 10 physics steps each) and one of the
vmapped rollout per case.  ``--smoke``: the implicit case, K x 2 only, a 0.5 s rollout into
--out (default /tmp/jaka_margin_slices_smoke); the compiles are as long.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core, io, linear, metrics, stability  # noqa: E402

FIELDS = ("observer.l1", "observer.l2", "observer.l3", "observer.lipschitz", "observer.ndo_c1", "observer.ndo_c2",
          "controller.k1", "controller.K")
FACTORS = (0.25, 0.5, 2.0, 4.0)
CASES = {  # name -> (overrides of jaka_paper.toml, linearised?)
    "implicit": (["observer.discretization='implicit'"], True),
    "smooth": (["observer.smooth=true", "observer.eps=0.2"], True),
    "paper": ([], False),
    "smooth_tuner": (["observer.smooth=true"], True),  # eps per variant: tuner_eps
}
TUNER_EPS = {"smooth_tuner"}  # observer.eps = the tuner's: max(eps_start 0.2 s, EPS_FLOOR dt S max(l1, l2, l3))


def tuner_eps(sim_config, values):
    """diffctrl.tune.loss.smoothing's eps for each variant's l1, l2, l3 (tune_jaka.toml: eps_start =
    eps_end = 0.2 s; the floor EPS_FLOOR dt S max(l) is 0.335 s at jaka_paper.toml's l2 = 3.354)."""
    from diffctrl.tune.settings import EPS_FLOOR

    run = sim_config["run"]
    ls = [np.max(np.reshape(values[f"observer.{k}"], (len(values[f"observer.{k}"]), -1)), axis=1)
          if f"observer.{k}" in values else np.full(len(next(iter(values.values()))),
                                                     np.max(config.get_field(sim_config, f"observer.{k}")))
          for k in ("l1", "l2", "l3")]
    return np.maximum(0.2, EPS_FLOOR * run["dt"] * run["sample_every"] * np.max(np.stack(ls), axis=0))


def variants(sim_config, fields, factors):
    """[(field, factor)] with (None, 1.0) first, and the stacked gain values {field: (m, ...)}."""
    base = {f: np.asarray(config.get_field(sim_config, f), np.float64) for f in fields}
    rows = [(None, 1.0)] + [(f, x) for f in fields for x in factors]
    values = {f: np.stack([base[f] * (x if g == f else 1.0) for g, x in rows]) for f in fields}
    return rows, values


def margins(overrides, fields, factors, eps=False):
    """Per variant: max|mu| over one sampling period, the per-step radius, the residual of the
    rest state and the three states with the largest share of the top mode."""
    from jaka_stability import fixed_point, held_case

    sim, S, q_star = held_case(overrides)
    lay = linear.layout(sim.loop, sim.params)
    rows, values = variants(sim.config, fields, factors)
    if eps:
        values = {**values, "observer.eps": tuner_eps(sim.config, values)}
    build = config.param_builder(sim.config, list(values))
    use_ndo = sim.config["observer"]["use_ndo"]

    def one(g):
        params = build(g)
        c0 = fixed_point(sim.loop, params, linear.run_to(sim.loop, params, S), q_star, S, use_ndo)
        phi, end = stability.period_jacobian(sim.loop, params, c0, S, S, lay=lay)
        return phi, jnp.max(jnp.abs(lay.pack(end) - lay.pack(c0)))

    t0 = time.perf_counter()
    phis, res = jax.block_until_ready(jax.jit(jax.vmap(one))({f: jnp.asarray(v) for f, v in values.items()}))
    wall = time.perf_counter() - t0
    out = []
    for (f, x), phi, r in zip(rows, np.asarray(phis), np.asarray(res)):
        fl = stability.Floquet.from_matrix(phi, start=S, n_steps=S, dt=sim.loop.config.dt, names=lay.names)
        top = []
        if np.all(np.isfinite(phi)):
            lam, vec = np.linalg.eig(phi)
            v = np.abs(vec[:, int(np.argmax(np.abs(lam)))])
            top = [(lay.names[j], round(float(v[j] / v.sum()), 3)) for j in np.argsort(-v)[:3]]
        mu = float(np.exp(fl.log_abs[0]))
        out.append({"field": f, "factor": x, "max_abs_mu": mu, "margin": 1.0 - mu, "radius_step": fl.radius_step,
                    "angle": float(abs(fl.angle[0])), "residual": float(r), "top_states": top})
    return out, {"state_dim": lay.dim, "sample_every": S, "q_star": q_star, "seconds_with_compile": wall}


def rollouts(overrides, fields, factors, horizon=None, eps=False, lyapunov=False):
    """Per variant: the full case's status and steady mean |e| (deg) per joint."""
    extra = [f"run.horizon={horizon!r}", f"run.steady_start={horizon / 2!r}"] if horizon else []
    sim = config.load(config.packaged_config("jaka_paper.toml"), overrides + extra)
    rows, values = variants(sim.config, fields, factors)
    if eps:
        values = {**values, "observer.eps": tuner_eps(sim.config, values)}
    build = config.param_builder(sim.config, list(values))
    dtype = jnp.dtype(sim.config["run"]["dtype"])
    t0 = time.perf_counter()
    m = jax.block_until_ready(jax.jit(jax.vmap(lambda g: core.rollout(sim.loop, build(g)).metrics))(
        {f: jnp.asarray(v, dtype) for f, v in values.items()}))
    wall = time.perf_counter() - t0
    status, mae = np.asarray(m["status"]), np.asarray(m["mae_steady_deg"])
    lyap = [None] * len(rows)
    if lyapunov:  # the moving loop's own local stability: the steady window's largest FTLE (1/s)
        start = int(round(sim.config["run"]["steady_start"] / sim.loop.config.dt))
        n = sim.loop.config.n_steps - start
        lyap = np.asarray(jax.block_until_ready(jax.jit(jax.vmap(
            lambda g: stability.lyapunov_exponent(sim.loop, build(g), start, n)))(
            {f: jnp.asarray(v, dtype) for f, v in values.items()}))).tolist()
        wall = time.perf_counter() - t0
    eps_v = np.asarray(values["observer.eps"]) if eps else [None] * len(rows)
    return [{"field": f, "factor": x, "status": metrics.STATUS_NAMES[int(s)], "mae_steady_deg": e.tolist(),
             "worst_deg": float(np.max(e)) if np.all(np.isfinite(e)) else None,
             **({"eps": float(ev)} if ev is not None else {}),
             **({"lyapunov_steady": ly} if lyapunov else {})}
            for (f, x), s, e, ev, ly in zip(rows, status, mae, eps_v, lyap)], {"seconds_with_compile": wall,
                                                          "horizon": sim.config["run"]["horizon"]}


def cell(row) -> str:
    """One table cell: max|mu| (margin sign) / the rollout's status and worst steady error."""
    parts = []
    if "max_abs_mu" in row:
        mu = row["max_abs_mu"]
        parts.append(f"{mu:.4f}" if abs(mu - 1) < 0.05 else f"{mu:.3g}")  # near 1: the margin's digits
    if "status" in row:
        st = row["status"]
        parts.append(f"{row['worst_deg']:.3g}°" if st == "ok" else ("div." if st == "non-finite" else st))
    if row.get("lyapunov_steady", "-") != "-":  # null: the run diverged
        ly = row["lyapunov_steady"]
        parts.append("λ NaN" if ly is None else f"λ {ly:+.2f}/s")
    return " / ".join(parts)


def table(results, fields, factors) -> str:
    cols = sorted(set(factors) | {1.0})
    lines = []
    for case, res in results.items():
        lines += [f"**{case}** (max\\|μ\\| per sampling period / rollout: worst steady mean \\|e\\| or div. = non-finite)",
                  "", "| gain | " + " | ".join(f"×{x:g}" for x in cols) + " |", "|---" * (len(cols) + 1) + "|"]
        for f in fields:
            cells = []
            for x in cols:
                key = (None if x == 1.0 else f, x)
                r = {**res["margin"].get(key, {}), **res["rollout"].get(key, {})}
                cells.append(cell(r) if r else "")
            lines.append(f"| {f} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def figure(results, fields, factors, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lin = [c for c in results if results[c]["margin"]]
    only = [c for c in results if not results[c]["margin"]]  # rolled out only: a status grid
    n = max(len(lin) + len(only), 1)
    fig, axes = plt.subplots(1, n, figsize=(6.0 * n, 4.8), squeeze=False)
    cols = sorted(set(factors) | {1.0})
    for ax, case in zip(axes[0], lin):
        res = results[case]
        for i, f in enumerate(fields):
            xs, ys, st = [], [], []
            for x in cols:
                key = (None if x == 1.0 else f, x)
                if key in res["margin"]:
                    xs.append(x)
                    ys.append(res["margin"][key]["max_abs_mu"])
                    st.append(res["rollout"].get(key, {}).get("status"))
            color = f"C{i}"
            ax.plot(xs, ys, "-", color=color, lw=1, label=f.split(".")[1])
            for x, y, s in zip(xs, ys, st):
                ax.plot(x, y, "o" if s == "ok" else ("x" if s == "non-finite" else "s"), color=color,
                        mfc=color if s == "ok" else "none", ms=7)
        ax.axhline(1.0, color="k", lw=1.2)
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("gain × jaka_paper.toml's value")
        ax.set_ylabel("max |μ| over one 20 Hz sampling period")
        ax.set_title(f"{case}: ● rollout ok, × diverges, □ finite, not ok", fontsize=10)
        ax.legend(fontsize=7, ncol=2)
    for ax, case in zip(axes[0][len(lin):], only):
        res = results[case]["rollout"]
        code = {"ok": 0, "non-finite": 2}
        grid = np.full((len(fields), len(cols)), np.nan)
        for i, f in enumerate(fields):
            for j, x in enumerate(cols):
                r = res.get((None if x == 1.0 else f, x))
                if r:
                    grid[i, j] = code.get(r["status"], 1)
                    ax.text(j, i, f"{r['worst_deg']:.2f}°" if r["status"] == "ok" else
                            ("div." if r["status"] == "non-finite" else r["status"].replace(" ", "\n")),
                            ha="center", va="center", fontsize=7)
        ax.imshow(grid, cmap=matplotlib.colors.ListedColormap(["#9fd89f", "#f4c67a", "#f08a8a"]), vmin=0, vmax=2,
                  aspect="auto")
        ax.set_xticks(range(len(cols)), [f"×{x:g}" for x in cols])
        ax.set_yticks(range(len(fields)), [f.split(".")[1] for f in fields])
        ax.set_title(f"{case} (sign-driven, no linearisation): rollout, worst steady mean |e|", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="implicit,smooth,paper", help=f"comma-separated, of {list(CASES)}")
    ap.add_argument("--fields", default=",".join(FIELDS), help="comma-separated config fields (tuned gains)")
    ap.add_argument("--factors", type=float, nargs="+", default=list(FACTORS), help="factors besides 1")
    ap.add_argument("--out", default=None, help="folder (default experiments/results/jaka_margin_slices)")
    ap.add_argument("--smoke", action="store_true", help="implicit case, K x 2, 0.5 s rollouts (compiles as long)")
    ap.add_argument("--lyapunov", action="store_true",
                    help="also the rollout's steady-window Lyapunov exponent (stability.lyapunov_exponent, 1/s; "
                         "linearisable cases only): the moving loop's local stability")
    ap.add_argument("--replot", metavar="SLICES_JSON", help="only the table and the figure from a slices.json")
    args = ap.parse_args(argv)
    if args.replot:
        rep = io.read_json(args.replot)
        results = regroup(rep["rows"])
        out = Path(args.out or Path(args.replot).parent)
        finish(results, tuple(rep["fields"]), tuple(rep["factors"]), out)
        return 0
    cases, fields, factors = args.cases.split(","), tuple(args.fields.split(",")), tuple(args.factors)
    horizon = None
    if args.smoke:
        cases, fields, factors, horizon = ["implicit"], ("controller.K",), (2.0,), 0.5
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"unknown case(s) {bad}; choose from {list(CASES)}")
    out = Path(args.out or ("/tmp/jaka_margin_slices_smoke" if args.smoke else ROOT / "experiments/results/jaka_margin_slices"))
    rows, info = [], {}
    for case in cases:  # the rollouts first, in the configs' float32 (x64 off)
        r, info[f"{case}/rollout"] = rollouts(CASES[case][0], fields, factors, horizon, case in TUNER_EPS,
                                              args.lyapunov and CASES[case][1])
        rows += [{"case": case, "overrides": CASES[case][0], **x} for x in r]
        print(f"{case}: rollouts in {info[f'{case}/rollout']['seconds_with_compile']:.0f} s", flush=True)
    jax.config.update("jax_enable_x64", True)  # the margins in float64 (held_case)
    margin_rows = {}
    for case in cases:
        if CASES[case][1]:
            m, info[f"{case}/margin"] = margins(CASES[case][0], fields, factors, case in TUNER_EPS)
            margin_rows.update({(case, x["field"], x["factor"]): x for x in m})
            print(f"{case}: margins of {len(m)} variants in {info[f'{case}/margin']['seconds_with_compile']:.0f} s "
                  f"(d = {info[f'{case}/margin']['state_dim']})", flush=True)
    rows = [{**r, **margin_rows.get((r["case"], r["field"], r["factor"]), {})} for r in rows]
    out.mkdir(parents=True, exist_ok=True)
    io.write_json(out / "slices.json", {"rows": rows, "fields": fields, "factors": factors, "info": info,
                                         "smoke": args.smoke, **io.provenance({"base": "jaka_paper.toml"}, 0)})
    finish(regroup(rows), fields, factors, out)
    return 0


def regroup(rows) -> dict:
    """{case: {"margin": {(field, factor): row}, "rollout": {...}}} from slices.json's rows."""
    res = {}
    for r in rows:
        d = res.setdefault(r["case"], {"margin": {}, "rollout": {}})
        key = (r["field"], float(r["factor"]))
        if "max_abs_mu" in r:  # null in the JSON: a non-finite Jacobian (inf)
            d["margin"][key] = {**r, "max_abs_mu": math.inf if r["max_abs_mu"] is None else r["max_abs_mu"]}
        if r.get("status") is not None:
            d["rollout"][key] = r
    return res


def finish(results, fields, factors, out: Path) -> None:
    md = table(results, fields, factors)
    print(md)
    (out / "slices.md").write_text(md + "\n")
    figure(results, fields, factors, out / "slices.png")
    print(f"wrote {out}/slices.json, slices.md, slices.png")


if __name__ == "__main__":
    sys.exit(main())
