"""How much does one ``diffctrl tune`` result depend on its draw?  The same config run with
``run.seed`` = 0 .. N-1 (its training, validation and held-out scenarios are drawn from it), each
through the CLI; one table printed (held-out mean steady MAE ratio below the seed's paper gains,
per joint, ok count, selected step, backtracks, wall-clock), JSON written.

    PYTHONPATH=. python experiments/tune_seeds.py [--config diffctrl/configs/tune_two_link.toml] \
        [--seeds 0 1 2 3] [--jobs 2] [--set K=V ...] [--json experiments/results/tune_seeds/tune_seeds.json]

A single gradient descent next to a stability cliff is decided by rounding and by the draw:
the spread across seeds is what a user of the default config should expect (docs/tuning.md).
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from diffctrl import io  # noqa: E402
from diffctrl.provenance import provenance  # noqa: E402


def one(config: str, seed: int, sets: list[str], tmp: Path) -> dict:
    out = tmp / f"seed{seed}"
    argv = [sys.executable, "-m", "diffctrl.cli", "tune", "--config", config, "--out", str(out), "--no-progress",
            "--set", f"run.seed={seed}", *[a for s in sets for a in ("--set", s)]]
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
    row = {"seed": seed, "rc": proc.returncode, "wall_s": time.perf_counter() - t0}
    if proc.returncode != 0:
        return dict(row, error=((proc.stderr or proc.stdout).strip().splitlines() or [""])[-1])
    d = json.loads((out / "result.json").read_text())
    before, after = d["before"]["held_out"], d["after"]["held_out"]
    return dict(row, ratio=[b / a for b, a in zip(before["mae_steady_deg_mean"], after["mae_steady_deg_mean"])],
                paper_mae=before["mae_steady_deg_mean"], tuned_mae=after["mae_steady_deg_mean"],
                ok=f"{after['n_ok']} / {after['n']}", selected_step=d["selected_step"],
                backtracked=d["backtracked_steps"], rollouts=d["rollouts"], method_report=d.get("method_report", {}),
                initial_gains=d["initial_gains"], tuned_gains=d["tuned_gains"],
                moved={k: _factor(d["initial_gains"][k], v) for k, v in d["tuned_gains"].items()})


def _factor(start, end):
    """tuned / start per field (the first joint's for a per-joint field)."""
    first = lambda v: v[0] if isinstance(v, list) else v
    return first(end) / first(start) if first(start) else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "diffctrl/configs/tune_two_link.toml"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--jobs", type=int, default=2, help="tunes run at once")
    ap.add_argument("--set", action="append", default=[], metavar="K=V", help="passed to every run")
    ap.add_argument("--json", default=str(ROOT / "experiments/results/tune_seeds/tune_seeds.json"))
    args = ap.parse_args()
    io.prepare_folder(Path(args.json).parent)  # before any compute
    with tempfile.TemporaryDirectory(prefix="tune_seeds_") as tmp, cf.ThreadPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(lambda s: one(args.config, s, args.set, Path(tmp)), args.seeds))
    print(f"{'seed':>4} {'x below paper j1 / j2':>22} {'ok':>8} {'step':>5} {'backtr.':>7} {'rollouts':>8} {'wall (s)':>8}")
    for r in rows:
        if r["rc"]:
            print(f"{r['seed']:>4} failed (exit {r['rc']}): {r['error']}")
            continue
        print(f"{r['seed']:>4} {r['ratio'][0]:>10.1f} / {r['ratio'][1]:<9.1f} {r['ok']:>8} {r['selected_step']:>5} "
              f"{r['backtracked']:>7} {r['rollouts']:>8} {r['wall_s']:>8.0f}")
    moved = [r for r in rows if not r["rc"]]
    if moved:
        print("tuned / start per field (seeds in order):")
        for k in moved[0]["moved"]:
            print(f"  {k:22s} " + " ".join(f"{r['moved'][k]:8.3g}" for r in moved))
    io.write_json(args.json, {**provenance(None, None, jobs=args.jobs), "config_file": args.config,
                              "sets": args.set, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
