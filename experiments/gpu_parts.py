"""The measurements of experiments/gpu_suite.py, one function per part (run in a child process).

Each ``part_x(rec, smoke)`` appends rows to ``rec`` (a :class:`Recorder`, which rewrites its
JSON file atomically after every row, so a part killed at its time limit keeps what it had) and
stops starting new measurements once ``rec.left()`` is too short for the next one.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import diffctrl  # noqa: F401  (first: default XLA flags)

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import config, core

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
from gpu_cli_parts import config_file  # noqa: E402  (configs/NAME or diffctrl/configs/NAME)

OOM = ("RESOURCE_EXHAUSTED", "Out of memory", "out of memory", "OOM")


class Recorder:
    def __init__(self, path: Path, part: str, deadline: float):
        self.path, self.deadline = path, deadline
        self.data = {"part": part, "status": "running", "rows": [], "notes": []}

    def left(self) -> float:
        return self.deadline - time.time()

    def add(self, row: dict):
        self.data["rows"].append(row)
        print(f"[{self.data['part']}] " + ", ".join(f"{k}={_fmt(v)}" for k, v in row.items()), flush=True)
        self.write()

    def note(self, text: str):
        self.data["notes"].append(text)
        print(f"[{self.data['part']}] {text}", flush=True)
        self.write()

    def write(self):
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.data, indent=1, default=_jsonable))
        os.replace(tmp, self.path)


def _jsonable(x):
    if isinstance(x, (np.generic, jnp.ndarray, np.ndarray)):
        return np.asarray(x).tolist()
    return str(x)


def _fmt(v):
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def device_info() -> dict:
    d = jax.devices()[0]
    return {"backend": jax.default_backend(), "device": getattr(d, "device_kind", str(d)),
            "n_devices": jax.device_count(), "cpus": os.cpu_count(), "jax": jax.__version__}


def peak_bytes():
    try:
        s = jax.devices()[0].memory_stats()
        return int(s["peak_bytes_in_use"]) if s else None
    except Exception:
        return None


def exe_bytes(compiled):
    try:
        m = compiled.memory_analysis()
        return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
    except Exception:
        return None


def cost(compiled) -> dict:
    c = compiled.cost_analysis()
    c = c[0] if isinstance(c, (list, tuple)) else c
    return {"flops": float(c.get("flops", 0.0)), "bytes_accessed": float(c.get("bytes accessed", 0.0)),
            "transcendentals": float(c.get("transcendentals", 0.0))}


def measure(fn, args, repeat=2):
    """Compile ``jit(fn)`` for ``args``, run once, time ``repeat`` runs: a dict of the numbers."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        ts.append(time.perf_counter() - t0)
    return out, {"compile_s": compile_s, "first_run_s": first, "run_s": min(ts), "bytes": exe_bytes(compiled),
                 "peak_device_bytes": peak_bytes()}, compiled


def is_oom(exc) -> bool:
    return any(s in str(exc) for s in OOM)


def bcast(tree, B):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + jnp.shape(x)), tree)


# ----------------------------------------------------------------------------------------------
# Profile of the JAKA control step.


def part_profile(rec, smoke):
    sys.path.insert(0, str(ROOT / "experiments"))
    import profile_jaka

    B = 16 if smoke else 65536
    rec.data["meta"] = {**device_info(), "batch": B, "config": "jaka_1khz.toml"}
    emit = lambda rows: (rec.data.__setitem__("rows", rows), rec.write())
    only = 1 if smoke else None
    profile_jaka.profile(config_file("jaka_1khz.toml"), B, iters=5 if smoke else 25, steps=5 if smoke else 50,
                         legacy=not smoke, repeat=1 if smoke else 2, deadline=rec.deadline - 20,
                         emit=emit, only=only)


# ----------------------------------------------------------------------------------------------
# (a) JAKA MJX closed loop against batch.

JAKA_CASES = [("1kHz", "jaka_1khz.toml", 100, 0.6), ("100Hz/20Hz", "jaka_paper.toml", 20, 0.4)]


