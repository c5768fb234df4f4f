"""Your own controller through every tool: simulate, sweep, tune and the tuned comparison.

The controller here lives in this file, outside the package: PD + gravity compensation with the
hybrid observer's disturbance estimate fed forward,

    τ = G0(q̂) − K_p e − K_d ė − w M0(q̂) d̂,   e = q̂ − x_d,

(d̂ is the NDO's lumped disturbance at acceleration level, Eq. (14)-(19), so M0 d̂ is its torque;
w = 0 is the packaged ``pd_gravity``).  It is a ``Component(init, step)`` plus a
``ControllerKind`` declaring its config fields; ``diffctrl.register_controller`` makes
``controller.kind = "pd_dob"`` build it, so every config-driven tool takes it:

* ``diffctrl.load_config`` + ``diffctrl.rollout``  (``diffctrl simulate``),
* ``diffctrl.sweep``                                (``diffctrl sweep``),
* ``diffctrl.tune``                                 (``diffctrl tune``),
* ``diffctrl.compare.tuned``                        (``diffctrl compare --tuned``).

From the command line the same module is loaded with ``--plugin``:
``diffctrl --plugin examples/own_controller.py simulate --set "controller.kind='pd_dob'"``
(an installed package declares an entry point instead: docs/own-controller.md).

    python examples/own_controller.py          # 2 s runs, 16-rollout sweep, 8 tuning steps, compare vs the proposed
    python examples/own_controller.py --tiny   # 0.4 s runs, 4 rollouts, 2 steps, one method (the test)
"""
import argparse
import tempfile
from typing import Any, NamedTuple

from diffctrl import walltime, xla_flags

xla_flags.apply_defaults()  # the CLI's XLA flags, before jax is imported

import jax  # noqa: E402
import numpy as np  # noqa: E402

import diffctrl  # noqa: E402
from diffctrl.compare import tuned  # noqa: E402
from diffctrl.spec import ControllerKind, Field  # noqa: E402


class PDDOBParams(NamedTuple):
    Kp: jax.Array  # (n,) N·m/rad
    Kd: jax.Array  # (n,) N·m·s/rad
    w: jax.Array  # () weight of the disturbance feed-forward
    model: Any  # nominal model params (the controller's model of the arm)


def make_pd_dob(sec: dict, ctx) -> diffctrl.Component:
    """The component; ``sec`` is the validated [controller] section, ``ctx.model`` the nominal model."""
    model = ctx.model

    def init(params: PDDOBParams):
        return ()

    def step(params: PDDOBParams, state, inputs):
        obs, ref = inputs.obs, inputs.ref
        e, e_dot = obs.q_hat - ref.xd, obs.qd_hat - ref.xd_dot
        tau = -params.Kp * e - params.Kd * e_dot + model.gravity(params.model, obs.q_hat)
        return state, tau - params.w * (model.mass_matrix(params.model, obs.q_hat) @ obs.d_hat)

    return diffctrl.Component(init, step)


# The [controller] section: each field once (type, default, bounds, unit).  tunable=True: in the
# tuner's default field list (a gain > 0, tuned in log space).  ``kind`` is added by the registry.
KIND = ControllerKind(
    fields={"Kp": Field("vec", 900.0, gt=0, tunable=True, unit="N·m/rad", doc="proportional gain"),
            "Kd": Field("vec", 60.0, gt=0, tunable=True, unit="N·m·s/rad", doc="derivative gain"),
            "w": Field("float", 1.0, ge=0, doc="weight of the disturbance feed-forward (0: PD + gravity)")},
    params_type=PDDOBParams,
    derive=lambda v, ctx: {"model": ctx.nominal},  # params that are not one field each
    make=make_pd_dob)

