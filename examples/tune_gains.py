"""A small gradient tuning run from Python: tune the paper's 8 shared gains against the
steady-state error over randomised scenarios, then compare before and after.

Uses the packaged tuning config (diffctrl/configs/tune_two_link.toml: scenarios, loss weights,
Adam on log-gains, the exact implicit loop) as one descent with a short horizon, few scenarios
and few steps.  The same at full size, checkpointed and resumable:
``diffctrl tune --config configs/tune_two_link.toml`` (see docs/tuning.md).

    python examples/tune_gains.py            # 10 steps x 4 scenarios of 1 s
    python examples/tune_gains.py --tiny     # 2 steps x 2 scenarios of 0.3 s (the test)
"""
import argparse

from diffctrl import walltime, xla_flags

xla_flags.apply_defaults()  # the CLI's XLA flags, before jax is imported

import jax  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402

CONFIG = config.packaged_config("tune_two_link.toml")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="a few short steps (for tests)")
    args = ap.parse_args(argv)
    steps, batch, horizon = (2, 2, 0.3) if args.tiny else (10, 4, 1.0)
    jax.config.update("jax_enable_x64", True)  # allows float64 rollouts; tune.run.dtype (float32 here) decides
    raw = config.load_raw(CONFIG, [
        'tune.method="gradient"', "tune.budget=0",  # one descent (the packaged config runs CMA-ES)
        f"tune.steps={steps}", f"tune.batch={batch}", f"tune.val_batch={batch}", f"tune.val_every={steps}",
        "tune.eval_batch=2",
        f"tune.run.horizon={horizon}", f"tune.run.steady_start={horizon / 2}", "tune.run.dt=5e-4",
        # the evaluation case: the tuning rollouts' horizon, but float32 and the exact observer
        f"run.horizon={horizon}", f"run.steady_start={horizon / 2}", "run.save_every=10"])
    problem = tuning.make_problem(config.validate(raw, extra_sections=("tune",)))
    result = tuning.tune(problem, progress=False)  # no `out`: nothing written
    loss = result.history.rows["loss"]
    print(f"training loss: {loss[0]:.4g} -> {loss[-1]:.4g} over {len(loss)} steps (selected step {result.selected_step})")
    print(f"{'gain':22s} {'before':>10s} {'after':>10s}")
    for path, before in result.initial_gains.items():
        after = result.gains[path]
        print(f"{path:22s} {np.mean(before):10.4g} {np.mean(after):10.4g}")
    before, after = tuning.evaluate(problem, [result.initial_gains, result.gains])
    for name, res in (("before", before), ("after", after)):
        mae = np.asarray(res["nominal"]["mae_steady_deg"])
        print(f"nominal case {name}: steady MAE {np.array2string(mae, precision=4)} deg")
    print("(a short run on few scenarios: the default config tunes by CMA-ES, 11,520 rollouts on 32 scenarios of "
          "4 s, and selects by validation before claiming anything)")
    return result


if __name__ == "__main__":
    main()
    print(walltime.end_to_end())  # the whole wait: imports, compiles, runs