def part_jaka(rec, smoke):
    rec.data["meta"] = device_info()
    t_start, total = time.time(), rec.left()
    for i, (name, file, steps, share) in enumerate(JAKA_CASES):
        case_deadline = time.time() + (rec.left() if i == len(JAKA_CASES) - 1 else share * total)
        dt = config.load_raw(config_file(file), [])["run"]["dt"]
        cfg = config.validate(config.load_raw(config_file(file), [f"run.horizon={steps * dt}",
                                                                        "run.steady_start=0.0", "run.save_every=1"]))
        loop = config.build_loop(cfg)
        make = config.param_builder(cfg, ["plant.mass_error", "controller.k1"])
        k1 = float(np.asarray(cfg["controller"]["k1"]).reshape(-1)[0])
        run = jax.vmap(lambda v: core.rollout(loop, make(v)).metrics)
        logs = [4] if smoke else ([8, 12, 16, 17, 18, 19, 20] if i == 0 else [12, 16, 17, 18])
        last = None
        for lg in logs:
            B = 2 ** lg
            if last is not None:  # the next one costs about a compile plus three runs of twice the size
                est = last["compile_s"] + 3 * last["run_s"] * B / last["batch"]
                if time.time() + est > case_deadline:
                    rec.note(f"{name}: batch {B} skipped (about {est:.0f} s, {case_deadline - time.time():.0f} s left)")
                    break
            rng = np.random.default_rng(lg)
            vals = {"plant.mass_error": jnp.asarray(rng.uniform(0.0, 0.2, B), jnp.float32),
                    "controller.k1": jnp.asarray(k1 * rng.uniform(0.8, 1.2, B), jnp.float32)}
            try:
                m, r, _ = measure(run, (vals,))
            except Exception as exc:  # noqa: BLE001
                rec.note(f"{name}: batch {B} failed ({'out of memory' if is_oom(exc) else type(exc).__name__}: "
                         f"{str(exc)[:200]})")
                break
            status = np.asarray(m["status"])
            sub = cfg["run"]["substeps"]
            row = {"case": name, "batch": B, "steps": steps, "substeps": sub, **r,
                   "env_steps_per_s": B * steps / r["run_s"], "physics_steps_per_s": B * steps * sub / r["run_s"],
                   "ok_fraction": float(np.mean(status == 0)),
                   "finite": bool(np.all(np.isfinite(np.asarray(m["mae_deg"]))))}
            rec.add(row)
            if last is not None and row["env_steps_per_s"] < 0.97 * last["env_steps_per_s"] and lg >= 16:
                rec.note(f"{name}: throughput fell at batch {B}; stopping")
                break
            last = row
    rec.data["meta"]["elapsed_s"] = time.time() - t_start


# ----------------------------------------------------------------------------------------------
# (b) mujoco.rollout on all host cores, open loop, same model and step.


