"""The Kalman observer's design numbers at the JAKA's 100 Hz / 20 Hz (issue 27, item 3): steady mean
|e| per joint of diffctrl/configs/jaka_paper_kf.toml over a set of (observer.kf_q, controller.k1)
values, K_i = k1 M_ii + 2 sqrt(M_ii) (the configs' rule, M_ii from jaka_paper.toml's K at k1 = 10),
one vmapped batch (one compile) per observer.kf_order.

    PYTHONPATH=. python experiments/jaka_kf_scan.py [--orders 1,2] [--set KEY=VALUE ...]
        [--out experiments/results/jaka_kf_scan/jaka_kf_scan.json]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from diffctrl import xla_flags

xla_flags.apply_defaults()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core, io  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("observer.kf_q", "controller.k1", "controller.K")
K10 = np.array([37.8, 35.1, 6.29, 0.598, 0.208, 0.0357])  # jaka_paper.toml's K at k1 = 10
SQ = (-2.0 + np.sqrt(4.0 + 40.0 * K10)) / 20.0  # sqrt(M_ii)
# (label, kf_q per joint, k1) per kf_order
SETS = {1: [(f"q={q:g}", [q] * 6, 10.0) for q in (1e-2, 1.0, 1e2, 1e4)],
        2: [(f"q={q:g}", [q] * 6, 10.0) for q in (1e2, 3e3, 1e4, 3e4, 1e5)]
        + [("q=3e4 on J1-J3, 1e4 on J4-J6", [3e4] * 3 + [1e4] * 3, 10.0), ("q=1e4, k1=20", [1e4] * 6, 20.0)]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orders", default="1,2")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/jaka_kf_scan/jaka_kf_scan.json"))
    args = ap.parse_args()
    rows = []
    for order in map(int, args.orders.split(",")):
        sim = config.load(config.packaged_config("jaka_paper_kf.toml"), args.set + [f"observer.kf_order={order}"])
        build = config.param_builder(sim.config, list(FIELDS))
        sets = SETS[order]
        g = {"observer.kf_q": jnp.asarray([s[1] for s in sets], jnp.float32),
             "controller.k1": jnp.asarray([[s[2]] * 6 for s in sets], jnp.float32),
             "controller.K": jnp.asarray([s[2] * SQ ** 2 + 2 * SQ for s in sets], jnp.float32)}
        t0 = time.perf_counter()
        m = jax.tree.map(np.asarray, jax.block_until_ready(jax.jit(jax.vmap(
            lambda x: core.rollout(sim.loop, build(x)).metrics))(g)))
        wall = time.perf_counter() - t0
        for i, (label, q, k1) in enumerate(sets):
            e = m["mae_steady_deg"][i]
            rows.append({"kf_order": order, "label": label, "kf_q": q, "k1": k1, "K": (k1 * SQ ** 2 + 2 * SQ).tolist(),
                         "status": int(m["status"][i]), "mae_steady_deg": e.tolist(), "wall_s_batch": wall})
            print(f"order {order} {label:32s} {'ok' if m['status'][i] == 0 else 'FAIL':4s} "
                  + " ".join(f"{x:7.4f}" for x in e) + f"  worst {e.max():.4f}", flush=True)
        print(f"(order {order}: {wall:.0f} s, compile included)", flush=True)
    io.write_json(args.out, {"rows": rows, "common_overrides": args.set,
                             "provenance": io.provenance(config.load(config.packaged_config("jaka_paper_kf.toml")).config, 0)})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
