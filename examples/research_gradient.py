"""Research code on top of diffctrl: change a component, rebuild the loop, take a gradient and
check it before trusting it.

The idea tested here: add a velocity-damping term τ = τ_BLF − k_d (q̂̇ − ẋ_d) to the paper's
BLF controller (Eq. (38)).  The script reuses the packaged paper case's plant, actuator,
observer and reference, wraps the controller, wires its own loop with ``diffctrl.make_loop``,
differentiates the steady RMS error with respect to k_d (per joint) and compares the gradient
with central differences (``diffctrl.check_grad``), then takes a few gradient steps on k_d.

    python examples/research_gradient.py          # 2 s at dt = 1e-4, float64
    python examples/research_gradient.py --tiny   # 0.3 s at dt = 1e-3 (the test)
"""
import argparse

from diffctrl import walltime, xla_flags

xla_flags.apply_defaults()  # the CLI's XLA flags, before jax is imported

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import diffctrl  # noqa: E402


def with_damping(controller: diffctrl.Component) -> diffctrl.Component:
    """The wrapped controller; its params are {"inner": <the BLF's params>, "k_d": (n,) N·m·s/rad}."""

    def init(params):
        return controller.init(params["inner"])

    def step(params, state, inputs):
        state, tau = controller.step(params["inner"], state, inputs)
        return state, tau - params["k_d"] * (inputs.obs.qd_hat - inputs.ref.xd_dot)

    return diffctrl.Component(init, step)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="a short horizon (for tests)")
    args = ap.parse_args(argv)
    horizon, dt = (0.3, 1e-3) if args.tiny else (2.0, 1e-4)

    jax.config.update("jax_enable_x64", True)  # gradients of a ~1e-9 rad² error: float64
    sim = diffctrl.load_config(None, [
        "run.dtype='float64'", f"run.horizon={horizon}", f"run.dt={dt}", f"run.steady_start={horizon / 2}",
        "run.save_every=1",
        "plant.q0=[2.0, 2.0]", "plant.qd0=[0.5, 0.0]"])  # start on x_d(0): no saturated transient (a kink)
    base = sim.loop
    loop = diffctrl.make_loop(base.config, plant=base.plant, actuator=base.actuator, observer=base.observer,
                              controller=with_damping(base.controller), reference=base.reference)

    def loss(k_d):  # deg, mean over the joints of the steady RMS error
        params = sim.params._replace(controller={"inner": sim.params.controller, "k_d": k_d})
        return diffctrl.rollout(loop, params).metrics["rmse_steady_deg"].mean()

    k_d = jnp.array([1.0, 1.0])
    report = diffctrl.check_grad(lambda p: loss(p["k_d"]), {"k_d": k_d}, eps=1e-3, rtol=1e-3)  # raises on a mismatch
    print("d loss / d k_d, automatic vs central differences (deg per N·m·s/rad):")
    print(report)

    # a few gradient steps on k_d, halving the step when the error grows (backtracking)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    lr = 0.1 / float(jnp.max(jnp.abs(jnp.asarray(report.ad))))  # the first step moves k_d by 0.1 at most
    value, g = value_and_grad(k_d)
    print(f"k_d = [{', '.join(f'{v:.4f}' for v in k_d.tolist())}] N·m·s/rad: steady RMS error {float(value):.6g} deg")
    for _ in range(3):
        trial = jnp.maximum(k_d - lr * g, 0.0)
        v_trial, g_trial = value_and_grad(trial)
        if v_trial < value:
            k_d, value, g = trial, v_trial, g_trial
            print(f"k_d = [{', '.join(f'{v:.4f}' for v in k_d.tolist())}] N·m·s/rad: steady RMS error {float(value):.6g} deg")
        else:
            lr /= 2
            print(f"  (step rejected: error {float(v_trial):.6g} deg; halving the step)")
    rel = float(jnp.max(jnp.abs(jnp.asarray(report.ad)))) / report.value
    print(f"max |d error / d k_d| / error = {rel:.2g} per N·m·s/rad: the extra damping "
          f"{'barely changes' if rel < 1e-2 else 'changes'} the steady error of this loop")
    return report


if __name__ == "__main__":
    main()
    print(walltime.end_to_end())  # the whole wait: imports, compiles, runs
