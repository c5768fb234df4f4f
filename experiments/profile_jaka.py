"""Where a JAKA Zu 7 control step's time goes: each stage jitted alone, vmapped over a batch.

    python experiments/profile_jaka.py [--config configs/jaka_1khz.toml] [--batch 4096] [--legacy]

Stages (inputs: the loop's own state after --steps control steps, broadcast to the batch):
physics (``substeps`` × mjx.step, friction, τ_d), the nominal-model terms (M, C v, G together
as the controller calls them, with v = q̇ as the observer calls them, and M, G, C v alone), the
observer step, the controller step (reference included), the actuator chain, and the whole
closed-loop step (a rollout of --steps steps / steps).  One loop step calls ``terms`` twice
(observer and controller).

Each stage runs inside a jitted ``fori_loop`` whose inputs are nudged by 1e-20 × (a sum of the
previous outputs), so XLA can neither hoist nor drop it; the time per call is the difference
between --iters and --iters/5 iterations divided by the difference (dispatch cancels).
``--legacy`` adds the nominal model and physics settings as they were before the cuts of
issue 17 (four rows marked "old"), timed in the same run.  Prints a table; ``--out`` writes JSON.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))
import diffctrl  # noqa: E402,F401  (first: default XLA flags)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
from mujoco import mjx  # noqa: E402

from diffctrl import config, core  # noqa: E402
from diffctrl.plants import mjx_arm  # noqa: E402
from diffctrl.plants.common import RigidBodyModel  # noqa: E402


def legacy_model(m, d0) -> RigidBodyModel:
    """The nominal model before issue 17: three Newton–Euler passes (velocities 0, q̇ ± v), each
    with its velocity pass, for every ``terms`` call."""
    def position_pass(p, q):
        mp = mjx_arm.with_inertia(m, p)
        return mp, mjx.com_pos(mp, mjx.kinematics(mp, d0.replace(qpos=q)))

    def bias(mp, d, qvel):
        return jax.vmap(lambda v: mjx.rne(mp, mjx.com_vel(mp, d.replace(qvel=v))).qfrc_bias)(qvel)

    def terms(p, q, qd, v):
        mp, d = position_pass(p, q)
        M = mjx.full_m(mp, mjx.crb(mp, d))
        b = bias(mp, d, jnp.stack([jnp.zeros_like(q), qd + v, qd - v]))
        return M, 0.25 * (b[1] - b[2]), b[0]

    return RigidBodyModel(n=m.nv, mass_matrix=None, coriolis=None, gravity=None, terms=terms)


def g_apart_terms(m, d0):
    """``terms(p, q, qd, v)`` of the variant not kept (issue 17): G in its own pass, apart from the
    batched velocity passes (one pass at v = q̇, two at q̇ ± v otherwise)."""
    def terms(p, q, qd, v):
        mp = mjx_arm.with_inertia(m, p)
        d = mjx.com_pos(mp, mjx.kinematics(mp, d0.replace(qpos=q)))
        M = mjx.full_m(mp, mjx.crb(mp, d))
        G = mjx.rne(mp, d).qfrc_bias
        vel = jnp.stack([qd]) if v is qd else jnp.stack([qd + v, qd - v])
        b = jax.vmap(lambda w: mjx.rne(mp, mjx.com_vel(mp, d.replace(qvel=w))).qfrc_bias)(vel)
        return (M, b[0] - G, G) if v is qd else (M, 0.25 * (b[0] - b[1]), G)

    return terms


def legacy_plant(cfg: mjx_arm.PlantConfig, dtype):
    """The plant with the solver settings before issue 17 (springs and dampers on)."""
    orig = mjx_arm.physics_model

    def old_physics(c, dt_):
        mj = copy.copy(mjx_arm.load_mj_model())
        mj.opt.timestep = c.dt / c.substeps
        mj.opt.iterations, mj.opt.ls_iterations = 1, 4
        if not c.joint_limits:
            mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_LIMIT
        return mjx_arm.put(mj, dt_)

    mjx_arm.physics_model = old_physics
    try:
        return mjx_arm.make_plant(cfg, dtype)
    finally:
        mjx_arm.physics_model = orig


def _nudge(dyn, out):
    s = sum(jnp.sum(x) for x in jax.tree.leaves(out) if jnp.issubdtype(x.dtype, jnp.floating))
    return jax.tree.map(lambda x: x + (1e-20 * s).astype(x.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                        dyn)


def compile_stage(f, params, dyn):
    """A timer of ``vmap(f)(params, dyn)`` (batched pytrees): n -> seconds for n calls; and the
    compile time."""
    def run(p, d, n):
        body = lambda i, d_: _nudge(d_, jax.vmap(f)(p, d_))
        return jax.lax.fori_loop(0, n, body, d)

    t0 = time.perf_counter()
    fn = jax.jit(run).lower(params, dyn, 1).compile()
    compile_s = time.perf_counter() - t0

    def timer(n):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, dyn, n))
        return time.perf_counter() - t0

    timer(1)
    return timer, compile_s


def time_round_robin(timers, iters, repeat):
    """Seconds per call of each timer: best over ``repeat`` rounds (all stages interleaved, so a
    drifting machine load hits them alike) of [t(iters) - t(iters / 5)] / (0.8 iters)."""
    lo = max(iters // 5, 1)
    best = [float("inf")] * len(timers)
    for _ in range(repeat):
        for i, tm in enumerate(timers):
            best[i] = min(best[i], max(tm(iters) - tm(lo), 1e-12) / (iters - lo))
    return best


def bcast(tree, B):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + jnp.shape(x)), tree)


def profile(config_path, batch, *, iters=25, steps=50, legacy=False, repeat=3, deadline=None,
            emit=None, only=None):
    """Rows {stage, seconds_per_call, per_env_ns, compile_s, ...}, the whole step first; ``emit(rows)``
    after the compiles and after the timing.  Stages come in order of importance: a deadline
    (checked before each compile) drops the last ones; ``only=k`` keeps the first k."""
    cfg = config.validate(config.load_raw(config_path, ["run.horizon=1.0", "run.steady_start=0.0",
                                                        "run.save_every=1"]))
    sim = config.build(cfg)
    loop, params = sim.loop, sim.params
    dtype = jnp.dtype(params.constraint.dtype)
    B = batch
    # The whole step first, in a real rollout (the scan of core.rollout's metrics mode), so that a
    # deadline cuts stages, not the reference; its final state (after `steps` control steps) is
    # where every stage is then timed.
    key = jax.random.PRNGKey(0)
    fn = jax.jit(jax.vmap(lambda p_: jax.lax.scan(lambda c_, k: (core.step(loop, p_, c_, k, key=key)[0], None),
                                                  core.init_carry(loop, p_), jnp.arange(steps, dtype=jnp.int32))[0]))
    pb = bcast(params, B)
    t0 = time.perf_counter()
    carry_b = jax.block_until_ready(fn(pb))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(2):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(pb))
        ts.append(time.perf_counter() - t0)
    sec = min(ts) / steps
    whole = {"stage": "whole control step (rollout / steps)", "batch": B, "seconds_per_call": sec,
             "per_env_ns": sec / B * 1e9, "compile_s": first}
    print(f"  {'whole control step (rollout / steps)':44s} {sec * 1e3:10.4f} ms/step  "
          f"{sec / B * 1e9:10.1f} ns/env  (first call {first:.1f} s)", flush=True)
    if emit:
        emit([whole])
    carry = jax.tree.map(lambda x: x[0], carry_b)
    warm = steps
    t = jnp.asarray(warm * loop.config.dt, dtype)
    y = carry.plant.q
    oin = core.ObserverInput(y=y, tau=carry.tau_model, fresh=jnp.ones((), dtype))
    _, obs = loop.observer.step(params.observer, carry.observer, oin)
    ref = loop.reference(params.reference, t)
    cin = core.ControllerInput(t=t, y=y, obs=obs, ref=ref)
    _, tau = loop.controller.step(params.controller, carry.controller, cin)
    _, act = loop.actuator.step(params.actuator, carry.actuator, tau)
    pin = core.PlantInput(tau=act.applied, t=t)
    nominal = mjx_arm.make_model(*mjx_arm.put(mjx_arm.load_mj_model(), dtype))
    nom_p = params.observer.model
    qva = (obs.q_hat, obs.qd_hat, obs.qd_hat - 0.1)

    def reference_stage(p, d):
        return loop.controller.step(p[0], d[0], d[1]._replace(ref=loop.reference(p[1], d[1].t)))

    stages = [
        ("physics: plant step (mjx.step x substeps)", lambda p, d: loop.plant.step(p, d[0], d[1]),
         params.plant, (carry.plant, pin)),
        ("model terms M, Cv, G (controller's call)", lambda p, d: nominal.terms(p, *d), nom_p, qva),
        ("model terms, v = qd (observer's call)", lambda p, d: nominal.terms(p, d[0], d[1], d[1]), nom_p, qva[:2]),
        ("observer step (one terms call)", lambda p, d: loop.observer.step(p, d[0], d[1]),
         params.observer, (carry.observer, oin)),
        ("controller step + reference (one terms)", reference_stage,
         (params.controller, params.reference), (carry.controller, cin)),
        ("actuator chain", lambda p, d: loop.actuator.step(p, d[0], d[1]), params.actuator, (carry.actuator, tau)),
    ]
    if legacy:
        old = legacy_model(*mjx_arm.put(mjx_arm.load_mj_model(), dtype))
        old_plant = legacy_plant(mjx_arm.PlantConfig(dt=loop.config.dt, substeps=cfg["run"]["substeps"],
                                                     joint_limits=cfg["plant"]["joint_limits"]), dtype)
        stages += [("physics (old: springs, dampers on)", lambda p, d: old_plant.step(p, d[0], d[1]),
                    params.plant, (carry.plant, pin)),
                   ("model terms, controller's (old)", lambda p, d: old.terms(p, *d), nom_p, qva),
                   ("model terms, v = qd (old)", lambda p, d: old.terms(p, d[0], d[1], d[1]), nom_p, qva[:2])]
        g_apart = g_apart_terms(*mjx_arm.put(mjx_arm.load_mj_model(), jnp.float32))  # the variant not kept (float32)
        stages += [("model terms, controller's (G apart)", lambda p, d: g_apart(p, *d), nom_p, qva),
                   ("model terms, v = qd (G apart)", lambda p, d: g_apart(p, d[0], d[1], d[1]), nom_p, qva[:2])]
    stages += [
        ("  M alone (kinematics + CRB)", lambda p, d: nominal.mass_matrix(p, d[0]), nom_p, qva[:1]),
        ("  G alone (one RNE, no velocity pass)", lambda p, d: nominal.gravity(p, d[0]), nom_p, qva[:1]),
        ("  C v alone (two RNE passes)", lambda p, d: nominal.coriolis(p, *d), nom_p, qva),
    ]
    if only is not None:  # the first `only` stages (the whole step always comes)
        stages = stages[:only]
    rows, timers = [whole], []
    for name, f, p, d in stages:
        if deadline is not None and time.time() > deadline:
            break
        tm, comp = compile_stage(f, bcast(p, B), bcast(d, B))
        timers.append(tm)
        rows.append({"stage": name, "batch": B, "compile_s": comp})
    if emit:
        emit(rows)
    for r, sec in zip(rows[1:], time_round_robin(timers, iters, repeat)):
        r.update(seconds_per_call=sec, per_env_ns=sec / B * 1e9)
        print(f"  {r['stage']:44s} {sec * 1e3:10.4f} ms/call  {sec / B * 1e9:10.1f} ns/env  "
              f"(compile {r['compile_s']:.1f} s)", flush=True)
    if emit:
        emit(rows)
    return rows


def print_table(rows, title):
    whole = next((r["seconds_per_call"] for r in rows if r["stage"].startswith("whole")), None)
    print(f"\n{title}\n{'stage':46s}{'batch':>8s}{'ms/call':>11s}{'ns/env':>10s}{'% of step':>10s}{'compile s':>10s}")
    for r in rows:
        pct = f"{100 * r['seconds_per_call'] / whole:.0f}" if whole else "-"
        print(f"{r['stage']:46s}{r['batch']:8d}{r['seconds_per_call'] * 1e3:11.4f}{r['per_env_ns']:10.1f}"
              f"{pct:>10s}{r['compile_s']:10.1f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = next((p for p in (ROOT / "configs/jaka_1khz.toml", ROOT / "diffctrl/configs/jaka_1khz.toml")
                    if p.exists()), None)
    ap.add_argument("--config", default=str(default))
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--iters", type=int, default=25)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--legacy", action="store_true", help="also time the pre-issue-17 model and physics")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = profile(args.config, args.batch, iters=args.iters, steps=args.steps, legacy=args.legacy,
                   repeat=args.repeat)
    dev = jax.devices()[0]
    print_table(rows, f"JAKA control-step profile — {getattr(dev, 'device_kind', dev)} ({jax.default_backend()}), "
                      f"{Path(args.config).name}")
    if args.out:
        Path(args.out).write_text(json.dumps({"config": args.config, "backend": jax.default_backend(),
                                              "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
