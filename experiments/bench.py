"""diffctrl throughput against the hardware limit: one script, one table printed last, JSON.

    python experiments/bench.py [--parts two_link,numpy,grad,jaka] [--max-batch-log2 16]
                                [--steps 1000] [--out experiments/results/bench/<backend>.json]

Parts (each measured in the same run, on whatever backend JAX uses):
  two_link  2-DOF closed loop (observer + BLF + actuator + plant), metrics-only and
            full-trajectory mode: env-steps/s for batch 1 ... 2^max, compile time, memory;
  numpy     the same loop in plain NumPy: one rollout in a Python loop, and a time loop
            vectorised over a batch of 1024 (diffctrl/numpy_loop.py);
  grad      gradient of the batch loss w.r.t. 9 gains, reverse mode (checkpointed scan) and
            forward mode, as multiples of the forward batch rollout's time and memory;
  jaka      JAKA Zu 7 MJX closed loop env-steps/s against batch, and MuJoCo's native batched
            ``mujoco.rollout`` (open-loop physics, all CPU cores) as the CPU physics ceiling.
Timings exclude compilation (best of --repeat); "first call" includes it.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()  # first, before jax is imported: the CLI's XLA flags

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core  # noqa: E402
from diffctrl import io  # noqa: E402

GAINS = ["observer.l1", "observer.l2", "observer.l3", "observer.lipschitz", "observer.ndo_c1",
         "observer.ndo_c2", "controller.k_a", "controller.k1", "controller.K"]


def timed(fn, repeat):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return out, first, best


def compiled_bytes(fn, *args):
    """Temp + argument + output bytes of the compiled executable (XLA's own estimate)."""
    try:
        m = jax.jit(fn).lower(*args).compile().memory_analysis()
        return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
    except Exception:
        return None


def two_link_sim(steps, unroll=1, checkpoint=False, extra=()):
    """The packaged paper case (with ``extra``) for ``steps`` control steps at its own run.dt."""
    dt = config.load(overrides=list(extra)).config["run"]["dt"]
    sim = config.load(overrides=[f"run.horizon={steps * dt!r}", "run.steady_start=0.0", "run.save_every=1",
                                 f"run.unroll={unroll}", *extra])
    assert sim.loop.config.n_steps == steps, (sim.loop.config.n_steps, steps)  # what the rows count
    if checkpoint:
        sim = sim._replace(loop=sim.loop._replace(config=sim.loop.config.__class__(
            **{**sim.loop.config.__dict__, "checkpoint": True})))
    return sim


def batched(sim, B):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + jnp.shape(x)), sim.params)


def bench_two_link(args, rows):
    out = []
    for mode in ("metrics", "trajectory"):
        sim = two_link_sim(args.steps, unroll=args.unroll, extra=[f"run.save_every={args.save_every}"])
        print(f"two_link loop: observer {sim.config['observer']['discretization']}, dt = {sim.loop.config.dt:g} s, "
              f"{sim.loop.config.n_steps} steps per rollout", flush=True)
        traj = mode == "trajectory"
        fn = jax.jit(jax.vmap(lambda p: core.rollout(sim.loop, p, trajectory=traj)))
        top = args.max_batch_log2 if not traj else min(args.max_batch_log2, args.max_traj_batch_log2)
        for lg in range(args.min_batch_log2, top + 1, args.batch_step):
            B = 2 ** lg
            p = batched(sim, B)
            _, first, best = timed(lambda: fn(p), args.repeat)
            r = {"part": "two_link", "mode": mode, "batch": B, "steps": args.steps, "dt": sim.loop.config.dt,
                 "observer": sim.config["observer"]["discretization"], "unroll": args.unroll,
                 "seconds": best, "first_call_s": first, "env_steps_per_s": B * args.steps / best,
                 "bytes": compiled_bytes(lambda q: jax.vmap(lambda p_: core.rollout(sim.loop, p_, trajectory=traj))(q), p)}
            out.append(r)
            print(f"two_link {mode:10s} B={B:8d}: {r['env_steps_per_s']:.4g} env-steps/s "
                  f"(first call {first:.2f} s)", flush=True)
    rows.extend(out)


