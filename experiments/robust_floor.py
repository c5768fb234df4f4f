"""Issue 15's robustness floor: on the held-out draws of a tune config's envelope, is tracking the
reference within 1 deg physically possible inside the actuator limits?  One table printed, JSON
written.

    PYTHONPATH=. python experiments/robust_floor.py [--config diffctrl/configs/tune_two_link_robust.toml] \
        [--n 1024] [--omega 10 20 40 80] [--json experiments/results/robust_floor/robust_floor.json]

The draws are those of ``experiments/robust_targets.py`` (the tune config's evaluation fold with
``tune.eval_batch = --n``), on the same components: the loop of the tune problem's evaluation
(``problem.loop_eval``: its plant, actuator chain and reference), its params built per draw by
``config.param_builder``.  Two measures, each for two actuator chains:

* **requirement**: the torque the drawn plant needs to follow the reference exactly, by inverse
  dynamics along it, tau_req = (1 + delta)(M x_d'' + C(x_d, x_d') x_d' + G) + b x_d' - tau_d(t)
  with the true arm (``two_link.MODEL.terms``, checked against ``two_link.acceleration``: the
  plant then gives x_d'' back), against the torque the chain can apply: ``physical`` =
  [-tau_max, tau_max] (the drive's saturation, whatever the command), ``chain`` = the range of the
  shipped chain (the controller's demand w clipped to +-tau_max, inverted with the *nominal*
  deadzone, applied through the *true* one and the saturation: ``loop.actuator.step`` over a grid
  of w).  A draw is *infeasible* when tau_req leaves that range somewhere in the steady window.
* **oracle**: computed torque with the true model, the true disturbance and the true state (no
  noise), tau = (1 + delta)(M a + C q' + G) + b q' - tau_d, a = x_d'' - Kd e' - Kp e, Kp = w^2,
  Kd = 2 w for each w of ``--omega``, from the draw's q0, through the actuator component with the
  true deadzone as its compensator model (``physical``: applied = sat(tau)), or with tau first
  clipped to the shipped chain's range (``chain``).  Per draw the best w counts: the fraction of
  draws whose best oracle still has steady MAE above a level is the floor at that level.

The last table splits the infeasible / oracle-failing draws by the envelope's fields (their
median against all draws' median): what sets the floor.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import diffctrl  # noqa: E402,F401
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, io  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402
from diffctrl.feasibility import chain_range, oracle, requirement  # noqa: E402  (the measures, in the library)

LEVELS = (0.1, 1.0, 10.0)
CHAINS = ("physical", "chain")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(config.packaged_config("tune_two_link_robust.toml")))
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--omega", type=float, nargs="+", default=[10.0, 20.0, 40.0, 80.0],
                    help="oracle bandwidths (rad/s): Kp = w^2, Kd = 2 w")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--json", help="write the tables here")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # the robust config's draws are float64 (as robust_targets.py)

    cfg = config.validate(config.load_raw(args.config, [f"tune.eval_batch={args.n}"] + args.set),
                          extra_sections=("tune",))
    problem = tuning.make_problem(cfg)
    if problem.cfg["plant"]["kind"] != "two_link":
        raise SystemExit("error: plant.kind: robust_floor.py needs the two_link plant, got "
                         f"{problem.cfg['plant']['kind']!r}")
    loop = problem.loop_eval
    lc = loop.config
    vals, _ = problem.sets["eval"]
    build = config.param_builder(problem.cfg, problem.spec.paths)
    steady = slice(lc.steady_step, lc.n_steps)
    t0 = time.perf_counter()

    def per_draw(v):
        params = build(v)
        tau, resid = requirement(loop, params)
        lo, hi = chain_range(loop, params)
        tm = params.actuator.tau_max
        ts = tau[steady]
        # how far the requirement reaches past each chain's range (> 1: infeasible), per joint
        over_phys = jnp.max(jnp.abs(ts), axis=0) / tm
        over_chain = jnp.maximum(jnp.max(ts, axis=0) / hi, jnp.min(ts, axis=0) / lo)
        # over the whole run too (the start, where the arm must first reach the reference, excluded:
        # the requirement along the reference itself)
        return dict(tau_req_max=jnp.max(ts, axis=0), tau_req_min=jnp.min(ts, axis=0),
                    chain_lo=lo, chain_hi=hi, over_physical=over_phys, over_chain=over_chain,
                    resid=jnp.max(resid))

    req = jax.device_get(jax.jit(jax.vmap(per_draw))(vals))
    t_req = time.perf_counter() - t0
    resid = float(np.max(req["resid"]))
    n = args.n
    infeasible = {"physical": np.max(req["over_physical"], axis=1) > 1.0,
                  "chain": np.max(req["over_chain"], axis=1) > 1.0}

    # the oracle: every bandwidth, both chains
    t1 = time.perf_counter()
    maes = {c: [] for c in CHAINS}
    for c in CHAINS:
        for w in args.omega:
            def one(v, lo, hi, w=w, c=c):
                params = build(v)
                if c == "physical":
                    tm = params.actuator.tau_max
                    lo, hi = -tm, tm
                return oracle(loop, params, w, lo, hi)
            mae, finite = jax.device_get(jax.jit(jax.vmap(one))(vals, req["chain_lo"], req["chain_hi"]))
            mae = np.where(finite[:, None], mae, np.inf).max(axis=1)
            maes[c].append(mae)
    t_orc = time.perf_counter() - t1
    best = {c: np.min(np.stack(maes[c]), axis=0) for c in CHAINS}

    rows = []
    for c in CHAINS:
        row = {"chain": c, "n": n, "infeasible (requirement)": float(np.mean(infeasible[c]))}
        for i, w in enumerate(args.omega):
            row[f"oracle w={w:g} > 1 deg"] = float(np.mean(~(maes[c][i] <= 1.0)))
        for lv in LEVELS:
            row[f"floor > {lv:g} deg"] = float(np.mean(~(best[c] <= lv)))
        row["best oracle median MAE (deg)"] = float(np.median(best[c]))
        rows.append(row)

    run = problem.cfg["run"]
    print(f"\n{n} held-out draws of {args.config}'s [tune.vary]; dt = {run['dt']:g} s, {run['horizon']:g} s, "
          f"steady t >= {run['steady_start']:g} s; inverse dynamics residual {resid:.1e} rad/s^2; "
          f"{t_req:.0f} s requirement + {t_orc:.0f} s oracles")
    keys = list(rows[0])
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys))

    tau_max = np.asarray(problem.cfg["actuator"]["tau_max"], np.float64)
    print(f"\nrequired torque over the steady window (N.m; tau_max = {tau_max.tolist()}): "
          f"max {np.max(req['tau_req_max'], axis=0).round(1).tolist()}, "
          f"min {np.min(req['tau_req_min'], axis=0).round(1).tolist()}; the shipped chain reaches "
          f"[{np.min(req['chain_lo'], axis=0).round(1).tolist()} .. {np.max(req['chain_lo'], axis=0).round(1).tolist()}]"
          f" below and [{np.min(req['chain_hi'], axis=0).round(1).tolist()} .. "
          f"{np.max(req['chain_hi'], axis=0).round(1).tolist()}] above (range over draws)")

    # what the failing draws have in common
    out = {"rows": rows, "n": n, "config": args.config, "set": args.set, "omega": args.omega,
           "inverse_dynamics_residual": resid, "wall_s": {"requirement": t_req, "oracle": t_orc},
           "per_draw": {"infeasible_physical": infeasible["physical"], "infeasible_chain": infeasible["chain"],
                        "oracle_best_mae_physical": best["physical"], "oracle_best_mae_chain": best["chain"],
                        "over_physical": req["over_physical"], "over_chain": req["over_chain"],
                        "chain_lo": req["chain_lo"], "chain_hi": req["chain_hi"]}}
    print("\nwhat sets it: median of each drawn field (max over joints) among the draws that fail, against all draws")
    groups = {"infeasible physical": infeasible["physical"], "infeasible chain": infeasible["chain"],
              "oracle physical > 1 deg": ~(best["physical"] <= 1.0), "oracle chain > 1 deg": ~(best["chain"] <= 1.0)}
    desc = {}
    for name, sel in groups.items():
        d = {"count": int(sel.sum())}
        for k, v in vals.items():
            v = np.asarray(v, np.float64).reshape(n, -1)
            vmax = v.max(axis=1) if k != "actuator.b_l" else v.min(axis=1)  # b_l: the widest (most negative)
            d[k] = f"{np.median(vmax[sel]):.3g} (all {np.median(vmax):.3g})" if sel.any() else "-"
        desc[name] = d
        print(f"{name}: " + "; ".join(f"{k}: {x}" for k, x in d.items()))
    out["failing"] = desc
    out["provenance"] = io.provenance(cfg, cfg["run"]["seed"])
    if args.json:
        write_compact(args.json, out)
    return 0


def write_compact(path, obj) -> None:
    """Compact JSON, floats to 6 significant digits (the per-draw arrays are 1024 long), atomically."""
    def six(x):
        if isinstance(x, dict):
            return {k: six(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [six(v) for v in x]
        if isinstance(x, float) and np.isfinite(x):
            return float(f"{x:.6g}")
        return x
    io.write_text(path, json.dumps(six(io.to_jsonable(obj)), separators=(",", ":")))


if __name__ == "__main__":
    raise SystemExit(main())
