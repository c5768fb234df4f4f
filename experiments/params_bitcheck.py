"""Rollout metrics through the params paths, to compare two trees bit for bit (issue 24 item 2:
setting a field on the params pytree must not change a number).

For each case (the 2-link paper case with each controller, a blended reference, the explicit
and the Kalman observer; the JAKA paper, Kalman and 1 kHz cases, all at short horizons) it runs
one jitted rollout of the config's own params, a vmapped batch of two through
``param_builder`` of three tunable (leaf) fields plus fields the build derives from
(``plant.err_m2`` / ``plant.mass_error``, ``disturbance.amplitude``, ``plant.q0``), and a
batch through the leaf fields alone; every metric goes into one .npz.

    PYTHONPATH=TREE python experiments/params_bitcheck.py --out A.npz     # once per tree
    python experiments/params_bitcheck.py --compare A.npz B.npz --json results/params_bitcheck/X.json
"""
from __future__ import annotations

import argparse
import sys

CASES = {
    "two_link_paper.toml": ["run.horizon=0.5", "run.steady_start=0.2"],
    "jaka_paper.toml": ["run.horizon=0.1", "run.steady_start=0.05"],
    "jaka_paper_kf.toml": ["run.horizon=0.1", "run.steady_start=0.05"],
    "jaka_1khz.toml": ["run.horizon=0.1", "run.steady_start=0.05"],
}
TWO_LINK_VARIANTS = [("blend", ["reference.blend_time=0.2"]),
                     ("explicit", ['observer.discretization="explicit"', "run.dt=1e-4", "run.horizon=0.05",
                                   "run.steady_start=0.02"]),
                     ("kalman", ['observer.discretization="kalman"'])]
CONTROLLERS = ["blf", "pd_gravity", "nn_adaptive", "fuzzy_adaptive", "robust_adaptive"]


def run_cases() -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from diffctrl import config, core

    out = {}
    for name, ov in CASES.items():
        runs = [(c, [f"controller.kind={c!r}"] if c != "blf" else []) for c in (["blf"] if "jaka" in name else CONTROLLERS)]
        runs += TWO_LINK_VARIANTS if name == "two_link_paper.toml" else []
        for label, extra in runs:
            sim = config.load(config.packaged_config(name), overrides=ov + extra)
            cfg, key = sim.config, jax.random.PRNGKey(0)
            dtype = sim.params.constraint.dtype
            put = lambda tag, m: out.update({f"{name}/{label}/{tag}/{k}": np.asarray(v) for k, v in m.items()})
            put("params", jax.jit(lambda p: core.rollout(sim.loop, p, key).metrics)(sim.params))
            leaf = list(config.tunable_fields(cfg))[:3]
            derived = [p for p in ("plant.err_m2", "plant.mass_error", "disturbance.amplitude", "plant.q0")
                       if p.partition(".")[2] in cfg[p.partition(".")[0]]]
            fields = leaf + derived
            vals = {p: jnp.asarray(config.get_field(cfg, p), dtype) * s for p, s in zip(fields, [1.1, 0.9, 1.2] + [1.1] * 4)}
            batch = {p: jnp.stack([v, v * 1.05]) for p, v in vals.items()}
            for tag, paths in (("builder", fields), ("leaf", leaf)):
                make = config.param_builder(cfg, paths)
                put(tag, jax.jit(jax.vmap(lambda v: core.rollout(sim.loop, make(v), key).metrics))(
                    {p: batch[p] for p in paths}))
            print(name, label, fields, flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="write this tree's metrics to this .npz")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two .npz files bit for bit")
    ap.add_argument("--json", help="with --compare: write the comparison (with provenance) here")
    args = ap.parse_args()
    import numpy as np

    if args.out:
        np.savez(args.out, **run_cases())
    if args.compare:
        a, b = (np.load(f) for f in args.compare)
        differ = sorted(k for k in set(a.files) & set(b.files) if not np.array_equal(a[k], b[k], equal_nan=True))
        res = {"a": args.compare[0], "b": args.compare[1], "arrays": len(a.files),
               "only_in_one": sorted(set(a.files) ^ set(b.files)), "differ": differ,
               "cases": sorted({k.rsplit("/", 2)[0] for k in a.files})}
        print(f"{res['arrays']} arrays, {len(differ)} differ, {len(res['only_in_one'])} in one file only")
        if args.json:
            from diffctrl import io

            io.write_json(args.json, {**res, **io.provenance(None, None)})
        return 1 if differ or res["only_in_one"] else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
