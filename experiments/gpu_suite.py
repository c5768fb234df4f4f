"""diffctrl on one GPU in one command: every measurement of issue 17, each part guarded.

    python experiments/gpu_suite.py --out DIR [--budget-s 540] [--parts profile,jaka,...] [--smoke]

Parts, in this order (each in its own process with its own time limit, so a failure, an
out-of-memory or a timeout of one part still leaves the others; a part writes DIR/<part>.json
after every measurement, so a part killed at its limit keeps what it had measured):

  profile   JAKA control step, stage by stage (physics, M/C v/G, observer, controller,
            actuator) at batch 65536, before/after the issue-17 model cuts (profile_jaka.py)
  jaka      (a) JAKA MJX closed loop at 1 kHz and at 100 Hz / 20 Hz against batch 2^8 ... (stops
            on OOM, on falling throughput past 2^16 or when its time is spent): env-steps/s,
            compile time, memory
  rollout   (b) ``mujoco.rollout`` on os.cpu_count() threads, open loop, same model and step
  two_link  (c) 2-DOF loop: env-steps/s against batch (to 2^22) and horizon, fraction of the
            memory roofline (XLA cost-analysis bytes and carry bytes over the measured
            bandwidth); again with ``observer.discretization=implicit`` where that field exists
            (extra overrides for it: env SUITE_IMPLICIT_SET="run.dt=2e-4;...")
  grad      (d) tuner gradient (all tuned gains; forward and reverse mode) against a forward
            batch at the tuner's batch size (configs/tune_two_link.toml)
  sweep     (e) ``diffctrl sweep`` default config, 1e6 rollouts, end to end (subprocess)
  tune      (e) ``diffctrl tune`` default config end to end (subprocess), held-out result
            against the CPU one in experiments/results/diffctrl_tune/two_link_result.json

Time: each part gets budget_left × weight / (weights of the parts not yet run), so time a part
leaves unused goes to the next ones.  --smoke: tiny sizes, runs on CPU in ~3 minutes.
Writes DIR/<part>.json (7 files) and DIR/suite.json (what each part did, the summary table).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
WEIGHTS = {"profile": 85, "jaka": 165, "rollout": 25, "two_link": 70, "grad": 45, "sweep": 60, "tune": 90}
CLI_PARTS = ("sweep", "tune")  # these run the CLI in a subprocess: their own process keeps off the GPU


def child(args):
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(HERE))
    import gpu_parts

    rec = gpu_parts.Recorder(Path(args.out) / f"{args.child}.json", args.child, args.deadline)
    try:
        gpu_parts.PARTS[args.child](rec, args.smoke)
        rec.data["status"] = "done"
    except Exception as exc:  # noqa: BLE001
        import traceback
        rec.data["status"] = "error"
        rec.data["error"] = f"{type(exc).__name__}: {exc}"[:2000]
        traceback.print_exc()
    rec.write()


def run_part(name, limit, args):
    out = Path(args.out)
    log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"gpu_suite_{os.getpid()}_{name}.log"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env["PYTHONPATH"] = os.pathsep.join(x for x in (str(ROOT), env.get("PYTHONPATH", "")) if x)
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.92")
    if name in CLI_PARTS:
        env["SUITE_JAX_PLATFORMS"] = os.environ.get("JAX_PLATFORMS", "")
        env["JAX_PLATFORMS"] = "cpu"
    # the child stops starting measurements 10% before the hard limit, then is killed at it
    cmd = [sys.executable, __file__, "--child", name, "--out", str(out),
           "--deadline", str(time.time() + 0.9 * limit - 3)] + (["--smoke"] if args.smoke else [])
    t0 = time.time()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT,
                                start_new_session=True)
        try:
            rc = proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            rc = "killed at the time limit"
    wall = time.time() - t0
    tail = log_path.read_text(errors="replace").replace("\r", "\n").splitlines()[-40:]
    path = out / f"{name}.json"
    data = json.loads(path.read_text()) if path.exists() else {"part": name, "status": "no output", "rows": []}
    if rc != 0 or data.get("status") != "done":
        data.setdefault("log_tail", tail)
        if data.get("status") == "running":
            data["status"] = f"stopped ({rc})"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=1))
        os.replace(tmp, path)
    print(f"== {name}: {data.get('status')} in {wall:.0f} s (limit {limit:.0f} s), {len(data['rows'])} rows; "
          f"log {log_path}", flush=True)
    return {"part": name, "rc": rc, "wall_s": wall, "limit_s": limit, "status": data.get("status")}, data


def preflight() -> list[str]:
    """Modules the parts import that a bare device image may lack (checked without importing jax)."""
    import importlib.util
    return [m for m in ("jax", "mujoco", "mujoco.mjx", "optax", "tqdm", "matplotlib")
            if importlib.util.find_spec(m.split(".")[0]) is None]


def g(x, fmt="%.3g"):
    return "-" if x is None else (fmt % x)


def summary_lines(res: dict) -> list[str]:
    L = []
    prof = res.get("profile", {}).get("rows", [])
    if prof:
        whole = next((r["seconds_per_call"] for r in prof if r["stage"].startswith("whole")), None)
        L.append(f"JAKA profile (1 kHz, batch {prof[0]['batch']}): ms per call, % of the whole step")
        for r in prof:
            if "seconds_per_call" in r:
                pct = f"{100 * r['seconds_per_call'] / whole:.0f} %" if whole else ""
                L.append(f"  {r['stage']:46s}{r['seconds_per_call'] * 1e3:10.4f} ms {pct:>6s}")
    jk = res.get("jaka", {}).get("rows", [])
    ro = res.get("rollout", {}).get("rows", [])
    for case in ("1kHz", "100Hz/20Hz"):
        rows = [r for r in jk if r["case"] == case]
        for r in rows:
            L.append(f"JAKA MJX {case:10s} B={r['batch']:7d}: {r['env_steps_per_s']:.3g} env-steps/s, "
                     f"{r['physics_steps_per_s']:.3g} physics steps/s, compile {r['compile_s']:.1f} s, "
                     f"bytes {g(r['bytes'], '%.3g')}, peak {g(r['peak_device_bytes'], '%.3g')}, ok {r['ok_fraction']:.3f}")
        base = [r for r in ro if r["case"] == case]
        if base:
            bb = max(base, key=lambda r: r["physics_steps_per_s"])
            L.append(f"mujoco.rollout {case:10s} {bb['nthread']} threads, B={bb['batch']}: "
                     f"{bb['physics_steps_per_s']:.3g} steps/s")
            if rows:
                best = max(rows, key=lambda r: r["physics_steps_per_s"])
                L.append(f"  => MJX closed loop / mujoco.rollout at best batch {best['batch']}: "
                         f"{best['physics_steps_per_s'] / bb['physics_steps_per_s']:.2f}x (physics steps/s)")
    tl = res.get("two_link", {})
    meta = tl.get("meta", {})
    if tl.get("rows"):
        L.append(f"2-DOF loop (bandwidth measured {g(meta.get('bandwidth_bytes_per_s'))} B/s; carry "
                 f"{meta.get('cost_current', {}).get('carry_bytes')} B; cost-analysis bytes/env-step "
                 f"{g(meta.get('cost_current', {}).get('batch1024_per_env', {}).get('bytes_accessed'))})")
        for r in tl["rows"]:
            extra = (f", roofline {100 * r['roofline_fraction_cost_bytes']:.0f} % (cost bytes) / "
                     f"{100 * r['roofline_fraction_carry']:.0f} % (2 x carry)") if r["scan"] == "batch" else ""
            L.append(f"  {r['variant']:9s} {r['scan']:8s} B={r['batch']:8d} steps={r['steps']:6d}: "
                     f"{r['env_steps_per_s']:.3g} env-steps/s, run {r['run_s']:.3g} s, compile "
                     f"{r['compile_s']:.1f} s{extra}")
    gr = res.get("grad", {}).get("rows", [])
    for r in gr:
        L.append(f"grad {r['mode']:34s}: {r['run_s']:.3g} s = {r['time_x_forward']:.2f}x forward, memory "
                 f"{g(r['bytes_x_forward'], '%.2f')}x (batch {res['grad']['meta']['batch']}, "
                 f"{res['grad']['meta']['n_params']} params)")
    for name in ("sweep", "tune"):
        for r in res.get(name, {}).get("rows", []):
            t = r.get("timing", {})
            s = (f"diffctrl {name}: rc {r['rc']}, wall {r['wall_s']:.1f} s, GPU mem max {g(r['gpu_mem_used_mib_max'])} MiB")
            if name == "sweep":
                s += (f", {r['n']} rollouts: compile {g(t.get('compile_s'))} s, run {g(t.get('run_s'))} s, "
                      f"{g(t.get('rollouts_per_s'))} rollouts/s in the run, {r['rollouts_per_s_end_to_end']:.3g} end to end")
            else:
                s += (f", {r.get('history_rows')} history rows, {r.get('grad_mode')} mode; held-out mae_steady "
                      f"{r.get('held_out_mae_steady_deg_mean')} deg (CPU {r.get('cpu_held_out_mae_steady_deg_mean')})")
            L.append(s)
    return L


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for the JSON files")
    ap.add_argument("--budget-s", type=float, default=540.0, help="total wall-clock budget of all parts")
    ap.add_argument("--parts", default=",".join(WEIGHTS))
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check of the whole suite)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--deadline", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    if args.child:
        return child(args)
    parts = [p for p in args.parts.split(",") if p]
    unknown = [p for p in parts if p not in WEIGHTS]
    if unknown:
        print(f"error: --parts: unknown part(s) {unknown}; known: {list(WEIGHTS)}", file=sys.stderr)
        return 2
    t_start = time.time()
    missing = preflight()
    if missing:
        print(f"preflight: not importable here: {', '.join(missing)} (parts needing them will fail; "
              "tune and grad need optax, sweep and tune need tqdm and matplotlib)", flush=True)
    done, results = [], {}
    for i, name in enumerate(parts):
        left = args.budget_s - (time.time() - t_start)
        limit = left * WEIGHTS[name] / sum(WEIGHTS[p] for p in parts[i:])
        if limit < 5:
            done.append({"part": name, "status": "not run (no time left)"})
            continue
        info, data = run_part(name, limit, args)
        done.append(info)
        results[name] = data
    lines = summary_lines(results)
    meta = next((d.get("meta") for d in results.values() if d.get("meta", {}).get("device")), {})
    head = (f"diffctrl GPU suite — {meta.get('device')} ({meta.get('backend')}), {time.strftime('%Y-%m-%d %H:%M')}, "
            f"{time.time() - t_start:.0f} s of a {args.budget_s:.0f} s budget")
    path = Path(args.out) / "suite.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"argv": sys.argv[1:], "missing_modules": missing, "parts": done,
                               "table": [head, *lines]}, indent=1))
    os.replace(tmp, path)
    print("\n" + head)
    for d in done:
        print(f"  {d['part']:9s} {d.get('status')}  ({g(d.get('wall_s'), '%.0f')} s of {g(d.get('limit_s'), '%.0f')})")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
