"""JAKA Zu 7 tuning at the paper's rates (issue 15 item 4): the tune config evaluates exactly the
paper config, the tuned config changes only gains, the tuner runs on the MJX plant (smoke: a few
control steps, batch 2) with forward-mode gradients matching central differences, and the
reference scales and rate overrides of experiments/jaka_rates.py (diffctrl.references.sampling_scales,
diffctrl.plants.mjx_arm.rate_overrides) match their closed forms."""
import math

import jax
import numpy as np
import pytest

from diffctrl import config
from diffctrl import tune as tuning

GAIN_FIELDS = ("observer.l1", "observer.l2", "observer.l3", "observer.lipschitz", "observer.ndo_c1",
               "observer.ndo_c2", "controller.k1", "controller.K")


def test_tune_jaka_evaluates_the_paper_config():
    """Every section of tune_jaka.toml but [tune] is jaka_paper.toml's: the tuner's evaluation
    loop is the one `diffctrl reproduce jaka` runs."""
    tune_raw = config.load_raw(config.packaged_config("tune_jaka.toml"))
    paper_raw = config.load_raw(config.packaged_config("jaka_paper.toml"))
    assert {k: v for k, v in tune_raw.items() if k != "tune"} == paper_raw


def test_tuned_config_changes_only_gains():
    """jaka_paper_tuned.toml is jaka_paper.toml with other observer/controller gains (same arm,
    disturbance, actuator, rates, reference), and `reproduce jaka_tuned` runs it."""
    from diffctrl.jobs import reproduce

    assert reproduce.CASES["jaka_tuned"] == "jaka_paper_tuned.toml"
    tuned = config.load(config.packaged_config("jaka_paper_tuned.toml")).config
    paper = config.load(config.packaged_config("jaka_paper.toml")).config
    differ = []
    for sec in paper:
        for key in paper[sec]:
            if paper[sec][key] != tuned[sec][key]:
                differ.append(f"{sec}.{key}")
    assert differ and set(differ) <= set(GAIN_FIELDS), differ
    for f in differ:
        assert np.all(np.asarray(config.get_field(tuned, f)) > 0), f


SMOKE = ["tune.steps=1", "tune.batch=2", "tune.val_batch=0", "tune.eval_batch=0",
         "tune.run.horizon=0.05", "tune.run.steady_start=0.02", "tune.run.save_every=1", "tune.run.dtype='float64'",
         "tune.fields=['controller.k1']"]


def test_tuner_smoke_on_the_jaka(x64):
    """The gradient tuner on the MJX plant at 100 Hz / 20 Hz (5 control steps with 10 physics
    steps each, one fresh sample, batch 2): one forward-mode step whose gradient matches central
    differences of the training loss, to finite positive gains.  (One gain: each compile of the
    MJX loop costs tens of seconds on the shared CPU.)"""
    raw = config.load_raw_for_cli("tune_jaka.toml", SMOKE)
    problem = tuning.make_problem(config.validate(raw, extra_sections=("tune",)))
    assert problem.grad_mode == "forward" and problem.n_params == 1
    assert problem.cfg_train["run"]["sample_every"] == 5 and problem.cfg_train["run"]["substeps"] == 10
    result = tuning.tune(problem, progress=False)
    row = {k: v[0] for k, v in result.history.rows.items()}
    assert row["n_ok"] == 2 and math.isfinite(row["loss"]) and row["grad_norm"] > 0
    (p,) = problem.shapes
    theta0 = problem.theta(result.initial_gains)
    # the training loss through the program the tuner's loss scales' pass ran (its forward program
    # at one row: no third compile of the MJX loop), at the tuned scales
    scales = {k: jax.numpy.asarray(v, problem.dtype) for k, v in result.scales.items()}
    f = lambda th: float(tuning.forward_batch(problem, np.asarray([[float(th[p])]]), problem.settings.eps_start,
                                              scales, "train")[0][0])
    assert f(theta0) == pytest.approx(row["loss"], rel=1e-9)
    h = 1e-4
    fd = (f({p: theta0[p] + h}) - f({p: theta0[p] - h})) / (2 * h)
    assert row["grad_norm"] == pytest.approx(abs(fd), rel=1e-4)
    tuned = result.state.theta[p]
    assert float(tuned - theta0[p]) * fd < 0  # the step went downhill
    g = np.asarray(result.gains[p])
    assert np.all(np.isfinite(g)) and np.all(g > 0)


def test_rate_sweep_reference_scales():
    """ZOH bound h/2 mean|x_d'| and 2nd-order bound h^2/6 mean|x_d''| (the reference scales that
    experiments/jaka_rates.py prints) against their closed forms for one sine a sin(w t) over whole
    periods: mean|x_d'| = 2 a w / pi, mean|x_d''| = 2 a w^2 / pi."""
    from diffctrl import references
    from diffctrl.config import kinds
    from diffctrl.plants import mjx_arm

    a, w = 0.05, math.pi  # period 2 s; window [5, 20) s... 7.5 periods: use [4, 20) = 8 periods
    cfg = {"run": {"steady_start": 4.0, "horizon": 20.0},
           "reference": {"kind": "sum_of_sines", "preset": "custom", "offset": [0.0],
                         "amplitude": [[a]], "omega": [[w]], "phase": [[0.3]]}}
    s = references.sampling_scales(kinds.reference_params(cfg["reference"], np.float64),
                                   cfg["run"]["steady_start"], cfg["run"]["horizon"], 20.0)
    deg, h = 180.0 / math.pi, 1.0 / 20.0
    assert s["zoh_deg"][0] == pytest.approx(h / 2 * 2 * a * w / math.pi * deg, rel=1e-3)
    assert s["second_order_deg"][0] == pytest.approx(h * h / 6 * 2 * a * w * w / math.pi * deg, rel=1e-3)
    assert mjx_arm.rate_overrides(100, 20) == ["run.dt=0.01", "run.sample_every=5", "run.substeps=10",
                                               "run.save_every=1"]
    assert mjx_arm.rate_overrides(1000, 1000)[1:3] == ["run.sample_every=1", "run.substeps=1"]
