"""Local stability of the JAKA loop at the paper's rates (issue 27, item 2): the eigenvalues of the
linearised multi-rate loop about a held reference.

The loop of diffctrl/configs/jaka_paper.toml (with the case's overrides) is made time-invariant
over one sampling period of S = run.sample_every control steps, as ``diffctrl.analysis``'s
equilibrium case does for one step: the reference held at x_d(steady_start) of Eq. (54), the
disturbance off, q0 = that reference at rest, float64.  Two more changes make the linearisation
the one of the moving loop rather than of an arm at rest: the Coulomb term f_c tanh(q̇/v_c) is
off (at q̇ = 0 it linearises to a viscous b = f_c/v_c = 200 s^-1 x M_ii that the moving arm does
not have), and the deadzone is off (the configs compensate it with its exact inverse, so
deadzone o inverse is the identity away from zero torque, where the inverse jumps and J1's
gravity-free equilibrium torque sits).

The loop at rest on the held reference is a fixed point x* of every step (built directly:
the torque that holds the true arm, the observer on it, the NDO's d̂ = −f; ``fixed_point``, the
residual |G(x*) − x*| printed); the Jacobian of the period map G = F_{k+S-1} o ... o F_k (k a
sample step, after S steps from the start so that the implicit observer's clock is that of the
steady sampling; ``diffctrl.stability.period_jacobian`` (one ``jax.jacfwd`` through ``diffctrl.core.step``) on the state vector of
``diffctrl.linear.layout``) there is the monodromy Phi of the S-periodic loop, and the loop is
locally stable iff every multiplier |mu| < 1.  (Newton on G(x) − x from a settled run does not
serve: the unstable cases do not settle, and off the implicit observer's sliding set z2's row is
a unit row, so G − I is singular.)  Printed per case: the per-step radius
max|mu|^(1/S), the largest multipliers with their modulus, angle (rad per period) and the states
with the largest share of the eigenvector.

The Kalman observer (``observer.discretization = "kalman"``) is analysed at its rest state
x̂ = [q*, 0, −f(, 0)] (q̂̈ = f + d̂ = 0).  The explicit observer is not analysed this way: its sign terms linearise to zero at the fixed
point (sgn'(0) = 0, the double-where |x|^p), which leaves an open-loop model predictor with
multipliers 1, a statement about the linearisation, not the loop.

    PYTHONPATH=. python experiments/jaka_stability.py [--case NAME=OVERRIDE;OVERRIDE ...]
        [--scale FIELD=F1,F2,...] [--out experiments/results/jaka_stability/jaka_stability.json] [--bounds]

``--bounds`` prints the reduced per-joint numbers the multipliers are read against (from the
config's k1, K and rates, no JAX): M_ii, the e–z design pole k1 + 1/sqrt(M_ii) and its floor
1/sqrt(M_ii) (the BLF's unit-spring cross term), the velocity gain g = K_i/M_ii + k1, the
largest pole a critically damped PD design keeps stable with one period of latency at h (10 %
heavier arm), the sampling Nyquist frequency pi/(S h), the one-step Taylor prediction's loop gain
g h (stable below 2/3, module text of docs/jaka.md) and the old (I4) feedthrough g S h / 2.
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from diffctrl import xla_flags

xla_flags.apply_defaults()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import config, core, io, linear, stability, timebase  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NEWTON = 2  # Newton steps on G(x) − x from the rest state
KALMAN = ["observer.discretization='kalman'", "observer.aligned=true", "observer.kf_order=2", "observer.kf_q=1e4"]
CASES = {  # name -> overrides of jaka_paper.toml
    "implicit": ["observer.discretization='implicit'"],
    "implicit_aligned": ["observer.discretization='implicit'", "observer.aligned=true"],
    "kalman": KALMAN,  # issue 27, item 3: the multi-rate Kalman observer at t_k (diffctrl/observers/kalman.py)
}


def held_case(overrides: list[str], base: str = "jaka_paper.toml"):
    """``base`` with ``overrides``, the reference held at x_d(steady_start), made linearisable."""
    path = config.packaged_config(base)
    raw = config.load_raw(path, overrides)
    cfg = config.validate(raw)
    p = config.kinds.reference_params(cfg["reference"], np.float64)
    t = cfg["run"]["steady_start"]
    q_star = (p.offset + np.sum(p.amplitude * np.sin(p.omega * t + p.phase), axis=-1)).tolist()
    n, S, dt = len(q_star), cfg["run"]["sample_every"], cfg["run"]["dt"]
    zero = [[0.0]] * n
    steps = 3 * S
    held = overrides + [
        "reference.preset='custom'", f"reference.offset={q_star}", f"reference.amplitude={zero}",
        f"reference.omega={zero}", f"reference.phase={zero}", f"disturbance.amplitude={[0.0] * n}",
        *([f"plant.coulomb={[0.0] * n}"] if "coulomb" in cfg["plant"] else []), "actuator.deadzone='none'",
        f"plant.q0={q_star}", "plant.qd0=" + str([0.0] * n), f"run.horizon={steps * dt!r}",
        f"run.steady_start={dt!r}", "run.save_every=1", "run.dtype='float64'"]
    return config.load(path, held), S, q_star


def fixed_point(loop, params, c0, q_star, k: int, use_ndo: bool = True):
    """The carry at rest on the held reference q*: the torque tau* that holds the true arm
    (q̈ = 0, linear in tau), the observer on it (q̂ = y = q*, q̂̇ = 0, z2 = 0, model input
    a = f + d̂ = 0 with d̂ = −f, f = M0⁻¹(tau* − G0)), the previous torque and sample those of
    rest; clocks and constants from ``c0`` (the carry before the sample step ``k``)."""
    dtype = c0.y_held.dtype
    q = jnp.asarray(q_star, dtype)
    zero = jnp.zeros_like(q)
    plant = c0.plant._replace(q=q, qd=zero)
    time = timebase.at_step(k, loop.config.dt, dtype)
    acc = lambda tau: loop.plant.step(params.plant, plant, core.PlantInput(tau=tau, t=time))[1].qdd
    tau = -jnp.linalg.solve(jax.jacfwd(acc)(zero), acc(zero))
    if not hasattr(c0.observer, "levant"):  # the Kalman observer: x = [q*, 0, d̂ = −f (, 0)]
        x = jnp.zeros_like(c0.observer.x).at[:, 0].set(q)
        obs = c0.observer._replace(x=x)
        f = loop.observer.step(params.observer, obs, core.ObserverInput(y=q, tau=tau, fresh=jnp.ones((), dtype)))[1].f
        obs = obs._replace(x=x.at[:, 2].set(-f))
        return c0._replace(plant=plant, observer=obs, y_held=q, tau_model=tau,
                           cmd_pending=tau if loop.config.delay else None)
    lev = c0.observer.levant._replace(z0=q, z1=zero, z2=zero)
    implicit = hasattr(lev, "z0c")
    if implicit:
        lev = lev._replace(z0c=q, a=zero)
        if getattr(lev, "ia", None) is not None:
            lev = lev._replace(ia=zero, dv=zero)
    obs = c0.observer._replace(levant=lev)
    f = loop.observer.step(params.observer, obs, core.ObserverInput(y=q, tau=tau, fresh=jnp.ones((), dtype)))[1].f
    d_hat = -f if use_ndo else zero  # the NDO's d̂ = −f at rest (q̈ = 0); without it z2 carries −f
    a = f + d_hat
    obs = obs._replace(ndo=obs.ndo._replace(oa=d_hat, ob=zero),
                       levant=lev._replace(z2=-a, **(dict(a=a) if implicit else {})))
    if implicit and getattr(lev, "ia", None) is not None:  # multi-rate: Σ h a since the sample, the frozen offset 0
        obs = obs._replace(levant=obs.levant._replace(ia=lev.tau * a, dv=zero))
    return c0._replace(plant=plant, observer=obs, y_held=q, tau_model=tau,
                       cmd_pending=tau if loop.config.delay else None)


def period_jacobian(sim, S: int, q_star):
    """jit(params -> (x*, Phi, residual)): the rest state x*, the Jacobian Phi of the S-step period
    map there (the monodromy of the S-periodic loop) and max |G(x*) − x*|."""
    loop = sim.loop
    lay = linear.layout(loop, sim.params)

    def run(params):
        c0 = linear.run_to(loop, params, S)  # one sampling period: the clocks of steady sampling
        c0 = fixed_point(loop, params, c0, q_star, S, sim.config["observer"]["use_ndo"])

        def jac(x):  # (Phi, G(x)): one jacfwd of the S-step map, its value as the primal
            Phi, end = stability.period_jacobian(loop, params, lay.unpack(x, c0), S, S, lay=lay)
            return Phi, lay.pack(end)

        def newton(i, state):  # refine (exact already with the NDO; without it the rest has an error e != 0)
            x, _, _ = state
            Phi, Gx = jac(x)
            step = jnp.linalg.solve(Phi - jnp.eye(x.size, dtype=x.dtype), Gx - x)
            return jnp.where(i < NEWTON, x - step, x), Phi, jnp.max(jnp.abs(Gx - x))

        d = lay.dim
        return jax.lax.fori_loop(0, NEWTON + 1, newton, (lay.pack(c0), jnp.zeros((d, d)), jnp.zeros(())))

    return jax.jit(run), lay


def spectrum(Phi: np.ndarray, names, S: int, top: int = 6) -> list[dict]:
    lam, vec = np.linalg.eig(Phi)
    order = np.argsort(-np.abs(lam))
    out = []
    seen = set()
    for i in order:
        if len(out) >= top:
            break
        key = (round(abs(lam[i]), 10), round(abs(np.angle(lam[i])), 10))
        if key in seen:  # one of a complex pair
            continue
        seen.add(key)
        v = np.abs(vec[:, i])
        share = v / v.sum()
        idx = np.argsort(-share)[:4]
        out.append({"abs": float(abs(lam[i])), "angle": float(abs(np.angle(lam[i]))),
                    "per_step": float(abs(lam[i]) ** (1.0 / S)),
                    "states": [(names[j], round(float(share[j]), 3)) for j in idx]})
    return out


def delay_bound(h: float, mass_ratio: float = 1.1) -> float:
    """The largest omega (rad/s) at which the critically damped PD design u = −M0(ω² x + 2ω ẋ) keeps
    the double integrator M ẍ = u (M = mass_ratio x M0) stable under a zero-order hold of period h
    and one period of latency (u_k from x_{k−1}); per joint, the BLF's e–z pair of jaka_paper.toml."""
    def radius(w):
        A = np.array([[1.0, h], [0.0, 1.0]])
        B = np.array([[0.5 * h * h], [h]]) / mass_ratio
        K = np.array([[w * w, 2.0 * w]])
        return np.abs(np.linalg.eigvals(np.block([[A, B], [-K, np.zeros((1, 1))]]))).max()
    ws = np.linspace(1.0, 20.0 / h, 20000)
    return float(ws[np.argmax([radius(w) >= 1.0 for w in ws])])


