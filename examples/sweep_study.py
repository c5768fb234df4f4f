"""A small Monte-Carlo sweep from Python: how robust is the paper's controller to payload,
friction, deadzone and disturbance errors?

Runs the packaged sweep config (diffctrl/configs/sweep_two_link.toml: nine randomised fields) on a
short horizon and a coarse step, in memory, and prints the status counts, the spread of the
steady-state error and which drawn field explains most of it.  The same sweep at full size,
resumable and with figures: ``diffctrl sweep --config configs/sweep_two_link.toml``.

    python examples/sweep_study.py            # 64 rollouts of 2 s at dt = 5e-4
    python examples/sweep_study.py --tiny     # 8 rollouts of 0.3 s (the test)
"""
import argparse

from diffctrl import walltime, xla_flags

xla_flags.apply_defaults()  # the CLI's XLA flags, before jax is imported

import numpy as np  # noqa: E402

from diffctrl import config  # noqa: E402
from diffctrl import sweep as sweeps  # noqa: E402

CONFIG = config.packaged_config("sweep_two_link.toml")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="a few short rollouts (for tests)")
    args = ap.parse_args(argv)
    n, horizon, batch = (8, 0.3, 8) if args.tiny else (64, 2.0, 16)
    # --tiny's 0.15 s window still holds the start-up: the smoke threshold keeps its status "ok"
    smoke = ["task.track_tol_deg=360.0"] if args.tiny else []
    sw = sweeps.load(CONFIG, smoke + [f"sweep.n={n}", f"sweep.batch={batch}", "sweep.trajectories=0", "sweep.worst=3",
                              f"run.horizon={horizon}", f"run.steady_start={horizon / 2}", "run.dt=5e-4",
                              "run.save_every=1"])
    res = sweeps.sweep(sw, progress=False)  # no `out`: in memory
    s = res.summary
    print(f"{s['n']} rollouts of {horizon} s: status {s['status']}")
    mae = np.asarray(res.rollouts["metric/mae_steady_deg"])  # (n, joints), deg
    ok = np.asarray(res.rollouts["metric/status"]) == 0
    for j in range(mae.shape[1]):
        q50, q95 = np.quantile(mae[ok, j], [0.5, 0.95])
        print(f"joint {j + 1}: steady MAE median {q50:.4g} deg, 95th percentile {q95:.4g} deg, max {mae[ok, j].max():.4g} deg")
    print("largest influence on the worst joint's steady MAE (eta² of a 10-bin ANOVA):")
    for field, infl in list(s["influence"]["by_param"].items())[:3]:
        eta2 = infl["eta2"]
        print(f"  {field:24s} eta² = {eta2:.2f}" if eta2 is not None else f"  {field:24s} eta² = n/a")
    worst = s["worst"][0]
    print(f"worst rollout: index {worst['index']}, {sw.options['rank_by']} = {worst[sw.options['rank_by'] + '_max']:.4g} deg")
    return res


if __name__ == "__main__":
    main()
    print(walltime.end_to_end())  # the whole wait: imports, compiles, runs