def bench_numpy(args, rows):
    from diffctrl import numpy_loop

    sim = two_link_sim(args.steps)
    P = numpy_loop.Paper(sim.config)
    n1 = max(200, args.steps // 5)
    t0 = time.perf_counter()
    numpy_loop.run(P, 1, n1)
    single = n1 / (time.perf_counter() - t0)
    nb = max(100, args.steps // 5)
    t0 = time.perf_counter()
    numpy_loop.run(P, 1024, nb)
    vec = 1024 * nb / (time.perf_counter() - t0)
    rows.append({"part": "numpy", "mode": "single", "batch": 1, "env_steps_per_s": single})
    rows.append({"part": "numpy", "mode": "vectorised", "batch": 1024, "env_steps_per_s": vec})
    print(f"numpy single: {single:.4g}, vectorised(1024): {vec:.4g} env-steps/s", flush=True)


def bench_grad(args, rows):
    B = 2 ** args.grad_batch_log2
    sim = two_link_sim(args.steps, extra=["observer.smooth=true", "observer.eps=0.005"])
    sim_ck = two_link_sim(args.steps, checkpoint=True, extra=["observer.smooth=true", "observer.eps=0.005"])
    build = config.param_builder(sim.config, GAINS)
    g0 = {f: jnp.asarray(config.get_field(sim.config, f), jnp.float32) for f in GAINS}
    base = batched(sim, B)

    def loss_fn(loop):
        def loss(g):
            p = build(g)
            pb = base._replace(observer=jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), p.observer),
                               controller=jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), p.controller))
            m = jax.vmap(lambda q: core.rollout(loop, q).metrics)(pb)
            return jnp.mean(m["mse"])
        return loss

    fwd = jax.jit(loss_fn(sim.loop))
    rev = jax.jit(jax.grad(loss_fn(sim_ck.loop)))
    jf = jax.jit(jax.jacfwd(loss_fn(sim.loop)))
    _, _, t_fwd = timed(lambda: fwd(g0), args.repeat)
    _, first_rev, t_rev = timed(lambda: rev(g0), args.repeat)
    _, first_jf, t_jf = timed(lambda: jf(g0), args.repeat)
    b_fwd = compiled_bytes(loss_fn(sim.loop), g0)
    b_rev = compiled_bytes(jax.grad(loss_fn(sim_ck.loop)), g0)
    b_jf = compiled_bytes(jax.jacfwd(loss_fn(sim.loop)), g0)
    for mode, t, b, first in (("forward_loss", t_fwd, b_fwd, None), ("reverse_checkpointed", t_rev, b_rev, first_rev),
                              ("forward_mode_jacfwd", t_jf, b_jf, first_jf)):
        rows.append({"part": "grad", "mode": mode, "batch": B, "steps": args.steps, "seconds": t,
                     "time_ratio": t / t_fwd, "bytes": b, "memory_ratio": (b / b_fwd) if (b and b_fwd) else None,
                     "env_steps_per_s": B * args.steps / t, "first_call_s": first})
        print(f"grad {mode:22s} B={B}: {t:.3f} s ({t / t_fwd:.2f}x forward), bytes {b}", flush=True)


