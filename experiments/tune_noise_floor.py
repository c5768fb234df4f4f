"""How much of the tuned error is the sensor's?  The gains of a ``tune_seeds.py`` run (per
``run.seed``: the paper's start and the tuned values) evaluated on that seed's held-out
scenarios twice: as drawn (position noise of std up to ``noise.position_std``'s high bound) and
with the same scenarios' noise set to zero (everything else identical).  One table printed
(held-out × below the paper gains per joint, both ways), JSON written with provenance.

    PYTHONPATH=. python experiments/tune_noise_floor.py experiments/results/evosax_vs_cma/tune_seeds_h200_cma.json \
        [--json experiments/results/tune_noise_floor/tune_noise_floor.json]

The loop: the tune config's evaluation case (its ``[run]``: the implicit observer at dt = 2e-3,
20 s, steady window t >= 5 s), ``tune.eval_batch`` held-out scenarios, one vmapped evaluation
per seed and noise setting (:func:`diffctrl.tune.evaluate`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()

import jax.numpy as jnp  # noqa: E402

from diffctrl import config, io  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402
from diffctrl.provenance import provenance  # noqa: E402


def ratios(problem, gains: list[dict]) -> dict:
    before, after = (tuning.held_out_summary(e["held_out"]) for e in tuning.evaluate(problem, gains))
    return {"ratio": [b / a for b, a in zip(before["mae_steady_deg_mean"], after["mae_steady_deg_mean"])],
            "paper_mae": before["mae_steady_deg_mean"], "tuned_mae": after["mae_steady_deg_mean"],
            "ok": [before["n_ok"], after["n_ok"], after["n"]]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("seeds_json", help="a tune_seeds.py result (its config, sets and per-seed gains)")
    ap.add_argument("--json", default=str(ROOT / "experiments/results/tune_noise_floor/tune_noise_floor.json"))
    args = ap.parse_args()
    src = json.loads(Path(args.seeds_json).read_text())
    rows = []
    print(f"{'seed':>4}  {'x below paper, as drawn':>24}  {'x below paper, no noise':>24}  ok")
    for r in src["rows"]:
        if "tuned_gains" not in r:
            continue
        sets = [f"run.seed={r['seed']}", *src.get("sets", [])]
        path = Path(src["config_file"])  # written on another machine: the packaged config of that name
        path = path if path.exists() else config.packaged_config(path.name)
        cfg = config.validate(config.load_raw(path, sets), extra_sections=("tune",))
        p = tuning.make_problem(cfg)
        gains = [r["initial_gains"], r["tuned_gains"]]
        drawn = ratios(p, gains)
        vals, keys = p.sets["eval"]
        quiet = dict(vals, **{"noise.position_std": jnp.zeros_like(vals["noise.position_std"])})
        p0 = p._replace(sets={**p.sets, "eval": (quiet, keys)},
                        cfg={**p.cfg, "noise": {**p.cfg["noise"], "position_std": 0.0}})
        silent = ratios(p0, gains)
        rows.append({"seed": r["seed"], "drawn": drawn, "no_noise": silent})
        f = lambda x: " / ".join(f"{v:.1f}" for v in x["ratio"])
        print(f"{r['seed']:>4}  {f(drawn):>24}  {f(silent):>24}  {drawn['ok'][1]}/{drawn['ok'][2]}, "
              f"{silent['ok'][1]}/{silent['ok'][2]}", flush=True)
    io.write_json(Path(args.json), {**provenance(cfg, None), "source": args.seeds_json,
                                    "source_sets": src.get("sets", []), "rows": rows})
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
