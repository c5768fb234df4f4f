"""Tune the paper's 8 shared gains from Python by Levenberg-Marquardt on the tracking errors
(``tune.method = "lm"``), then compare before and after on held-out scenarios of the full
20-s paper case.

Uses the packaged tuning config (diffctrl/configs/tune_two_link.toml: scenarios, loss, the exact
implicit loop at dt = 2e-3, 4-s tuning rollouts) with fewer scenarios and a smaller budget.  The
same at full size, checkpointed and resumable: ``diffctrl tune --config tune_two_link.toml``
(docs/tuning.md).

    python examples/tune_gains.py            # 8 scenarios, 400 rollouts (docs/tuning.md gives its time)
    python examples/tune_gains.py --tiny     # 2 scenarios of 0.4 s, 2 steps (the test)
"""
import argparse

from diffctrl import walltime, xla_flags

xla_flags.apply_defaults()  # the CLI's XLA flags, before jax is imported

import numpy as np  # noqa: E402

from diffctrl import config  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402

CONFIG = config.packaged_config("tune_two_link.toml")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="a few short steps (for tests)")
    args = ap.parse_args(argv)
    batch, steps = (2, 2) if args.tiny else (8, 10)
    trials = 4  # tune.lm.trials: one step = a Jacobian of the batch + 4 damped trial steps, one batch each
    sets = ['tune.method="lm"', f"tune.budget={batch * (1 + trials) * steps}", f"tune.batch={batch}",
            f"tune.val_batch={batch}", "tune.val_every=5", "tune.eval_batch=4"]
    if args.tiny:
        sets += ["tune.run.horizon=0.4", "tune.run.steady_start=0.2", "run.horizon=0.4", "run.steady_start=0.2",
                 "tune.eval_batch=2"]
    problem = tuning.make_problem(config.validate(config.load_raw(CONFIG, sets), extra_sections=("tune",)))
    result = tuning.tune(problem, progress=False)  # no `out`: nothing written
    loss = result.history.rows["loss"]
    print(f"training loss: {loss[0]:.4g} -> {loss[-1]:.4g} over {len(loss)} steps, {result.rollouts} rollouts "
          f"(selected step {result.selected_step})")
    print(f"{'gain':22s} {'before':>10s} {'after':>10s}")
    for path, before in result.initial_gains.items():
        print(f"{path:22s} {np.mean(before):10.4g} {np.mean(result.gains[path]):10.4g}")
    before, after = tuning.evaluate(problem, [result.initial_gains, result.gains])
    mae = [np.asarray(r["held_out"]["mae_steady_deg"]).mean(axis=0) for r in (before, after)]
    ok = int(np.sum(np.asarray(after["held_out"]["status"]) == 0))
    print(f"held-out steady MAE (deg, mean of {len(after['held_out']['status'])} scenarios): "
          f"{np.array2string(mae[0], precision=5)} -> {np.array2string(mae[1], precision=5)} "
          f"({' / '.join(f'{b / a:.1f}x' for b, a in zip(mae[0], mae[1]))} lower), {ok} ok")
    return result, mae


if __name__ == "__main__":
    main()
    print(walltime.end_to_end())  # the whole wait: imports, compiles, runs
