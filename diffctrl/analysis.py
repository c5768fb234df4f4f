"""The linear analysis of one config (what ``diffctrl analyze`` runs; engine: returns data,
draws and writes nothing).  Three cases are built from the config, each in float64:

* **periodic**: the reference alone (the disturbance off: Eq. (48)'s 4 s period and its
  (1 − e^{−βt}) envelope share no period with the reference (51), whose period is 4π s), dt
  rounded to T/N so that N steps span exactly one period T (the paper: N = 6283, dt = 2.00006e-3
  s), run from the config's start to its steady window's first step s, then the monodromy
  over steps [s, s + N) (:func:`diffctrl.stability.monodromy`);
* **equilibrium**: the reference held at its value at the steady start (the disturbance off),
  settled, and linearised there with a torque input (:func:`diffctrl.stability.equilibrium`):
  eigenvalues, the LTI model (A, B, C, D) and its frequency response;
* **slices** (optional): the periodic margin along a 1-D slice of each gain (× factors around
  the config's value, shared by all joints), beside the full config's rollout status and
  steady MAE at the same gains: where the loop stops tracking against where it loses stability.
"""
from __future__ import annotations

import math
from fractions import Fraction

import jax
import numpy as np

from diffctrl import config, runner, stability
from diffctrl.errors import UserError

GAINS = ("observer.l1", "observer.l2", "observer.l3", "observer.lipschitz", "observer.ndo_c1",
         "observer.ndo_c2", "controller.k1", "controller.K")  # the packaged tune config's 8 gains
FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)


def reference_period(omega) -> float:
    """The common period 2π / gcd(ω) (s) of a sum-of-sines reference (ω rad/s, zeros ignored;
    gcd of the rational approximations, denominators up to 1000)."""
    w = [Fraction(float(x)).limit_denominator(1000) for x in np.ravel(omega) if float(x) != 0.0]
    if not w:
        raise UserError("analyze: reference.omega is all zero: a constant reference has no period "
                        "(its equilibrium is still analysed)")
    num = math.gcd(*(x.numerator for x in w))
    den = math.lcm(*(x.denominator for x in w))
    return 2.0 * math.pi * den / num


def _float64():
    if not jax.config.jax_enable_x64:
        raise UserError("analyze needs float64: call jax.config.update('jax_enable_x64', True) first")


def periodic_case(raw: dict) -> tuple:
    """(sim, start, N): the config made exactly periodic (module docstring)."""
    cfg = config.validate({k: v for k, v in raw.items() if k in config.SECTIONS})
    run, n = cfg["run"], len(cfg["disturbance"]["amplitude"])
    T = reference_period(cfg["reference"]["omega"])
    N = max(1, round(T / run["dt"]))
    dt = T / N
    start = math.ceil(run["steady_start"] / dt - 1e-9)
    sim = _build(raw, [f"run.dt={dt!r}", f"run.horizon={(start + N) * dt!r}", "run.save_every=1",
                                         "run.dtype='float64'", f"disturbance.amplitude={[0.0] * n}"])
    return sim, start, N


def equilibrium_case(raw: dict, q_star=None) -> tuple:
    """(sim, settle): the reference held at ``q_star`` (default its value at the steady start)."""
    cfg = config.validate({k: v for k, v in raw.items() if k in config.SECTIONS})
    run, n = cfg["run"], len(cfg["disturbance"]["amplitude"])
    if q_star is None:
        p = config.kinds.reference_params(cfg["reference"], np.float64)
        t = run["steady_start"]
        q_star = (p.offset + np.sum(p.amplitude * np.sin(p.omega * t + p.phase), axis=-1)).tolist()
    q_star = [float(q) for q in q_star]
    if len(q_star) != n:
        raise UserError(f"analyze: --q-star has {len(q_star)} values, the arm has {n} joints")
    settle = math.ceil(3.0 / run["dt"])  # 3 s: the paper loop's slowest mode decays ~7/s
    zero = [[0.0]] * n
    sim = _build(raw, [
        "reference.preset='custom'", f"reference.offset={q_star}", f"reference.amplitude={zero}",
        f"reference.omega={zero}", f"reference.phase={zero}", f"disturbance.amplitude={[0.0] * n}",
        f"plant.q0={q_star}", "plant.qd0=" + str([0.0] * n), f"run.horizon={(settle + 1) * run['dt']!r}",
        f"run.steady_start={run['dt']!r}", "run.save_every=1", "run.dtype='float64'"])
    return sim, settle


