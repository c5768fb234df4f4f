"""The tuner's start-up cliff, measured: 1-D slices of the training loss of
``diffctrl/configs/tune_two_link.toml`` (the tuning rollouts: implicit observer, dt = 2e-3, 4 s,
steady window t >= 3 s, 32 scenarios) from the starting gains along

* the first Levenberg-Marquardt step (the damped Gauss-Newton direction at the start, mu = mu0),
  which crosses the cliff, and
* each tuned field alone (its log-gain from -3 to +3),

and, for one training scenario on either side of the cliff along the LM direction, the start-up
trajectories: tracking error, the observer's velocity error, the commanded torque (saturation).
Prints a table; writes a JSON with provenance and a figure.

    PYTHONPATH=. python experiments/tune_cliff.py [--out experiments/results/tune_cliff] [--smoke] [--set K=V ...]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from diffctrl import config, io  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402
from diffctrl.provenance import provenance  # noqa: E402
from diffctrl.tune import loss as loss_lib  # noqa: E402
from diffctrl.tune.lm import LM  # noqa: E402

WINDOW = 2.0  # s of start-up recorded and drawn
SMOKE = ["tune.batch=2", "tune.val_batch=0", "tune.eval_batch=0", "tune.run.horizon=0.4", "tune.run.steady_start=0.2",
         "run.horizon=0.4", "run.steady_start=0.2", "task.track_tol_deg=360.0"]  # the window holds start-up


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="tune_two_link.toml")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/tune_cliff"))
    ap.add_argument("--points", type=int, default=21, help="points per slice")
    ap.add_argument("--smoke", action="store_true", help="tiny rollouts and batch, a few points (for the tests)")
    ap.add_argument("--set", action="append", default=[], metavar="K=V",
                    help="a config override, e.g. reference.blend_time=1.0 (the blended start)")
    args = ap.parse_args()
    out = Path(args.out)
    io.prepare_folder(out)
    sets = ['tune.method="lm"'] + (SMOKE if args.smoke else []) + args.set
    n_pts = 3 if args.smoke else args.points
    cfg = config.validate(config.load_raw_for_cli(args.config, sets), extra_sections=("tune",))
    p = tuning.make_problem(cfg)
    scales = tuning.initial_scales(p)
    m = LM(p, scales, 1)
    m.init(p.initial_theta())
    x0, unravel = ravel_pytree(p.initial_theta())
    x0 = np.asarray(x0, np.float64)
    names = sorted(p.shapes)  # ravel_pytree's order: the dict's sorted keys
    H, g, _, _ = jax.device_get(m.normal(jnp.asarray(x0, p.dtype)))
    H, g = np.asarray(H, np.float64), np.asarray(g, np.float64)
    lam, mu0 = m.opts["prior"], m.opts["mu0"]
    d = -np.linalg.solve(H + lam * np.eye(m.dim) + mu0 * np.diag(np.diag(H)), g)

    def slice_(direction, ts):
        X = x0[None] + np.asarray(ts)[:, None] * direction[None]
        loss, n_ok = jax.device_get(m.fitness(jnp.asarray(X, p.dtype)))
        return np.asarray(loss, np.float64).tolist(), np.asarray(n_ok).tolist()

    ts = np.linspace(0.0, 0.5, n_pts)
    lm_loss, lm_ok = slice_(d, ts)
    print(f"first LM step at the start (mu = {mu0}), in log-gain: " +
          ", ".join(f"{k} {v:+.2f}" for k, v in zip(names, d)))
    print(f"{'t':>6} {'loss':>8} {'ok':>4}")
    for t, lo, ok in zip(ts, lm_loss, lm_ok):
        print(f"{t:6.3f} {lo:8.4f} {ok:4d}")
    ss = np.linspace(-3.0, 3.0, n_pts)
    fields = {}
    for i, k in enumerate(names):
        e = np.zeros(m.dim)
        e[i] = 1.0
        lo, ok = slice_(e, ss)
        fields[k] = {"loss": lo, "n_ok": ok}
    print(f"\nper field, log-gain offset from the start (loss / ok of {p.settings.batch}):")
    print(f"{'field':22s} " + " ".join(f"{s:>9.2f}" for s in ss[:: max(1, n_pts // 7)]))
    for k, v in fields.items():
        sel = slice(None, None, max(1, n_pts // 7))
        print(f"{k:22s} " + " ".join(f"{lo:6.3f}/{ok:<2d}" for lo, ok in zip(v["loss"][sel], v["n_ok"][sel])))

    # one training scenario on either side of the cliff along the LM direction
    cliff = next((i for i, ok in enumerate(lm_ok) if ok < lm_ok[0]), len(ts) - 1)
    t_ok, t_bad = ts[max(cliff - 1, 0)], ts[cliff]
    vals, keys = p.sets["train"]
    ok0 = np.asarray(jax.device_get(jax.jit(lambda x: jax.vmap(
        lambda v, k: loss_lib.run_scenario(p, p.loop_forward, unravel(x), p.settings.eps_end, v, k)[0]["status"])(vals, keys))(
        jnp.asarray(x0 + t_bad * d, p.dtype))))
    i = int(np.argmax(ok0 != 0)) if (ok0 != 0).any() else 0  # a scenario that fails past the cliff
    run = jax.jit(lambda x, v, k: loss_lib.run_scenario(p, p.loop_forward, unravel(x), p.settings.eps_end, v, k, trajectory=True))
    sides = {}
    for name, t in (("before", t_ok), ("after", t_bad)):
        mt, tr = jax.device_get(run(jnp.asarray(x0 + t * d, p.dtype), jax.tree.map(lambda a: a[i], vals), keys[i]))
        tt = np.asarray(tr.t)
        early = tt < WINDOW
        sides[name] = {
            "t_along": float(t), "status": int(mt["status"]), "first_nonfinite_t": float(mt["first_nonfinite_t"]),
            "max_obs_qd_err_start": float(np.nanmax(np.abs(np.asarray(tr.qd_hat) - np.asarray(tr.qd))[early])),
            "max_obs_q_err_start": float(np.nanmax(np.abs(np.asarray(tr.q_hat) - np.asarray(tr.q))[early])),
            "saturated_frac_first_0.3s": float(np.mean(np.abs(np.asarray(tr.tau_cmd))[tt < 0.3] >= 0.999 * 50.0)),
            "trajectory": {"t": tt[early].tolist(), "e": (np.asarray(tr.q) - np.asarray(tr.xd))[early].tolist(),
                           "qd_err": (np.asarray(tr.qd_hat) - np.asarray(tr.qd))[early].tolist(),
                           "tau_cmd": np.asarray(tr.tau_cmd)[early].tolist()},
        }
        s = sides[name]
        print(f"\n{name} the cliff (t = {t:.3f} along the LM step), training scenario {i}: status {s['status']}, "
              f"max |qd_hat - qd| over t < {WINDOW} s {s['max_obs_qd_err_start']:.3g} rad/s, max |q_hat - q| "
              f"{s['max_obs_q_err_start']:.3g} rad, saturated {100 * s['saturated_frac_first_0.3s']:.0f} % of t < 0.3 s, "
              f"first non-finite t {s['first_nonfinite_t']:.3f} s")
    result = {**provenance(cfg, cfg["run"]["seed"], smoke=args.smoke), "fields_order": names,
              "lm_direction": d.tolist(), "lm_slice": {"t": ts.tolist(), "loss": lm_loss, "n_ok": lm_ok},
              "field_slices": {"offset": ss.tolist(), **fields}, "scenario": i, "sides": sides,
              "overrides": args.set, "cliff_crossed": bool(min(lm_ok) < lm_ok[0])}
    io.write_json(out / "tune_cliff.json", result)
    _figure(out / "tune_cliff.png", result)
    print(f"\nwrote {out / 'tune_cliff.json'} and {out / 'tune_cliff.png'}")
    return 0


def _figure(path, r):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 3, figsize=(15, 7))
    a = ax[0, 0]
    a.plot(r["lm_slice"]["t"], r["lm_slice"]["loss"], "o-", label="training loss")
    a2 = a.twinx()
    a2.plot(r["lm_slice"]["t"], r["lm_slice"]["n_ok"], "s--", color="tab:red", label="ok rollouts")
    a.set_xlabel("fraction of the first LM step (log-gains)")
    a.set_ylabel("training loss (1 = starting gains)")
    a2.set_ylabel("ok rollouts", color="tab:red")
    a.set_title("along the first LM step")
    for a, group in ((ax[0, 1], ("controller.K", "controller.k1", "observer.ndo_c1", "observer.ndo_c2")),
                     (ax[0, 2], ("observer.l1", "observer.l2", "observer.l3", "observer.lipschitz"))):
        for k in group:
            a.plot(r["field_slices"]["offset"], r["field_slices"][k]["loss"], label=k)
        a.set_xlabel("log-gain offset from the start (one field)")
        a.set_ylabel("training loss (10 = every rollout failed)")
        a.set_yscale("log")
        a.set_title("one field at a time")
        a.legend(fontsize=7)
    for col, (key, lab, scale) in enumerate((("e", "tracking error q1 - x_d1 (deg)", 180 / np.pi),
                                             ("qd_err", "observer velocity error, joint 1 (rad/s)", 1.0),
                                             ("tau_cmd", "commanded torque, joint 1 (N·m)", 1.0))):
        a = ax[1, col]
        for side, style in (("before", "-"), ("after", "--")):
            tr = r["sides"][side]["trajectory"]
            y = np.asarray(tr[key], np.float64) * scale
            where = f"{side} the cliff" if r.get("cliff_crossed", True) else "along the step"
            a.plot(tr["t"], np.clip(y[:, 0], -1e3, 1e3), style, label=f"{where} (t = {r['sides'][side]['t_along']:.3f})")
        a.set_xlabel("t (s)")
        a.set_ylabel(lab)
        if key != "tau_cmd":
            a.set_yscale("symlog", linthresh=1e-2)
        a.legend(fontsize=7)
    extra = f" with {', '.join(r['overrides'])}" if r.get("overrides") else ""
    lost = "" if r.get("cliff_crossed", True) else ": no rollout lost along the LM step"
    fig.suptitle(f"The start-up cliff of tune_two_link.toml{extra} (training scenario {r['scenario']}){lost}")
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