diffctrl.register_controller("pd_dob", KIND)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="short runs, few rollouts (for tests)")
    args = ap.parse_args(argv)
    horizon, n_sweep, steps, batch = (0.4, 4, 2, 2) if args.tiny else (2.0, 16, 8, 4)
    # The paper case with the controller switched: the BLF's keys are dropped (a logged note) and
    # its k_a = 100 rad stays the output constraint (task.constraint).
    # (--tiny's 0.2 s window still holds the start-up: the smoke threshold keeps its status "ok")
    smoke = ["task.track_tol_deg=360.0"] if args.tiny else []
    case = ["controller.kind='pd_dob'", f"run.horizon={horizon}", f"run.steady_start={horizon / 2}",
            "run.save_every=1", *smoke]

    # 1. simulate
    sim = diffctrl.load_config(None, case)
    m = jax.jit(lambda p: diffctrl.rollout(sim.loop, p).metrics)(sim.params)
    print(f"simulate: steady MAE {np.array2string(np.asarray(m['mae_steady_deg']), precision=4)} deg, "
          f"status {int(m['status'])} (0 = ok)")

    # 2. sweep: the feed-forward weight and the payload error drawn per rollout, in memory
    raw = diffctrl.config.load_raw(None, case)
    raw["sweep"] = {"n": n_sweep, "batch": n_sweep, "metrics": ["mae_steady_deg"], "worst": 1, "trajectories": 0,
                    "vary": {"controller.w": {"dist": "uniform", "low": 0.0, "high": 1.0},
                             "plant.err_m2": {"dist": "uniform", "low": -0.3, "high": 0.5}}}
    res = diffctrl.sweep.sweep(diffctrl.sweep.from_raw(raw), progress=False)
    infl = res.summary["influence"]["by_param"]
    print(f"sweep: {res.summary['n']} rollouts, status {res.summary['status']}; Spearman rank correlation "
          f"with the worst joint's steady MAE: " + ", ".join(f"{k} {v['spearman']:+.2f}" for k, v in infl.items()))

    # 3. tune K_p, K_d by gradient descent over randomised payloads
    raw = diffctrl.config.load_raw(None, case)
    raw["tune"] = {"method": "gradient", "fields": ["controller.Kp", "controller.Kd"], "steps": steps,
                   "batch": batch, "val_batch": batch, "val_every": 1, "eval_batch": 2,
                   "run": {"horizon": horizon, "steady_start": horizon / 2},
                   "vary": {"plant.err_m2": {"dist": "uniform", "low": -0.1, "high": 0.1}}}
    problem = diffctrl.tune.make_problem(diffctrl.config.validate(raw, extra_sections=("tune",)))
    result = diffctrl.tune.tune(problem, progress=False)
    print("tune: " + ", ".join(f"{k} {np.mean(result.initial_gains[k]):.4g} -> {np.mean(v):.4g}"
                               for k, v in result.gains.items()))

    # 4. the tuned comparison: the method beside the packaged ones, every method tuned alike
    methods = '["pd_dob"]' if args.tiny else '["proposed", "pd_dob"]'
    sets = [f"run.horizon={max(horizon, 0.6)}", "run.steady_start=0.2", "compare.pd_dob.label='PD + DOB feed-forward'",
            "compare.pd_dob.controller.kind='pd_dob'", 'compare.pd_dob.tune_fields=["controller.Kp", "controller.Kd"]',
            f"compare.tune.methods={methods}", f"compare.tune.steps={steps}", f"compare.tune.batch={batch}",
            f"compare.tune.val_batch={batch}", "compare.tune.val_every=1", "compare.tune.eval_batch=2",
            f"compare.tune.run.horizon={horizon}", f"compare.tune.run.steady_start={horizon / 2}",
            'compare.tune.run.dtype="float32"', *smoke]
    raw = diffctrl.config.load_raw(diffctrl.compare.default_config_path(), sets)
    with tempfile.TemporaryDirectory() as out:
        report = tuned.compare_tuned(raw, out, progress=False, log=lambda msg: None)
    print(report.markdown)
    return m, res, result, report


if __name__ == "__main__":
    main()
    print(walltime.end_to_end())  # the whole wait: imports, compiles, runs