def bench_jaka(args, rows):
    """JAKA MJX closed loop (jaka_1khz: one 1 ms physics step per control step) against batch,
    and MuJoCo's native multithreaded ``mujoco.rollout`` of the same model, open loop."""
    import mujoco
    from mujoco import rollout as mj_rollout

    from diffctrl.plants import mjx_arm

    steps = args.jaka_steps
    cfg = config.validate(config.load_raw(config.packaged_config("jaka_1khz.toml"),
                                          [f"run.horizon={steps * 1e-3}", "run.steady_start=0.0", "run.save_every=1"]))
    sim = config.build(cfg)
    for lg in range(0, args.jaka_max_batch_log2 + 1, args.jaka_batch_step):
        B = 2 ** lg
        fn = jax.jit(jax.vmap(lambda p: core.rollout(sim.loop, p).metrics))
        p = batched(sim, B)
        m, first, best = timed(lambda: fn(p), args.repeat)
        assert np.all(np.asarray(m["status"]) == 0)
        rows.append({"part": "jaka", "mode": "mjx closed loop", "batch": B, "steps": steps, "seconds": best,
                     "first_call_s": first, "env_steps_per_s": B * steps / best})
        print(f"jaka mjx B={B:6d}: {B * steps / best:.4g} env-steps/s (first call {first:.1f} s)", flush=True)

    mj = mjx_arm.load_mj_model()
    mj.opt.timestep = 1e-3
    nthread = os.cpu_count()
    B = max(nthread * 64, 1024)
    data = [mujoco.MjData(mj) for _ in range(nthread)]
    state0 = np.zeros((B, mujoco.mj_stateSize(mj, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    ctrl = np.zeros((B, steps, mj.nu))
    with mj_rollout.Rollout(nthread=nthread) as r:
        r.rollout(mj, data, state0, ctrl)  # warm-up
        t0 = time.perf_counter()
        r.rollout(mj, data, state0, ctrl)
        sec = time.perf_counter() - t0
    rows.append({"part": "jaka", "mode": f"mujoco.rollout {nthread} thr", "batch": B, "steps": steps,
                 "seconds": sec, "env_steps_per_s": B * steps / sec})
    print(f"mujoco.rollout ({nthread} threads, open loop) B={B}: {B * steps / sec:.4g} steps/s", flush=True)


def print_table(rows, meta):
    print(f"\ndiffctrl bench — {meta['device']} ({meta['backend']}), {meta['date']}")
    print(f"{'part':10s}{'mode':24s}{'batch':>10s}{'env-steps/s':>14s}{'time x fwd':>12s}{'mem x fwd':>11s}{'first call s':>14s}")
    for r in rows:
        f = lambda k, fmt: (fmt % r[k]) if r.get(k) is not None else "-"
        print(f"{r['part']:10s}{r['mode']:24s}{r['batch']:10d}{r['env_steps_per_s']:14.4g}"
              f"{f('time_ratio', '%.2f'):>12s}{f('memory_ratio', '%.2f'):>11s}{f('first_call_s', '%.2f'):>14s}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="two_link,numpy,grad,jaka")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--min-batch-log2", type=int, default=0)
    ap.add_argument("--max-batch-log2", type=int, default=16)
    ap.add_argument("--max-traj-batch-log2", type=int, default=12)
    ap.add_argument("--batch-step", type=int, default=2)
    ap.add_argument("--grad-batch-log2", type=int, default=8)
    ap.add_argument("--jaka-steps", type=int, default=100)
    ap.add_argument("--jaka-max-batch-log2", type=int, default=8)
    ap.add_argument("--jaka-batch-step", type=int, default=2)
    ap.add_argument("--save-every", type=int, default=10)
    ap.add_argument("--unroll", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = []
    parts = args.parts.split(",")
    for name in parts:
        {"two_link": bench_two_link, "numpy": bench_numpy, "grad": bench_grad, "jaka": bench_jaka}[name](args, rows)
    dev = jax.devices()[0]
    meta = {"backend": jax.default_backend(), "device": getattr(dev, "device_kind", str(dev)),
            "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "args": vars(args),
            "versions": io.versions()}
    out = Path(args.out or Path(__file__).parent / "results" / "bench" / f"{meta['backend']}.json")
    io.write_json(out, {"meta": meta, "rows": rows, "provenance": io.provenance(None, None)})
    print_table(rows, meta)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