def bounds(cfg: dict) -> dict:
    """Per joint: M_ii (from K_i = k1 M_ii + 2 sqrt(M_ii), the configs' rule), the e–z pole k1 + 1/sqrt(M_ii),
    the velocity gain g = K_i/M_ii + k1 (1/s) and the reduced-loop numbers it is compared with."""
    h, S = cfg["run"]["dt"], cfg["run"]["sample_every"]
    k1, K = np.asarray(cfg["controller"]["k1"], float), np.asarray(cfg["controller"]["K"], float)
    sq = (-2.0 + np.sqrt(4.0 + 4.0 * k1 * K)) / (2.0 * k1)
    g = K / sq ** 2 + k1
    return {"M_ii": (sq ** 2).tolist(), "pole": (k1 + 1.0 / sq).tolist(), "spring_floor": (1.0 / sq).tolist(),
            "velocity_gain": g.tolist(), "latency_bound": delay_bound(h), "nyquist_sampling": math.pi / (S * h),
            "taylor_gain": (g * h).tolist(), "i4_feedthrough": (g * S * h / 2).tolist()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", action="append", default=[],
                    help="NAME=OVERRIDE;OVERRIDE... (default: the CASES of this script)")
    ap.add_argument("--scale", action="append", default=[],
                    help="FIELD=F1,F2,... : also the multipliers with FIELD x each factor (one compile per case)")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/jaka_stability/jaka_stability.json"))
    ap.add_argument("--bounds", action="store_true", help="only the reduced per-joint numbers (no JAX, instant)")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)  # the analysis runs in float64 (run.dtype below)
    b = bounds(config.load(config.packaged_config("jaka_paper.toml")).config)
    for key, v in b.items():
        print(f"{key:18s} " + (" ".join(f"{x:9.4g}" for x in v) if isinstance(v, list) else f"{v:.4g}"))
    if args.bounds:
        return
    cases = dict(CASES)
    if args.case:
        cases = {c.split("=", 1)[0]: [o for o in c.split("=", 1)[1].split(";") if o] for c in args.case}
    scales = [(s.split("=")[0], [float(f) for f in s.split("=")[1].split(",")]) for s in args.scale]
    rows = []
    for name, ov in cases.items():
        sim, S, q_star = held_case(ov)
        f, lay = period_jacobian(sim, S, q_star)
        fields = [fl for fl, _ in scales]
        build = config.param_builder(sim.config, fields) if fields else None
        base = {fl: np.asarray(config.get_field(sim.config, fl), np.float64) for fl in fields}
        variants = [("config", sim.params)]
        for fl, factors in scales:
            for x in factors:
                variants.append((f"{fl} x {x:g}", build({**base, fl: base[fl] * x})))
        for label, params in variants:
            t0 = time.perf_counter()
            x, Phi, res = jax.block_until_ready(f(params))
            wall = time.perf_counter() - t0
            Phi = np.asarray(Phi)
            ok = np.all(np.isfinite(Phi))
            spec = spectrum(Phi, lay.names, S) if ok else []
            r = spec[0]["per_step"] if spec else math.inf
            print(f"{name:18s} {label:26s} residual {float(res):.1e}  max|mu|^(1/{S}) = {r:.5f}  "
                  f"({'stable' if r < 1 else 'UNSTABLE'}; {wall:.1f} s)", flush=True)
            for s in spec[:4]:
                print(f"{'':46s}|mu| {s['abs']:.4g} arg {s['angle']:.3f}  "
                      + ", ".join(f"{n} {w:.2f}" for n, w in s["states"]), flush=True)
            rows.append({"case": name, "overrides": ov, "variant": label, "sample_every": S, "q_star": q_star,
                         "residual": float(res), "radius_step": r, "multipliers": spec, "state_dim": lay.dim,
                         "wall_s": wall})
    io.write_json(args.out, {"rows": rows, "bounds": b, "provenance": io.provenance(None, 0)})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
