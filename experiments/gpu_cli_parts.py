"""Part (e) of experiments/gpu_suite.py: the CLI end to end, ``diffctrl sweep`` (1e6 rollouts)
and ``diffctrl tune`` (default config), each in a subprocess (see gpu_parts.py for the others).

The process running these parts is kept off the GPU (JAX_PLATFORMS=cpu, set by the suite) so
that the CLI gets the whole card; the CLI runs without preallocation, so the polled
``nvidia-smi`` figure is what it really used.
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def config_file(name: str) -> Path:
    """A shipped config: ``configs/NAME`` in the repository or ``diffctrl/configs/NAME`` (packaged)."""
    for p in (ROOT / "configs" / name, ROOT / "diffctrl" / "configs" / name):
        if p.exists():
            return p
    raise FileNotFoundError(f"no config {name} under {ROOT}/configs or {ROOT}/diffctrl/configs")


def _gpu_mem_poller(stop, out):
    if not shutil.which("nvidia-smi"):
        return
    while not stop.is_set():
        try:
            v = subprocess.run(["nvidia-smi", "--query-gpu=memory.used", "--format=csv,noheader,nounits"],
                               capture_output=True, text=True, timeout=5).stdout.split()
            out.append(max(int(x) for x in v))
        except Exception:  # noqa: BLE001
            pass
        stop.wait(1.0)


def run_cli(rec, argv, timeout):
    """Run ``python -m diffctrl.cli ARGV``; wall-clock, exit status, output tail, GPU memory."""
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false", "PYTHONUNBUFFERED": "1"}
    if "SUITE_JAX_PLATFORMS" in env:  # this process was kept off the GPU; the CLI gets it back
        orig = env.pop("SUITE_JAX_PLATFORMS")
        env.pop("JAX_PLATFORMS", None)
        if orig:
            env["JAX_PLATFORMS"] = orig
    env["PYTHONPATH"] = os.pathsep.join(x for x in (str(ROOT), env.get("PYTHONPATH", "")) if x)
    mem, stop = [], threading.Event()
    th = threading.Thread(target=_gpu_mem_poller, args=(stop, mem), daemon=True)
    th.start()
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "diffctrl.cli", *argv], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=max(timeout, 1))
        rc = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        rc = "timeout"
    wall = time.perf_counter() - t0
    stop.set()
    th.join(timeout=2)
    return {"argv": argv, "rc": rc, "wall_s": wall, "gpu_mem_used_mib_max": max(mem) if mem else None,
            "host_peak_rss_mib_children": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
            "output_tail": out[-3000:].replace("\r", "\n")[-1500:]}


def part_sweep(rec, smoke):
    tmp = Path(tempfile.mkdtemp(prefix="suite_sweep_"))
    n, batch = (64, 32) if smoke else (1_000_000, 262_144)
    sets = [f"sweep.n={n}", f"sweep.batch={batch}", "sweep.trajectories=0"]
    if smoke:
        sets += ["run.horizon=0.05", "run.steady_start=0.02"]
    argv = ["sweep", "--config", str(config_file("sweep_two_link.toml")), "--out", str(tmp / "sweep"), "--no-progress",
            *[a for s in sets for a in ("--set", s)]]
    r = run_cli(rec, argv, rec.left() - 3)
    man = tmp / "sweep" / "sweep.json"
    if man.exists():
        sessions = json.loads(man.read_text()).get("sessions", [])
        if sessions:
            r["timing"] = sessions[-1]
    summ = tmp / "sweep" / "summary.json"
    if summ.exists():
        s = json.loads(summ.read_text())
        r["summary_status"] = s.get("status")
    r["n"], r["rollouts_per_s_end_to_end"] = n, n / r["wall_s"]
    rec.add(r)
    shutil.rmtree(tmp, ignore_errors=True)


def part_tune(rec, smoke):
    tmp = Path(tempfile.mkdtemp(prefix="suite_tune_"))
    sets = []
    if smoke:
        sets = ["tune.steps=2", "tune.batch=2", "tune.val_batch=2", "tune.val_every=1", "tune.eval_batch=2",
                "tune.run.horizon=0.04", "tune.run.steady_start=0.02", "run.horizon=0.05", "run.steady_start=0.02"]
    argv = ["tune", "--config", str(config_file("tune_two_link.toml")), "--out", str(tmp / "tune"),
            *[a for s in sets for a in ("--set", s)]]
    r = run_cli(rec, argv, rec.left() - 3)
    res = tmp / "tune" / "result.json"
    if res.exists():
        d = json.loads(res.read_text())
        ho = d.get("after", {}).get("held_out", {})
        r.update(grad_mode=d.get("grad_mode"), n_params=d.get("n_params"), selected_step=d.get("selected_step"),
                 held_out_mae_steady_deg_mean=ho.get("mae_steady_deg_mean"), held_out_ok=ho.get("n_ok"),
                 tuned_gains=d.get("tuned_gains"))
        ref = ROOT / "experiments/results/diffctrl_tune/two_link_result.json"
        if ref.exists() and not smoke:
            cpu = json.loads(ref.read_text())["after"]["held_out"]["mae_steady_deg_mean"]
            r["cpu_held_out_mae_steady_deg_mean"] = cpu
            if ho.get("mae_steady_deg_mean"):
                r["held_out_ratio_gpu_over_cpu"] = [a / b for a, b in zip(ho["mae_steady_deg_mean"], cpu)]
    hist = tmp / "tune" / "history.json"
    if hist.exists():
        r["history_rows"] = len(json.loads(hist.read_text()).get("rows", []))
    rec.add(r)
    shutil.rmtree(tmp, ignore_errors=True)