def _build(raw: dict, overrides: list[str]):
    """The loop sections of ``raw`` (a job's own sections, e.g. [tune], left out) with overrides."""
    loop_raw = {k: v for k, v in raw.items() if k in config.SECTIONS}
    return config.build(config.validate(config.apply_overrides(loop_raw, overrides)))


def analyze(raw: dict, *, q_star=None, omega=None, slices: tuple[str, ...] = (), factors=FACTORS) -> dict:
    """Floquet multipliers, the equilibrium's eigenvalues and frequency response, and optional
    gain slices of one raw config (a dict of sections, e.g. ``config.load_raw(path, overrides)``).
    Needs ``jax_enable_x64``.  Returns plain data (NumPy arrays, floats, lists)."""
    _float64()
    bad = [f for f in factors if not (np.isfinite(f) and f > 0)]
    if slices and (bad or not factors):
        raise UserError(f"analyze: --factors must be positive numbers, got {list(factors)}")
    eq_sim, settle = equilibrium_case(raw, q_star)  # first: checks q_star before any compute
    per, start, N = periodic_case(raw)
    for f in slices:  # an unknown or non-numeric field: its ConfigError before any compute
        config.param_builder(per.config, [f])
    fl = stability.monodromy(per.loop, per.params, start, N)
    eq = stability.equilibrium(eq_sim.loop, eq_sim.params, settle)
    omega = np.geomspace(0.1, 0.999 * math.pi / eq.dt, 400) if omega is None else np.asarray(omega, float)
    out = {
        "periodic": {"dt": per.loop.config.dt, "period_s": fl.period, "steps": N, "start_step": start,
                     "state_dim": len(fl.names), "states": list(fl.names), "log_abs_multipliers": fl.log_abs,
                     "angle_multipliers": fl.angle, "floquet_exponents": fl.exponents,
                     "radius_step": fl.radius_step, "margin": fl.margin, "margin_step": fl.margin_step},
        "equilibrium": {"q_star": eq_sim.config["reference"]["offset"], "dt": eq.dt, "settle_steps": settle,
                        "residual": eq.residual, "eigenvalues_re": eq.eigenvalues.real,
                        "eigenvalues_im": eq.eigenvalues.imag, "margin": eq.margin,
                        "states": list(eq.names), "inputs": list(eq.inputs)},
        "bode": {"omega": omega, "response": eq.frequency_response(omega)},
        "lti": eq,
    }
    if slices:
        out["slices"] = {f: gain_slice(raw, (per, start, N), (eq_sim, settle), f, factors) for f in slices}
    return out


def gain_slice(raw: dict, periodic: tuple, equilibrium: tuple, field: str, factors) -> dict:
    """The periodic case's margin_step and slowest Floquet exponent and the equilibrium's margin
    at ``field`` × factors (all joints), beside the config's own rollout (status, steady MAE) at
    the same gains.  ``periodic`` = :func:`periodic_case`'s, ``equilibrium`` = :func:`equilibrium_case`'s."""
    (per, start, N), (eq_sim, settle) = periodic, equilibrium
    base = np.asarray(config.get_field(per.config, field), np.float64)
    build_per = config.param_builder(per.config, [field])
    build_eq = config.param_builder(eq_sim.config, [field])
    full = _build(raw, ["run.dtype='float64'"])
    build_full = config.param_builder(full.config, [field])
    rows = []
    for f in factors:
        v = base * f
        fl = stability.monodromy(per.loop, build_per({field: v}), start, N)
        eq = stability.equilibrium(eq_sim.loop, build_eq({field: v}), settle)
        m = runner.run(full._replace(params=build_full({field: v}))).metrics
        rows.append({"factor": f, "value": v, "margin_step": fl.margin_step, "exponent": fl.exponents[0],
                     "margin_equilibrium": eq.margin if np.isfinite(eq.residual) else -np.inf,
                     "status": int(m["status"]), "mae_steady_deg": np.asarray(m["mae_steady_deg"])})
    return {"base": base, "rows": rows}
