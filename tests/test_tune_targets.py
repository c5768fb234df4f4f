"""Issue 15's tuning targets: the tail-aware batch loss (CVaR), the steady peak commanded torque
metric, and the packaged robust tune config.

Float64 (module fixture); rollouts are tiny (0.3 s at dt = 1e-3, near the reference), as in
tests/test_tune.py.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config, runner
from diffctrl import tune as tuning
from diffctrl.tune import loss as loss_lib

from test_tune import TINY_RUN

TUNE_TOML = config.packaged_config("tune_two_link.toml")
ROBUST_TOML = config.packaged_config("tune_two_link_robust.toml")
# three drawn fields wide enough to spread the tiny batch's losses (shared with test_tune_limits)
TINY_VARY = ('tune.vary={"plant.err_m1" = {dist = "uniform", low = -0.3, high = 0.3}, '
             '"disturbance.amplitude" = {dist = "uniform", low = 0.0, high = 20.0}, '
             '"disturbance.phase" = {dist = "uniform", low = 0.0, high = 6.0}}')
TINY = TINY_RUN + ["tune.batch=4", "tune.val_batch=2", "tune.val_every=1", "tune.eval_batch=2", TINY_VARY]

pytestmark = pytest.mark.usefixtures("x64_module")


def make(*overrides, path=TUNE_TOML) -> tuning.Problem:
    raw = config.load_raw(path, TINY + list(overrides))
    return tuning.make_problem(config.validate(raw, extra_sections=("tune",)))



def ones(p):
    return {k: jnp.ones((), p.dtype) for k in p.weights}


# 4 ok rollouts (losses 1, 5, 3, 2) and one failure: fail_penalty 10 x 1/5 = 2 on top of the tail
@pytest.mark.parametrize("alpha, expected", [
    (0.25, 5.0 + 2.0),                           # m = 1: the worst ok rollout
    (0.5, (5.0 + 3.0) / 2 + 2.0),                # m = 2: the two worst
    (0.625, (5.0 + 3.0 + 0.5 * 2.0) / 2.5 + 2.0),  # m = 2.5: the third at half weight
    (1.0, (1.0 + 5.0 + 3.0 + 2.0) / 4 + 2.0),    # the mean aggregate
])
def test_cvar_is_the_hand_computed_tail_mean(alpha, expected):
    losses = jnp.asarray([1.0, 5.0, 3.0, 2.0, jnp.nan])  # the failed rollout's own loss is never read
    ok = jnp.asarray([True, True, True, True, False])
    assert float(loss_lib.cvar(losses, ok, alpha, 10.0)) == pytest.approx(expected, rel=1e-12)
    assert float(loss_lib.cvar(losses, ok & False, alpha, 10.0)) == pytest.approx(10.0)  # all failed


def test_aggregate_weights_are_the_derivatives_and_zero_for_failures():
    p = make('tune.aggregate="cvar"', "tune.cvar_alpha=0.5")
    losses = jnp.asarray([1.0, 5.0, 3.0, jnp.nan])
    ok = jnp.asarray([True, True, True, False])
    value, w = loss_lib.aggregate(p, losses, ok)
    # m = 0.5 x 3 ok = 1.5: the worst ok rollout (5) at 1/m, the next (3) at 0.5/m; the failure
    # adds fail_penalty / 4 and no weight
    assert float(value) == pytest.approx((5.0 + 0.5 * 3.0) / 1.5 + p.settings.fail_penalty / 4, rel=1e-12)
    np.testing.assert_allclose(np.asarray(w), [0.0, 1 / 1.5, 0.5 / 1.5, 0.0], rtol=1e-12, atol=1e-15)
    pm = make()  # the mean: 1 / n_ok for each ok rollout
    _, wm = loss_lib.aggregate(pm, losses, ok)
    np.testing.assert_allclose(np.asarray(wm), [1 / 3, 1 / 3, 1 / 3, 0.0], rtol=1e-12)


def test_cvar_gradient_matches_central_differences():
    """The tuner's CVaR loss and gradient (forward mode through the rollouts, weights from the
    ranking) against central differences of the forward batch loss, every tuned gain."""
    p = make('tune.aggregate="cvar"', "tune.cvar_alpha=0.6",  # m = 2.4: a fractional boundary weight
             'tune.fields=["observer.ndo_c2", "controller.k1", "controller.K"]')
    th, sc = p.initial_theta(), ones(p)
    loss, grad, (ok, _) = jax.jit(lambda t: tuning.value_and_grad(p, t, 0.05, sc, "forward"))(th)
    assert bool(np.all(ok))
    per = np.asarray(jax.jit(jax.vmap(lambda v, k: loss_lib.rollout_loss(p, p.loop_forward, th, 0.05, v, k, sc)[0]))(
        *p.sets["train"]))
    assert np.min(np.diff(np.sort(per))) > 1e-6 * np.max(per)  # distinct: the ranking is locally constant
    f = jax.jit(lambda t: tuning.batch_loss(p, t, 0.05, sc)[0])
    assert float(f(th)) == pytest.approx(float(loss), rel=1e-12)
    h = 1e-5
    for k in p.shapes:
        fd = (float(f({**th, k: th[k] + h})) - float(f({**th, k: th[k] - h}))) / (2 * h)
        assert float(grad[k]) == pytest.approx(fd, rel=1e-4, abs=1e-8 * abs(float(loss))), k
    # the mean-aggregate gradient differs: the tail weights are in use
    _, g_mean, _ = jax.jit(lambda t: tuning.value_and_grad(make('tune.fields=["observer.ndo_c2", '
                                                                '"controller.k1", "controller.K"]'),
                                                           t, 0.05, sc, "forward"))(th)
    assert any(abs(float(g_mean[k]) - float(grad[k])) > 1e-6 * abs(float(grad[k])) for k in p.shapes)


def test_tau_cmd_peak_steady_is_the_max_commanded_torque_of_the_window():
    sim = config.load(None, ["run.horizon=0.3", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1",
                             "plant.q0=[1.95, 2.05]"])
    res = runner.run(sim, trajectory=True)
    t, tau = np.asarray(res.trajectory.t), np.asarray(res.trajectory.tau_cmd)
    late = t >= 0.1 - 1e-9
    expect = np.abs(tau[late]).max(axis=0)
    np.testing.assert_allclose(np.asarray(res.metrics["tau_cmd_peak_steady"]), expect, rtol=1e-6)
    # it ignores the start (the whole-run peak of the command is larger here) and is <= it
    assert np.all(expect <= np.abs(tau).max(axis=0))


def test_packaged_robust_config_validates_and_runs_one_tiny_step(tmp_path):
    raw = config.load_raw(ROBUST_TOML, [])
    cfg = config.validate(raw, extra_sections=("tune",))
    s = tuning.parse_settings(cfg["tune"])
    assert s.aggregate == "cvar" and 0 < s.cvar_alpha < 1
    # the training envelope is the default sweep's
    sweep = config.load_raw(config.packaged_config("sweep_two_link.toml"), [])
    assert set(sweep["sweep"]["vary"]) <= set(cfg["tune"]["vary"])
    p = tuning.make_problem(config.validate(config.load_raw(ROBUST_TOML, [
        "run.horizon=0.3", "run.steady_start=0.1", "tune.run.horizon=0.3", "tune.run.steady_start=0.1",
        "tune.budget=40", "tune.batch=4", "tune.val_batch=2", "tune.val_every=1", "tune.eval_batch=2"]),
        extra_sections=("tune",)))  # one CMA-ES generation: popsize 10 x batch 4
    assert p.settings.method == "cmaes" and dict(p.settings.init)["controller.k1"] == 253.0
    np.testing.assert_allclose(float(p.gains(p.initial_theta())["controller.k1"]), 253.0, rtol=1e-9)
    assert config.get_field(p.cfg, "controller.k1") == [100.0, 100.0]  # the paper's gains stay the baseline
    res = tuning.tune(p, out=tmp_path / "t", progress=False)
    assert res.history.rows["step"] == [1] and np.isfinite(res.history.rows["loss"][0])
    rep = tuning.report(p, tuning.evaluate(p, [res.gains], trajectory=True)[0])
    assert rep["held_out"]["n"] == 2 and len(rep["held_out"]["tau_cmd_peak_steady_max"] or [0, 0]) == 2
    from diffctrl import metrics

    assert rep["held_out"]["failed"] == metrics.failure_rate(2 - rep["held_out"]["n_ok"], 2)


def test_rollout_clip_scales_each_rollout_gradient_to_the_norm():
    gains = 'tune.fields=["observer.ndo_c2", "controller.k1", "controller.K"]'
    p0, p1 = make("tune.batch=1", gains), make("tune.batch=1", gains, "tune.rollout_clip=1e-3")
    th, sc = p0.initial_theta(), ones(p0)
    _, g0, _ = jax.jit(lambda t: tuning.value_and_grad(p0, t, 0.05, sc, "forward"))(th)
    _, g1, _ = jax.jit(lambda t: tuning.value_and_grad(p1, t, 0.05, sc, "forward"))(th)
    norm = float(np.sqrt(sum(float(np.sum(np.square(g))) for g in g0.values())))
    assert norm > 1e-3  # the clip is active
    for k in g0:
        np.testing.assert_allclose(np.asarray(g1[k]), np.asarray(g0[k]) * 1e-3 / norm, rtol=1e-10)


def test_rollout_clip_survives_a_gradient_whose_square_overflows_float32():
    """A float32 rollout gradient of ~1e22 (its sum of squares is inf) is clipped to the norm,
    not zeroed by c / inf (diffctrl.optim.global_norm scales before squaring)."""
    f32 = ['run.dtype="float32"', 'tune.run.dtype="float32"']
    p = make("tune.batch=1", *f32, "tune.rollout_clip=1.0", 'tune.fields=["controller.k1", "controller.K"]')
    sc = {k: jnp.asarray(1e-25 if k == "rmse_steady" else 1.0, p.dtype) for k in p.weights}  # loss ~1e22
    _, g, _ = jax.jit(lambda t: tuning.value_and_grad(p, t, 0.05, sc, "forward"))(p.initial_theta())
    flat = np.concatenate([np.ravel(np.asarray(v, np.float64)) for v in g.values()])
    assert np.asarray(g["controller.k1"]).dtype == np.float32 and np.all(np.isfinite(flat))
    np.testing.assert_allclose(np.linalg.norm(flat), 1.0, rtol=1e-4)