def part_rollout(rec, smoke):
    import mujoco
    from mujoco import rollout as mj_rollout

    from diffctrl.plants import mjx_arm

    nthread = os.cpu_count()
    rec.data["meta"] = {"nthread": nthread, "mujoco": mujoco.__version__}
    for ci, (name, file, _, _) in enumerate(JAKA_CASES):
        raw = config.load_raw(config_file(file), [])
        cfg = config.validate(raw)
        run, plant = cfg["run"], cfg["plant"]
        mj = mjx_arm.physics_mj_model(mjx_arm.PlantConfig(dt=run["dt"], substeps=run["substeps"],
                                                          joint_limits=plant["joint_limits"]))
        p = mjx_arm.scaled_inertia(plant["total_mass"], jnp.float32)  # x 1.1: the true arm of the config
        mj.body_mass[:] = np.asarray(p.mass, np.float64) * 1.1
        mj.body_inertia[:] = np.asarray(p.inertia, np.float64) * 1.1
        mujoco.mj_setConst(mj, mujoco.MjData(mj))
        nstate = mujoco.mj_stateSize(mj, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        steps = 50 if smoke else 1000
        d = mujoco.MjData(mj)
        d.qpos[:] = plant["q0"]
        mujoco.mj_forward(mj, d)
        s0 = np.zeros(nstate)
        mujoco.mj_getState(mj, d, s0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        last = 0.0
        for B in ([64] if smoke else ([1024, 4096, 16384] if ci == 0 else [4096])):  # both: 1 ms physics
            if rec.left() < 1 + 5 * last:  # the next is 4x the last one's work, plus the warm-up
                rec.note(f"{name}: batch {B} skipped (time)")
                break
            data = [mujoco.MjData(mj) for _ in range(nthread)]
            state0 = np.tile(s0, (B, 1))
            ctrl = np.zeros((B, steps, mj.nu))  # open loop: motors off, the arm falls onto its limits
            with mj_rollout.Rollout(nthread=nthread) as r:
                r.rollout(mj, data, state0[: min(B, 64)], ctrl[: min(B, 64)])  # warm-up
                t0 = time.perf_counter()
                r.rollout(mj, data, state0, ctrl)
                sec = time.perf_counter() - t0
            last = sec
            rec.add({"case": name, "timestep": mj.opt.timestep, "batch": B, "steps": steps, "nthread": nthread,
                     "run_s": sec, "physics_steps_per_s": B * steps / sec})


# ----------------------------------------------------------------------------------------------
# (c) The 2-DOF loop: batch, horizon, roofline.


def _two_link(steps, extra=()):
    """The paper's 2-DOF case with ``steps`` control steps (at its dt, or at a run.dt in extra)."""
    dt = config.load(overrides=["run.steady_start=0.0", "run.save_every=1", *extra]).loop.config.dt
    sim = config.load(overrides=[f"run.horizon={steps * dt!r}", "run.steady_start=0.0", "run.save_every=1",
                                 *extra])
    assert sim.loop.config.n_steps == steps, (sim.loop.config.n_steps, steps)
    return sim


def has_implicit_observer() -> bool:
    try:
        _two_link(10, ["observer.discretization=implicit"])
        return True
    except BaseException:  # ConfigError (unknown field or value) or SystemExit
        return False


def bandwidth(n_bytes):
    """Device memory bandwidth (read + write of one array, bytes/s)."""
    x = jnp.ones((n_bytes // 4,), jnp.float32)
    f = jax.jit(lambda a: a * 1.000001)
    jax.block_until_ready(f(x))
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(f(x))
        best = min(best, time.perf_counter() - t0)
    return 2 * x.nbytes / best


def step_costs(sim, B=1024):
    """XLA's cost analysis of one loop step: single scenario, and a batch of B (per scenario)."""
    loop, params = sim.loop, sim.params
    carry = core.init_carry(loop, params)
    key, k = jax.random.PRNGKey(0), jnp.int32(7)
    one = cost(jax.jit(lambda c: core.step(loop, params, c, k, key=key)[0]).lower(carry).compile())
    stepB = jax.vmap(lambda p, c: core.step(loop, p, c, k, key=key)[0])
    many = cost(jax.jit(stepB).lower(bcast(params, B), bcast(carry, B)).compile())
    carry_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(carry))
    return {"single": one, f"batch{B}_per_env": {k_: v / B for k_, v in many.items()}, "carry_bytes": carry_bytes}


def part_two_link(rec, smoke):
    bw = bandwidth(2 ** 22 if smoke else 2 ** 30)
    rec.data["meta"] = {**device_info(), "bandwidth_bytes_per_s": bw}
    variants = [("current", [])]
    if has_implicit_observer():  # the explicit observer at the reproduction's dt, then the implicit one
        extra = [s for s in os.environ.get("SUITE_IMPLICIT_SET", "").split(";") if s]
        variants = [("explicit", ["observer.discretization=explicit", "run.dt=1e-4"]),
                    ("implicit", ["observer.discretization=implicit", *extra])]
    else:
        rec.note("observer.discretization is not a config field here: implicit variant skipped")
    batches = [4, 6] if smoke else [10, 14, 18, 20, 22]
    horizons = [20, 50] if smoke else [100, 1000, 10000, 300, 3000]
    hb = 32 if smoke else 2 ** 18
    for vi, (name, extra) in enumerate(variants):
        costs = step_costs(_two_link(100, extra))
        rec.data["meta"][f"cost_{name}"] = costs
        rec.write()
        steps = 100 if smoke else 1000
        sim = _two_link(steps, extra)
        fn = jax.vmap(lambda p: core.rollout(sim.loop, p).metrics["mse"])
        my_batches = batches if vi == 0 else batches[-3:]
        for lg in my_batches:
            B = 2 ** lg
            if rec.left() < (15 if smoke else 25) * (len(variants) - vi - 1) + 5:
                rec.note(f"{name}: batch scan stopped before {B} (time)")
                break
            try:
                _, r, _ = measure(fn, (bcast(sim.params, B),), repeat=1 if lg >= 20 else 2)
            except Exception as exc:  # noqa: BLE001
                rec.note(f"{name}: batch {B} failed ({str(exc)[:200]})")
                break
            eps = B * steps / r["run_s"]
            rec.add({"variant": name, "scan": "batch", "batch": B, "steps": steps, **r, "env_steps_per_s": eps,
                     "roofline_fraction_carry": eps * 2 * costs["carry_bytes"] / bw,
                     "roofline_fraction_cost_bytes": eps * costs["batch1024_per_env"]["bytes_accessed"] / bw})
        for steps in (horizons if vi == 0 else []):
            if rec.left() < (15 if smoke else 25) * (len(variants) - vi - 1) + 5:
                rec.note(f"horizon scan stopped before {steps} steps (time)")
                break
            sim = _two_link(steps, extra)
            fn = jax.vmap(lambda p: core.rollout(sim.loop, p).metrics["mse"])
            _, r, _ = measure(fn, (bcast(sim.params, hb),), repeat=1)
            rec.add({"variant": name, "scan": "horizon", "batch": hb, "steps": steps, **r,
                     "env_steps_per_s": hb * steps / r["run_s"], "seconds_per_step": r["run_s"] / steps})


# ----------------------------------------------------------------------------------------------
# (d) Gradient of the tuner's loss (all tuned gains) against a forward batch.


def part_grad(rec, smoke):
    jax.config.update("jax_enable_x64", True)
    from diffctrl import tune as tuning

    sets = ["tune.val_batch=0", "tune.eval_batch=0"]
    if smoke:
        sets += ["tune.batch=4", "tune.run.horizon=0.04", "tune.run.steady_start=0.02"]
    raw = config.load_raw(config_file("tune_two_link.toml"), sets)
    p = tuning.make_problem(config.validate(raw, extra_sections=("tune",)))
    th = p.theta({k: config.get_field(p.cfg, k) for k in p.shapes})
    sc = {k: jnp.ones((), p.dtype) for k in p.weights}
    eps = p.settings.eps_end
    rec.data["meta"] = {**device_info(), "batch": p.settings.batch, "n_params": p.n_params,
                        "steps": p.loop_forward.config.n_steps, "auto_mode": p.grad_mode,
                        "segment": p.loop_reverse.config.checkpoint_segment}
    fns = [("forward batch (loss only)", lambda t: tuning.batch_loss(p, t, eps, sc)[0]),
           ("forward mode (jacfwd)", lambda t: tuning.value_and_grad(p, t, eps, sc, "forward")[:2]),
           ("reverse (checkpointed segments)", lambda t: tuning.value_and_grad(p, t, eps, sc, "reverse")[:2])]
    base = None
    for name, f in fns:
        if rec.left() < 10:
            rec.note(f"{name}: skipped (time)")
            break
        _, r, _ = measure(f, (th,), repeat=3)
        base = base or r
        rec.add({"mode": name, **r, "time_x_forward": r["run_s"] / base["run_s"],
                 "bytes_x_forward": (r["bytes"] / base["bytes"]) if r["bytes"] and base["bytes"] else None})


from gpu_cli_parts import part_sweep, part_tune  # noqa: E402  (the CLI parts, (e))

PARTS = {"profile": part_profile, "jaka": part_jaka, "rollout": part_rollout, "two_link": part_two_link,
         "grad": part_grad, "sweep": part_sweep, "tune": part_tune}
