"""Held-out quality along a tuning run: at each validated step of finished ``diffctrl tune``
runs, the point the run would return if it stopped there (the best validated so far), evaluated
on the run's own held-out scenarios (its config and ``run.seed``), as × below the starting gains
on the worse joint, against training rollouts and wall-clock.  One curve per run; the
evaluations of a run are one vmapped call (:func:`diffctrl.tune.evaluate`).

    PYTHONPATH=. python experiments/tune_heldout_curves.py NAME=RUN_DIR/history.json [...]
        [--out experiments/results/tune_heldout_curves/tune_heldout_curves]

The loop: each run's evaluation case (its config's ``[run]``; the packaged 2-link tune: the
implicit observer at dt = 2e-3, 20 s, steady window t >= 5 s), ``tune.eval_batch`` held-out
scenarios.  Writes OUT.png and OUT.json (the curves, each history's provenance).  Wall-clock is
the run's own, as measured where it ran (compiles included, the final evaluation excluded).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))
from tune_curves import curve  # noqa: E402  (the best-validated-so-far walk of a history)


def points(h: dict) -> list[dict]:
    """(step, rollouts, wall, values) of the best validated point so far at each validated step
    (:func:`tune_curves.curve`)."""
    c, step = curve(h["rows"]), h["rows"]["step"]
    return [{"step": step[j], "rollouts": r, "wall_s": w, "val_loss_best": v,
             "values": {p: g[i] for p, g in h["gains"].items()}}
            for j, r, w, v, i in zip(c["row"], c["rollouts"], c["wall_s"], c["val_loss_best"], c["best_row"])]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=HISTORY", help="a label and a run's history.json")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/tune_heldout_curves/tune_heldout_curves"))
    args = ap.parse_args(argv)
    runs = []
    for entry in args.runs:
        name, sep, path = entry.partition("=")
        if not sep or not Path(path).is_file():
            print(f"error: {entry!r}: give NAME=PATH to an existing history.json", file=sys.stderr)
            return 2
        runs.append((name, path, json.loads(Path(path).read_text())))

    from diffctrl import xla_flags

    xla_flags.apply_defaults()
    from diffctrl import config, io
    from diffctrl import tune as tuning

    curves = {}
    for name, path, h in runs:
        cfg = config.validate(h["config"], extra_sections=("tune",))
        problem = tuning.make_problem(cfg)
        pts = points(h)
        start = problem.gains(problem.initial_theta())  # the run's start (history's rows begin at step 1)
        evals = tuning.evaluate(problem, [start] + [p["values"] for p in pts])
        s0 = tuning.held_out_summary(evals[0]["held_out"])
        for p, e in zip(pts, evals[1:]):
            s = tuning.held_out_summary(e["held_out"])
            ratio = [a / b for a, b in zip(s0["mae_steady_deg_mean"], s["mae_steady_deg_mean"])]
            p.update(ratio=ratio, worse=min(ratio), ok=f"{s['n_ok']} / {s['n']}")
            del p["values"]
        curves[name] = {"points": pts, "source": path, "command": h.get("command"), "git": h.get("git"),
                        "versions": h.get("versions"), "seed": cfg["run"]["seed"]}
        for p in pts:
            print(f"{name:24s} step {int(p['step']):4d}  {p['rollouts']:7.0f} rollouts  {p['wall_s']:7.1f} s  "
                  f"held-out x {' / '.join(f'{r:.1f}' for r in p['ratio'])}  ({p['ok']} ok)", flush=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for name, c in curves.items():
        for ax, key in zip(axes, ("rollouts", "wall_s")):
            ax.plot([p[key] for p in c["points"]], [p["worse"] for p in c["points"]], "o-", label=name)
    for ax, label in zip(axes, ("training rollouts", "wall-clock of the run (s)")):
        ax.set(xlabel=label, ylabel="held-out × below the start, worse joint", xlim=(0, None), ylim=(0, None))
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    io.save_figure(fig, out.with_suffix(".png"))
    io.write_json(out.with_suffix(".json"), {**io.provenance({}, 0), "curves": curves})
    print(f"wrote {out.with_suffix('.png')}, {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
