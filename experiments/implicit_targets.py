"""Issue 13's targets for the implicit observer, measured: one script, tables printed.

    python experiments/implicit_targets.py [--parts mae,grad,speed] [--amplitudes 16]
                                           [--ndo exact] [--dt 1e-3]

  mae    paper case (20 s, float32, exact observer): steady MAE of the explicit form at
         dt = 1e-4 (today's default) against the implicit form at 1e-3, 2e-3, 5e-3 with each
         NDO step, and the explicit form at the coarse steps;
  grad   exact loop (no smoothing), implicit at --dt, 5 s paper case: d J / d gain for l1, l2,
         l3, ndo_c1, ndo_c2, k1, K (shared by both joints) at --amplitudes disturbance
         amplitudes in [9.9, 10.1]: reverse mode in float32 and float64 against float64 central
         differences (relative step 1e-4), for J = mse_steady (t >= 2 s) and J = mse (whole run);
  speed  the 20 s metrics-only rollout: today's default (explicit, 1e-4) against the implicit
         form at --dt, best of 3 in the same process (a ratio; absolute times are lower bounds
         on a loaded machine).
JAKA (MJX, slow on CPU) is measured with `python -m diffctrl.cli reproduce jaka --set ...`.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import diffctrl  # noqa: E402,F401

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core  # noqa: E402
from diffctrl import runner as common  # noqa: E402

GAINS = ["observer.l1", "observer.l2", "observer.l3", "observer.ndo_c1", "observer.ndo_c2",
         "controller.k1", "controller.K"]
PAPER = (0.0053, 0.0044)  # issue 13: explicit, dt = 1e-4, float64


def case(disc, dt, ndo="euler", *extra):
    se = max(1, int(round(1e-2 / dt)))
    return config.load(None, [f"run.dt={dt}", f"run.save_every={se}", f"observer.discretization='{disc}'",
                              f"observer.ndo_discretization='{ndo}'", *extra])


def part_mae(args):
    print("\nPaper case, 20 s, float32, exact observer: steady MAE (deg), t >= 5 s")
    print(f"{'form':9} {'NDO':8} {'dt':>7} {'joint 1':>9} {'joint 2':>9} {'/ base 1':>9} {'/ base 2':>9} status")
    rows = [("explicit", 1e-4, "euler")] + [("implicit", dt, n) for dt in (1e-3, 2e-3, 5e-3)
                                            for n in ("euler", "implicit", "exact")]
    rows += [("implicit", dt, "euler") for dt in (2.5e-3, 4e-3, 1e-2)]
    rows += [("explicit", 5e-4, "euler"), ("explicit", 1e-3, "euler")]
    base = None
    for disc, dt, ndo in rows:
        m = common.run(case(disc, dt, ndo)).metrics
        mae = np.asarray(m["mae_steady_deg"], np.float64)
        base = mae if base is None else base
        r = mae / base
        print(f"{disc:9} {ndo:8} {dt:7.0e} {mae[0]:9.5f} {mae[1]:9.5f} {r[0]:9.3f} {r[1]:9.3f} {int(m['status'])}",
              flush=True)


def part_grad(args):
    amps = np.linspace(9.9, 10.1, args.amplitudes)
    print(f"\nGradients, exact implicit loop, dt = {args.dt:g}, NDO {args.ndo}, 5 s, amplitudes 9.9..10.1 "
          f"({args.amplitudes}); reverse mode vs float64 central differences")
    for metric, ss in (("mse_steady", 2.0), ("mse", 0.0)):
        res = {}
        for dtype in ("float32", "float64"):
            sim = case("implicit", args.dt, args.ndo, "run.horizon=5.0", f"run.steady_start={ss}",
                       "run.save_every=1", f"run.dtype='{dtype}'")
            build = config.param_builder(sim.config, GAINS + ["disturbance.amplitude"])
            x0 = [float(np.ravel(config.get_field(sim.config, f))[0]) for f in GAINS]
            dt_ = jnp.float64 if dtype == "float64" else jnp.float32

            def J(x, amp, build=build, sim=sim):
                v = dict(zip(GAINS, x))
                v["disturbance.amplitude"] = amp
                return core.rollout(sim.loop, build(v)).metrics[metric]

            xv, av = jnp.asarray(x0, dt_), jnp.asarray(amps, dt_)
            res[dtype] = np.asarray(jax.jit(jax.vmap(jax.grad(J), in_axes=(None, 0)))(xv, av), np.float64)
            if dtype == "float64":
                Jv = jax.jit(jax.vmap(J, in_axes=(None, 0)))
                j0 = np.asarray(Jv(xv, av))
                fd = np.stack([(np.asarray(Jv(xv.at[i].mul(1 + 1e-4), av)) - np.asarray(Jv(xv.at[i].mul(1 - 1e-4), av)))
                               / (2e-4 * x0[i]) for i in range(len(GAINS))], 1)
        print(f"\nJ = {metric} (t >= {ss} s), J ~ {j0.mean():.3e}")
        print(f"{'gain':18} {'dJ/dgain (FD64)':>24} {'rel. sens.':>10} {'flips':>5} {'finite32':>8} "
              f"{'max|g32/fd-1|':>13} {'max|g64/fd-1|':>13}")
        for i, f in enumerate(GAINS):
            r32 = np.abs(res["float32"][:, i] / fd[:, i] - 1).max()
            r64 = np.abs(res["float64"][:, i] / fd[:, i] - 1).max()
            sens = np.abs(fd[:, i] * x0[i] / j0).max()  # |d ln J / d ln gain|
            flips = int((np.diff(np.sign(fd[:, i])) != 0).sum())
            print(f"{f:18} {fd[:, i].min():+11.3e}..{fd[:, i].max():+11.3e} {sens:10.1e} {flips:5d} "
                  f"{str(bool(np.isfinite(res['float32'][:, i]).all())):>8} {r32:13.2e} {r64:13.2e}", flush=True)


def part_speed(args):
    print(f"\nSpeed: 20 s paper case, metrics only, float32, best of 3 (same process; loaded CPU: lower bounds)")
    out = {}
    for label, sim in (("today: explicit dt=1e-4", case("explicit", 1e-4)),
                       (f"implicit dt={args.dt:g} NDO {args.ndo}", case("implicit", args.dt, args.ndo))):
        fn = common.jitted_rollout(sim.loop, False)
        key = jax.random.PRNGKey(0)
        jax.block_until_ready(fn(sim.params, key))
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(sim.params, key))
            best = min(best, time.perf_counter() - t0)
        out[label] = best
        print(f"{label:32} {best * 1e3:9.1f} ms  ({sim.loop.config.n_steps} steps, "
              f"{best / sim.loop.config.n_steps * 1e6:.2f} us/step)", flush=True)
    a, b = out.values()
    print(f"speed-up {a / b:.1f}x")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", default="mae,grad,speed")
    ap.add_argument("--amplitudes", type=int, default=16)
    ap.add_argument("--ndo", default="euler", choices=("euler", "implicit", "exact"))
    ap.add_argument("--dt", type=float, default=1e-3)
    args = ap.parse_args(argv)
    for part in args.parts.split(","):
        {"mae": part_mae, "grad": part_grad, "speed": part_speed}[part](args)


if __name__ == "__main__":
    main()
