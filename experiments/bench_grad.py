"""Cost of one gradient of the tuner's batch loss against one forward batch, and reverse-mode
memory against the horizon.

    PYTHONPATH=. python3 experiments/bench_grad.py [--config diffctrl/configs/tune_two_link.toml]

Uses the tuning rollouts of the config ([tune.run]: the default's 4 s at dt = 2e-3, float32;
``--x64`` for a float64 config) and ``--batch`` rollouts (the default config's training batch
is 32).  Time: best of ``--repeat`` round-robin calls after compilation.  Memory: XLA's temporary buffer
size of the compiled computation (``memory_analysis().temp_size_in_bytes``), which is what
the reverse pass keeps alive.  Profile: the XLA fusions (kernels) of the compiled time step,
per loop component (named scopes of diffctrl.core), forward batch against forward mode: on a
CPU at this batch each kernel costs about the same, so their count is where the time goes.
Prints three tables and writes ``results/bench_grad.json``.
"""
from __future__ import annotations

import argparse
import dataclasses
import collections
import math
import os
import re
import time

from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()  # first, before jax is imported: the CLI's XLA flags

import sys  # noqa: E402

import jax  # noqa: E402

if "--x64" in sys.argv:
    jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from diffctrl import config
from diffctrl import tune as tuning  # noqa: E402
from diffctrl import io  # noqa: E402


def problem_for(args, horizon=None, gains=None, per_joint=True, segment=1):
    sets = list(args.set) + [f"tune.batch={args.batch}", "tune.val_batch=0", "tune.eval_batch=0",
                             f"tune.per_joint={str(per_joint).lower()}", f"tune.segment={segment}"]
    if horizon is not None:
        sets += [f"tune.run.horizon={horizon}", f"tune.run.steady_start={horizon / 2}"]
    if gains is not None:
        sets.append("tune.fields=[" + ", ".join(f'"{g}"' for g in gains) + "]")
    return tuning.make_problem(config.validate(config.load_raw(args.config, sets), extra_sections=("tune",)))


def functions(p):
    th = p.theta({k: config.get_field(p.cfg, k) for k in p.shapes})
    sc = {k: jnp.ones((), p.dtype) for k in p.weights}
    eps = p.settings.eps_end
    return th, {
        "forward batch": jax.jit(lambda t: tuning.batch_loss(p, t, eps, sc)[0]),
        "reverse": jax.jit(lambda t: tuning.value_and_grad(p, t, eps, sc, "reverse")[:2]),
        "forward mode (jacfwd)": jax.jit(lambda t: tuning.value_and_grad(p, t, eps, sc, "forward")[:2]),
    }


SCOPES = ("measurement", "observer", "controller", "actuator", "plant")


def fusions_per_scope(f, x) -> dict:
    """XLA fusions of the compiled time-step body (the largest while loop), by loop component."""
    txt = f.lower(x).compile().as_text()
    bodies, cur = {}, None
    for line in txt.split("\n"):
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(1)
            bodies[cur] = []
        elif cur is not None:
            bodies[cur].append(line)
    names = re.findall(r"while\(.*?body=%?([\w.\-]+)", txt)
    body = max((bodies.get(b, []) for b in names), key=len)
    out = collections.Counter()
    for line in body:
        if " fusion(" in line:
            out[next((k for k in SCOPES if f"/{k}" in line), "metrics, other")] += 1
    return dict(out)


