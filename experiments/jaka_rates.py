"""JAKA Zu 7 tracking error against the position sampling rate: what sets the floor at 20 Hz.

Runs diffctrl/configs/jaka_paper.toml (Eq. (54), 20 s, steady window t >= 5 s) at
* 100 Hz control with sampling 20, 25, 50, 100 Hz (run.sample_every = 5, 4, 2, 1), and
* control = sampling at 20, 50, 100, 200, 500, 1000 Hz (run.dt = 1/f, physics step 1 ms),
for each gain set (the paper config's, the tuned jaka_paper_tuned.toml's, the 1 kHz config's)
and each observer discretization (explicit, implicit), all gain sets of one rate and observer in
one vmapped batch.  Prints per-joint steady mean |e| (deg) with the reference scales of the
sampling period h = 1/f_s:

* ZOH bound  h/2 mean_t |dx_d/dt|: the mean error of a zero-order-held measurement at the
  reference's speed (what a loop that only held its samples could not see);
* 2nd order  h^2/6 mean_t |d2x_d/dt2|: the same for a predictor that knew position and
  velocity at every sample but not the acceleration (the observer predicts with its model
  between samples, so its floor sits between the two);
* lag        h_c mean_t |dx_d/dt| (h_c = 1/f_ctrl): the error of a loop that regulates its
  one-step prediction for t_k + h_c against x_d(t_k) (observer.aligned = false), e = -h_c x_d'.

    PYTHONPATH=. python experiments/jaka_rates.py [--quick] [--out experiments/results/jaka_rates/jaka_rates.json]
    PYTHONPATH=. python experiments/jaka_rates.py --base jaka_paper_kf.toml --observers kalman --aligned true
        --gains paper --rates 100/20,...   (the Kalman observer, issue 27 item 3; the named sets' k1, K)
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from diffctrl import xla_flags

xla_flags.apply_defaults()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core, io  # noqa: E402
from diffctrl import references  # noqa: E402
from diffctrl.config import kinds  # noqa: E402
from diffctrl.plants.mjx_arm import rate_overrides  # noqa: E402  (the run.* of each rate)

ROOT = Path(__file__).resolve().parents[1]
GAIN_FIELDS = ("observer.l1", "observer.l2", "observer.l3", "observer.lipschitz", "observer.ndo_c1",
               "observer.ndo_c2", "controller.k1", "controller.K")
GAIN_SETS = {"paper": "jaka_paper.toml", "tuned": "jaka_paper_tuned.toml", "1kHz": "jaka_1khz.toml"}
# (label, control Hz, sampling Hz)
RATES = [("100/20", 100, 20), ("100/25", 100, 25), ("100/50", 100, 50), ("100/100", 100, 100),
         ("20/20", 20, 20), ("50/50", 50, 50), ("200/200", 200, 200), ("500/500", 500, 500),
         ("1000/1000", 1000, 1000)]
QUICK = [("100/20", 100, 20), ("100/100", 100, 100), ("1000/1000", 1000, 1000)]


def reference_scales(cfg: dict, f_samp: float, f_ctrl: float | None = None) -> dict:
    """diffctrl.references.sampling_scales over the config's steady window (the lag: the prediction
    for t_k + h_c, observer.aligned = false, regulated against x_d(t_k))."""
    p = kinds.reference_params(cfg["reference"], np.float64)
    return references.sampling_scales(p, cfg["run"]["steady_start"], cfg["run"]["horizon"], f_samp, f_ctrl)


def gain_sets(names) -> dict:
    out = {}
    for name in names:
        path = config.packaged_config(GAIN_SETS[name])
        if not path.exists():
            print(f"({GAIN_SETS[name]} not packaged: skipping the {name!r} gains)")
            continue
        cfg = config.load(path).config
        n = len(cfg["plant"]["q0"])
        out[name] = {f: np.broadcast_to(np.asarray(config.get_field(cfg, f), np.float64), (n,)) for f in GAIN_FIELDS}
    return out


def grid_sets(paper: dict) -> dict:
    """A grid around the paper config's gains (one vmapped batch with the named sets): Levant's
    (2, 1.5, 1.1) or the paper's (10, 15, 15) with L in {2, 4, 8, 16}, NDO (c1, c2) in
    {(20, 4), (40, 400)}, k1 in {10, 30} with K_i = k1 M_ii + 2 sqrt(M_ii) (M_ii recovered
    from the paper config's K at its k1, the rule of jaka_paper.toml)."""
    k1p = float(paper["controller.k1"][0])
    s = (-2.0 + np.sqrt(4.0 + 4.0 * k1p * paper["controller.K"])) / (2.0 * k1p)  # sqrt(M_ii)
    out = {}
    for ln, ls in (("lev", (2.0, 1.5, 1.1)), ("pap", (10.0, 15.0, 15.0))):
        for L in (2.0, 4.0, 8.0, 16.0):
            for c1, c2 in ((20.0, 4.0), (40.0, 400.0)):
                for k1 in (10.0, 30.0):
                    g = dict(paper)
                    for f, v in zip(("observer.l1", "observer.l2", "observer.l3"), ls):
                        g[f] = np.full_like(paper[f], v)
                    g["observer.lipschitz"] = np.full_like(paper["observer.lipschitz"], L)
                    g["observer.ndo_c1"] = np.full_like(paper["observer.ndo_c1"], c1)
                    g["observer.ndo_c2"] = np.full_like(paper["observer.ndo_c2"], c2)
                    g["controller.k1"] = np.full_like(paper["controller.k1"], k1)
                    g["controller.K"] = k1 * s * s + 2.0 * s
                    out[f"grid:{ln},L={L:g},c={c1:g}/{c2:g},k1={k1:g}"] = g
    return out


def run_rate(overrides: list[str], sets: dict, base: str = "jaka_paper.toml"):
    """Metrics of every gain set (one vmapped batch) for one rate / observer setting."""
    sim = config.load(config.packaged_config(base), overrides)
    build = config.param_builder(sim.config, list(GAIN_FIELDS))
    names = list(sets)
    stacked = {f: jnp.asarray(np.stack([sets[s][f] for s in names]), jnp.float32) for f in GAIN_FIELDS}
    f = jax.jit(jax.vmap(lambda g: core.rollout(sim.loop, build(g)).metrics))
    t0 = time.perf_counter()
    m = jax.tree.map(np.asarray, jax.block_until_ready(f(stacked)))
    wall = time.perf_counter() - t0
    return sim.config, {s: {"mae_steady_deg": m["mae_steady_deg"][i].tolist(), "mae_deg": m["mae_deg"][i].tolist(),
                            "status": int(m["status"][i]), "tau_peak": m["tau_peak"][i].tolist(),
                            "chatter": float(m["chatter"][i])} for i, s in enumerate(names)}, wall


def fmt(v):
    return " ".join(f"{x:7.4f}" if (x is not None and math.isfinite(x) and abs(x) < 1e3) else "  (div)"
                    for x in v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="three rates only (100/20, 100/100, 1000/1000)")
    ap.add_argument("--rates", default="", help="comma-separated labels of RATES, e.g. 100/20,1000/1000")
    ap.add_argument("--gains", default="paper,tuned,1kHz", help="comma-separated gain sets")
    ap.add_argument("--observers", default="explicit,implicit")
    ap.add_argument("--aligned", default="false", help="observer.aligned values, comma-separated (false: the "
                    "config's one-step prediction; true: the estimate for t_k)")
    ap.add_argument("--grid", action="store_true", help="also a 32-point gain grid (grid_sets), best ok one printed")
    ap.add_argument("--base", default="jaka_paper.toml",
                    help="the packaged config each row starts from (jaka_paper_kf.toml: the Kalman observer's "
                         "kf_order, kf_q, kf_r with --observers kalman --aligned true)")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/jaka_rates/jaka_rates.json"))
    args = ap.parse_args()
    sets = gain_sets(args.gains.split(","))
    if args.grid:
        sets.update(grid_sets(gain_sets(["paper"])["paper"]))
    rows = []
    print(f"{'ctrl/samp Hz':>12s} {'observer':9s} {'gains':6s} {'status':>6s}  steady mean |e| q1..q6 (deg)"
          f"{'':22s} max   compile+run s")
    rates = QUICK if args.quick else RATES
    if args.rates:
        rates = [r for r in RATES if r[0] in args.rates.split(",")]
    for label, fc, fs in rates:
        scales = None
        for obs, aligned in [(o, a) for o in args.observers.split(",") for a in args.aligned.split(",")]:
            ov = rate_overrides(fc, fs) + [f"observer.discretization={obs!r}", f"observer.aligned={aligned}"]
            cfg, res, wall = run_rate(ov, sets, args.base)
            scales = scales or reference_scales(cfg, fs, fc)
            best = None
            for name, r in res.items():
                mx = max(r["mae_steady_deg"]) if all(math.isfinite(x) for x in r["mae_steady_deg"]) else math.inf
                mx = mx if r["status"] == 0 else math.inf
                rows.append({"rate": label, "control_hz": fc, "sampling_hz": fs, "observer": obs, "aligned": aligned == "true",
                             "gains": name,
                             "overrides": ov, "wall_s": wall, "max_mae_steady_deg": mx, **r, **scales})
                if name.startswith("grid:"):
                    best = best if (best is not None and best[1] <= mx) else (name, mx, r)
                    continue
                st = "ok" if r["status"] == 0 else "FAIL"
                print(f"{label:>12s} {obs[:4] + ('/al' if aligned == 'true' else ''):9s} {name:6s} {st:>6s}  {fmt(r['mae_steady_deg'])}  {mx:7.4f}  {wall:6.1f}",
                      flush=True)
            if best is not None:
                n_ok = sum(1 for n, r in res.items() if n.startswith("grid:") and r["status"] == 0)
                st = "ok" if math.isfinite(best[1]) else "FAIL"
                print(f"{label:>12s} {obs[:4] + ('/al' if aligned == 'true' else ''):9s} {'grid':6s} {st:>6s}  "
                      f"{fmt(best[2]['mae_steady_deg'])}  {best[1]:7.4f}  best of the grid ({n_ok}/32 ok): {best[0]}")
        print(f"{label:>12s} {'ZOH h/2|xd_dot|':23s}  {fmt(scales['zoh_deg'])}")
        print(f"{label:>12s} {'h^2/6|xd_ddot|':23s}  {fmt(scales['second_order_deg'])}")
        print(f"{label:>12s} {'lag h_c|xd_dot|':23s}  {fmt(scales['lag_deg'])}")
    io.write_json(args.out, {"base": args.base, "gain_fields": list(GAIN_FIELDS), "gains": {k: {f: v.tolist() for f, v in g.items()}
                                                                        for k, g in sets.items()},
                             "rows": rows, "provenance": io.provenance(None, 0)})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
