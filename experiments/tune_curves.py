"""Quality against training rollouts and against wall-clock, from the ``history.json`` of
finished ``diffctrl tune`` runs (any method, any number of gains): the validation loss of the
point the run would return if it stopped there (the best validated so far), relative to the
start (the tuner's loss is 1.0 at the starting gains by construction), one curve per run.

    PYTHONPATH=. python experiments/tune_curves.py NAME=RUN_DIR/history.json [...]
        [--out experiments/results/tune_curves/tune_curves]

Writes OUT.png (two panels: against rollouts, against wall-clock, log axes) and OUT.json (the
curves, with each history's own provenance).  Wall-clock is the run's own (compiles included,
the evaluation excluded), as measured on the machine it ran on: say which, and its load.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def curve(rows: dict) -> dict:
    """(history row, rollouts, wall, best validation loss so far, the row of that best point) at
    every validated step."""
    best, at, out = math.inf, -1, {"row": [], "rollouts": [], "wall_s": [], "val_loss_best": [], "best_row": []}
    for i, (r, w, v) in enumerate(zip(rows["rollouts"], rows["wall"], rows["val_loss"])):
        if v is None or not math.isfinite(v):
            continue
        if v < best:
            best, at = v, i
        out["row"].append(i)
        out["rollouts"].append(r)
        out["wall_s"].append(w)
        out["val_loss_best"].append(best)
        out["best_row"].append(at)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=HISTORY", help="a label and a run's history.json")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/tune_curves/tune_curves"))
    args = ap.parse_args(argv)
    curves = {}
    for entry in args.runs:
        name, sep, path = entry.partition("=")
        if not sep or not Path(path).is_file():
            print(f"error: {entry!r}: give NAME=PATH to an existing history.json", file=sys.stderr)
            return 2
        h = json.loads(Path(path).read_text())
        curves[name] = dict(curve(h["rows"]), source=path, command=h.get("command"), git=h.get("git"),
                            versions=h.get("versions"), n_params=n_params(h["config"]))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for name, c in curves.items():
        for ax, key in zip(axes, ("rollouts", "wall_s")):
            ax.step(c[key], c["val_loss_best"], where="post", label=f"{name} ({c['n_params']} gains)")
    for ax, label in zip(axes, ("training rollouts", "wall-clock of the run (s)")):
        ax.set(xscale="log", yscale="log", xlabel=label, ylabel="best validation loss / start")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out.with_suffix(".png"), dpi=130)
    from diffctrl import io

    io.write_json(out.with_suffix(".json"), {**io.provenance({}, 0), "curves": curves})
    for name, c in curves.items():
        print(f"{name:28s} {c['n_params']:3d} gains: best validation loss {c['val_loss_best'][-1]:.3g} of the start "
              f"after {c['rollouts'][-1]:.0f} rollouts, {c['wall_s'][-1]:.0f} s")
    print(f"wrote {out.with_suffix('.png')}, {out.with_suffix('.json')}")
    return 0


def n_params(cfg: dict) -> int:
    """Tuned parameters of a run's config: one per field, or one per joint and field with
    ``tune.per_joint``."""
    t = cfg["tune"]
    return len(t["fields"]) * (len(cfg["task"]["constraint"]) if t.get("per_joint") else 1)


if __name__ == "__main__":
    sys.exit(main())
