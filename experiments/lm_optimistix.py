"""optimistix's Levenberg-Marquardt beside diffctrl's ``tune.method = "lm"`` on the packaged
tune config (8 shared gains, 32 training scenarios of 4 s, implicit observer, dt = 2e-3).

optimistix minimises a fixed sum of squares inside one jitted ``lax.while_loop``: the residuals
here are diffctrl's at the starting gains (the tracking errors every ``tune.lm.stride`` steps of
the steady window, weighted so that their sum of squares is the rmse loss's majoriser there,
plus the prior), with the weights frozen, and a failed rollout gives non-finite residuals.  It
prints the training loss (the tuner's) at optimistix's result, its step count and wall time, and
the same for diffctrl's LM at the same number of Jacobians; writes a JSON with provenance.

    PYTHONPATH=. python experiments/lm_optimistix.py [--steps 24] [--out experiments/results/lm_optimistix] [--smoke]

Needs ``pip install optimistix`` (not a dependency of diffctrl).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from diffctrl import xla_flags  # noqa: E402

xla_flags.apply_defaults()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from diffctrl import config, io  # noqa: E402
from diffctrl import tune as tuning  # noqa: E402
from diffctrl.provenance import provenance  # noqa: E402
from diffctrl.tune.lm import stride_loop  # noqa: E402
from diffctrl.tune.loss import rollout_residuals  # noqa: E402

SMOKE = ["tune.batch=2", "tune.val_batch=0", "tune.eval_batch=0", "tune.run.horizon=0.4", "tune.run.steady_start=0.2",
         "run.horizon=0.4", "run.steady_start=0.2"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=24, help="optimistix max_steps, and diffctrl LM's step count")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/lm_optimistix"))
    ap.add_argument("--smoke", action="store_true")
    args = ap.parse_args()
    try:
        import optimistix as optx
    except ImportError:
        print("error: this script needs optimistix: pip install optimistix", file=sys.stderr)
        return 2
    out = Path(args.out)
    io.prepare_folder(out)
    steps = 2 if args.smoke else args.steps
    sets = ['tune.method="lm"', f"tune.budget={steps * 5 * (2 if args.smoke else 32)}"] + (SMOKE if args.smoke else [])
    cfg = config.validate(config.load_raw_for_cli("tune_two_link.toml", sets), extra_sections=("tune",))
    p = tuning.make_problem(cfg)
    scales = {k: jnp.asarray(v, p.dtype) for k, v in tuning.initial_scales(p).items()}
    o = dict(p.settings.lm)
    loop = stride_loop(p, o["stride"])
    x0, unravel = ravel_pytree(p.initial_theta())
    vals, keys = p.sets["train"]
    eps = p.settings.eps_end
    B = keys.shape[0]

    def res_all(x):
        (e, _), (loss, ok, a) = jax.vmap(lambda v, k: rollout_residuals(p, loop, unravel(x), eps, v, k, scales))(vals, keys)
        return e, loss, ok, a

    e0, _, _, a0 = jax.jit(res_all)(x0)
    c = jnp.sqrt(1.0 / (scales["rmse_steady"] * a0 * e0.shape[1] * B))  # the majoriser's weights at the start

    def fn(x, _):
        e, _, _, _ = res_all(x)
        return jnp.concatenate([(c[:, None] * e).reshape(-1), jnp.sqrt(o["prior"]) * (x - x0)])

    def solve(x):
        sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-9), x, max_steps=steps, throw=False)
        return sol.value, sol.stats["num_steps"], sol.result._value

    t0 = time.perf_counter()
    x_opt, n_opt, code = jax.block_until_ready(jax.jit(solve)(x0))
    t_opt = time.perf_counter() - t0
    fit = tuning.make_fitness(p, scales)[0]
    loss_opt, ok_opt = (float(np.asarray(v)[0]) for v in fit(x_opt[None]))
    n_opt = int(n_opt)
    t0 = time.perf_counter()
    res = tuning.tune(p, progress=False)
    t_lm = time.perf_counter() - t0
    rep = res.method_report
    rows = [("optimistix LevenbergMarquardt", loss_opt, int(ok_opt), n_opt, t_opt, f"result code {int(code)}"),
            ("diffctrl tune.method = lm", res.history.rows["loss"][-1], int(res.history.rows["n_ok"][-1]),
             rep["jacobians"], t_lm, f"{rep['accepted']} accepted, {rep['cliff_crossings']} cliff crossings")]
    print(f"{'method':32s} {'train loss':>10s} {'ok':>4s} {'steps/Jac.':>10s} {'wall (s)':>9s}  result")
    for name, lo, ok, n, t, r in rows:
        print(f"{name:32s} {lo:10.4f} {ok:4d} {n:10d} {t:9.1f}  {r}")
    io.write_json(out / "lm_optimistix.json", {**provenance(cfg, cfg["run"]["seed"], smoke=args.smoke), "rows": [
        dict(zip(("method", "train_loss", "n_ok", "steps", "wall_s", "result"), r)) for r in rows],
        "optimistix_gains": tuning.gains_report(p, unravel(x_opt)), "lm_gains": res.gains})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