def temp_mib(f, x):
    return f.lower(x).compile().memory_analysis().temp_size_in_bytes / 2 ** 20


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="diffctrl/configs/tune_two_link.toml")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--horizons", default="1,2,4,8", help="tuning horizons (s) of the memory table")
    ap.add_argument("--out", default="results/bench_grad.json")
    ap.add_argument("--x64", action="store_true", help="enable float64 (for a float64 config)")
    args = ap.parse_args()

    # 1. time: one gradient vs one forward batch, reverse mode variants and forward mode by #params.
    # All are compiled first, then timed round-robin (the machine's load drifts), best of --repeat.
    full = problem_for(args)
    n = full.loop_forward.config.n_steps
    seg = int(round(math.sqrt(n)))
    th, fns = functions(full)
    th_s, fns_s = functions(problem_for(args, segment=seg))
    no_remat = full._replace(loop_reverse=full.loop_forward)
    th_n, fns_n = functions(no_remat)
    cases = [("forward batch (loss only)", full.n_params, fns["forward batch"], th),
             ("reverse, no remat", full.n_params, fns_n["reverse"], th_n),
             ("reverse, remat every step", full.n_params, fns["reverse"], th),
             (f"reverse, remat segments of {seg}", full.n_params, fns_s["reverse"], th_s)]
    for gains, per_joint in ((["controller.K"], False), (["controller.k1", "controller.K"], False),
                             (["observer.ndo_c1", "observer.ndo_c2", "controller.k1", "controller.K"], False),
                             (None, False), (None, True)):
        p = problem_for(args, gains=gains, per_joint=per_joint)
        th_p, fns_p = functions(p)
        cases.append(("forward mode (jacfwd)", p.n_params, fns_p["forward mode (jacfwd)"], th_p))
    for _, _, f, x in cases:
        jax.block_until_ready(f(x))
    best = [math.inf] * len(cases)
    for _ in range(args.repeat):
        for i, (_, _, f, x) in enumerate(cases):
            t0 = time.perf_counter()
            jax.block_until_ready(f(x))
            best[i] = min(best[i], time.perf_counter() - t0)
    rows = [(name, P, t) for (name, P, _, _), t in zip(cases, best)]
    t_fwd = rows[0][2]
    dtype = jax.numpy.dtype(full.dtype).name
    print(f"\nOne gradient of the batch loss ({args.batch} rollouts x {n} steps, {dtype}, "
          f"{jax.devices()[0].platform}, {os.cpu_count()} cores)\n")
    print(f"| {'method':34s} | params | time (s) | x forward |")
    print(f"|{'-' * 36}|--------|----------|-----------|")
    for name, P, t in rows:
        print(f"| {name:34s} | {P:6d} | {t:8.3f} | {t / t_fwd:9.2f} |")

    # 2. profile: kernels of the time step by component
    shared = problem_for(args, per_joint=False)  # the default tuner's parameters
    th_d, fns_d = functions(shared)
    prof = {"forward batch": fusions_per_scope(fns_d["forward batch"], th_d),
            f"forward mode ({shared.n_params} params)": fusions_per_scope(fns_d["forward mode (jacfwd)"], th_d)}
    cols = list(SCOPES) + ["metrics, other"]
    print(f"\nXLA fusions of one time step by component ({args.batch} rollouts)\n")
    print("| computation | " + " | ".join(cols) + " | total |")
    print("|---" * (len(cols) + 2) + "|")
    for name, c in prof.items():
        print(f"| {name} | " + " | ".join(str(c.get(k, 0)) for k in cols) + f" | {sum(c.values())} |")

    # 3. memory against the horizon
    mem = []
    for h in [float(x) for x in args.horizons.split(",")]:
        p0 = problem_for(args, horizon=h)
        nh = p0.loop_forward.config.n_steps
        ps = problem_for(args, horizon=h, segment=int(round(math.sqrt(nh))))
        th0, f0 = functions(p0)
        ths, fs = functions(ps)
        no_ckpt = p0._replace(loop_reverse=p0.loop_reverse._replace(
            config=dataclasses.replace(p0.loop_reverse.config, checkpoint=False)))
        th_n, fn = functions(no_ckpt)
        mem.append(dict(horizon=h, steps=nh, forward=temp_mib(f0["forward batch"], th0),
                        reverse_plain=temp_mib(fn["reverse"], th_n), reverse_step=temp_mib(f0["reverse"], th0),
                        reverse_segment=temp_mib(fs["reverse"], ths),
                        forward_mode=temp_mib(f0["forward mode (jacfwd)"], th0)))
    print(f"\nTemporary memory (MiB) of one gradient of the batch loss against the horizon "
          f"({args.batch} rollouts, {full.n_params} params)\n")
    print("| horizon (s) | steps  | forward batch | reverse, no remat | reverse, remat/step | "
          "reverse, segments √n | forward mode |")
    print("|-------------|--------|---------------|-------------------|---------------------|"
          "----------------------|--------------|")
    for m in mem:
        print(f"| {m['horizon']:11.1f} | {m['steps']:6d} | {m['forward']:13.2f} | {m['reverse_plain']:17.2f} | "
              f"{m['reverse_step']:19.2f} | {m['reverse_segment']:20.2f} | {m['forward_mode']:12.2f} |")
    if len(mem) > 1:
        a, b = mem[0], mem[-1]
        k = math.log(b["steps"] / a["steps"])
        slope = {key: math.log(max(b[key], 1e-9) / max(a[key], 1e-9)) / k
                 for key in ("reverse_plain", "reverse_step", "reverse_segment", "forward_mode")}
        print("\nGrowth exponent (memory ∝ steps^p): " + ", ".join(f"{k_}: p = {v:.2f}" for k_, v in slope.items()))
    io.write_json(args.out, {**io.provenance(full.cfg, full.cfg["run"]["seed"]),
                             "batch": args.batch, "steps": n, "dtype": dtype, "fusions_per_step": prof,
                             "time": [dict(method=a, params=b, seconds=c, ratio=c / t_fwd) for a, b, c in rows],
                             "memory": mem})
    print(f"\nwritten {args.out}")


if __name__ == "__main__":
    main()
