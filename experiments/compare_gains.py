"""How the baseline gains of diffctrl/configs/compare_two_link.toml were chosen: a grid search per
baseline on the comparison case itself, every grid run as one vmapped batch.

Protocol (docs/paper-notes.md (section "Baselines")): for each baseline, over the grid below, pick the gains with
the lowest steady-state MAE (mean over joints) among rollouts that finish with status ok and
whose torque in the steady window is no rougher than the proposed method's (chatter_steady, the
mean squared per-step change of the commanded torque for t >= run.steady_start, <= the proposed
method's on the same case).  The full-run chatter is not used: it is dominated by the 2 rad
start-up, where every method saturates and the commanded torque beyond the limit is clipped.
Admissible points within 5 % of the best steady MAE count as equally accurate, and the one with
the smoothest steady torque among them is taken (so a grid edge far past the accuracy floor is
not chosen for a 1 % gain).  Tuning on the evaluation
case itself favours the baselines, which is the conservative direction for the paper's claim.

    PYTHONPATH=. python3 experiments/compare_gains.py [--set KEY=VALUE ...] [--methods a,b]

Prints, per baseline, every grid point (best first) and the chosen gains next to the config's.
"""
from __future__ import annotations

import argparse
import itertools
import time

from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()  # first, before jax is imported: the CLI's XLA flags

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, scenarios  # noqa: E402
from diffctrl import compare, io, runner  # noqa: E402

# controller field -> values; the Cartesian product is searched.  Error dynamics are kept no
# faster than the proposed method's outer loop (k1 = 100 1/s): Λ <= 100 1/s, computed torque
# ω = sqrt(Kp) <= 100 rad/s, PD Kp <= 6400 N·m/rad (ω = sqrt(Kp / M11) ≈ 100 rad/s for joint 1 at
# q2 = 0).  Without such a cap PD and computed torque keep improving with stiffness in this
# noise-free simulation (PD Kp = 12800: 0.028° / 0.028° steady, at the limit 22 % of the time).
# Adaptation rates are limited by the smoothness budget only; K_D = K_v = 10 N·m·s/rad throughout.
GRIDS = {
    "nn_adaptive": {"lam": [5.0, 10.0, 20.0], "gamma": [0.0, 300.0, 1000.0, 3000.0, 10000.0]},
    "robust_adaptive": {"lam": [10.0, 20.0, 50.0, 100.0], "phi": [0.2, 0.5, 1.0, 2.0], "gamma": [0.0, 10.0, 100.0]},
    "fuzzy_adaptive": {"lam": [10.0, 20.0, 50.0], "gamma": [0.0, 1e4, 1e5, 1e6, 1e7]},
    "pd_gravity": {"Kp": [400.0, 800.0, 1600.0, 3200.0, 6400.0], "Kd": [10.0, 20.0, 40.0]},
    "computed_torque": {"Kp": [900.0, 2500.0, 4900.0, 10000.0, 22500.0], "Kd": [60.0, 100.0, 140.0, 200.0, 300.0]},
}
TIE = 0.05  # admissible points within 5 % of the best steady MAE count as equal: take the smoothest


def grid_metrics(method: compare.Method, grid: dict) -> tuple[list[tuple], dict]:
    cfg = method.sim.config
    spec = scenarios.parse(cfg, {f"controller.{k}": {"dist": "grid", "values": v, "per_joint": False}
                                 for k, v in grid.items()})
    sample = scenarios.params_sampler(cfg, spec)
    key = jax.random.PRNGKey(method.sim.seed)
    idx = jnp.arange(spec.grid_size)
    params = jax.vmap(lambda i: sample(key, i))(idx)
    res = runner.jitted_batch(method.sim.loop)(params, jnp.broadcast_to(key, (spec.grid_size, *key.shape)))
    return list(itertools.product(*grid.values())), {k: np.asarray(v) for k, v in res.metrics.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--methods", default=",".join(GRIDS))
    args = ap.parse_args()
    _, methods = compare.load_methods(config.load_raw(compare.default_config_path(), args.set))
    by_name = {m.name: m for m in methods}
    ref = io.metrics_report(runner.run(methods[0].sim).metrics)
    budget = ref["chatter_steady"]
    print(f"reference {methods[0].name}: steady MAE {np.round(ref['mae_steady_deg'], 4)} deg, "
          f"chatter_steady {budget:.4g} (the budget)\n")
    for name in args.methods.split(","):
        m = by_name[name]
        grid = GRIDS[m.sim.config["controller"]["kind"]]
        t0 = time.perf_counter()
        points, met = grid_metrics(m, grid)
        wall = time.perf_counter() - t0
        ss = met["mae_steady_deg"].mean(axis=1)
        ok = (met["status"] == 0) & (met["chatter_steady"] <= budget)
        order = np.lexsort((ss, ~ok))
        print(f"## {name}: {len(points)} rollouts in {wall:.0f} s (one batch)")
        print(" | ".join(grid) + " | steady MAE q1 / q2 (deg) | MAE q1 / q2 | chatter_steady | at limit % | status"
              " | admissible")
        for i in order:
            mae_ss, mae = met["mae_steady_deg"][i], met["mae_deg"][i]
            print(" | ".join(f"{v:g}" for v in points[i]) + f" | {mae_ss[0]:.4f} / {mae_ss[1]:.4f} | "
                  f"{mae[0]:.3f} / {mae[1]:.3f} | {met['chatter_steady'][i]:.4g} | "
                  f"{100 * met['sat_frac'][i].max():.2f} | {int(met['status'][i])} | {'yes' if ok[i] else 'no'}")
        best = None
        if ok.any():
            near = ok & (ss <= (1.0 + TIE) * ss[ok].min())
            best = points[int(np.argmin(np.where(near, met["chatter_steady"], np.inf)))]
        current = tuple(m.sim.config["controller"][k] for k in grid)
        print(f"chosen: {dict(zip(grid, best)) if best else 'none admissible'}; "
              f"config has {dict(zip(grid, current))}\n", flush=True)


if __name__ == "__main__":
    main()
