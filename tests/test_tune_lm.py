"""tune.method = "lm" (trust-region Levenberg-Marquardt on the residual vector) and "cmaes_lm":
the normal equations are the loss's own gradient (the majoriser of rmse is tangent at the
current point), J'J is symmetric positive semi-definite, an accepted step never raises the loss,
the budget counts Jacobians and trials, steps avoid the remembered cliff directions, and a
killed run resumed from its checkpoint equals the uninterrupted one.  Tiny rollouts (0.3 s at
dt = 1e-3), float64."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from diffctrl import config, errors
from diffctrl import tune as tuning
from diffctrl.tune.lm import LM, make_normal_equations

from test_tune import as_scales, kill_and_resume, make

pytestmark = pytest.mark.usefixtures("x64_module")

FIELDS = 'tune.fields=["observer.ndo_c1", "observer.ndo_c2", "controller.k1", "controller.K"]'


def problem(method="lm", budget=40, *extra):
    return make(f'tune.method="{method}"', f"tune.budget={budget}", "tune.checkpoint_every=2", FIELDS,
                "tune.lm.stride=1", "tune.cmaes.popsize=4", *extra)


@pytest.fixture(scope="module")
def lm_run():
    p = problem("lm", 40, "tune.lm.prior=0.0")
    return p, tuning.tune(p, progress=False)


@pytest.mark.parametrize("normalize", ["batch", "joint"])
def test_normal_equations_give_the_gradient_of_the_batch_loss(normalize):
    """With every step of the window as a residual (stride 1), J'r is the batch loss's gradient
    (forward mode, the gradient tuner's) to float64 precision, also with an effort term (a
    per-rollout sqrt residual) and, per joint (tune.normalize = "joint"), both tracking terms
    with their per-joint scales; J'J is symmetric positive semi-definite."""
    weights = "{rmse_steady = 1.0, effort = 0.01}" if normalize == "batch" else \
        "{rmse_steady = 1.0, mse_steady = 0.5, effort = 0.01}"
    p = problem("lm", 40, f"tune.weights={weights}", f'tune.normalize="{normalize}"')
    scales = as_scales(p, tuning.initial_scales(p))
    assert np.shape(scales["rmse_steady"]) == ((2,) if normalize == "joint" else ())
    th = p.initial_theta()
    x, _ = ravel_pytree(th)
    H, g, loss, n_ok = jax.jit(make_normal_equations(p, scales, 1))(x)
    loss_ref, grad, (ok, _) = jax.jit(lambda t: tuning.value_and_grad(p, t, p.settings.eps_end, scales, "forward"))(th)
    np.testing.assert_allclose(float(loss), float(loss_ref), rtol=1e-12)
    assert int(n_ok) == int(np.sum(ok)) == p.settings.batch
    np.testing.assert_allclose(np.asarray(g), np.asarray(ravel_pytree(grad)[0]), rtol=1e-7, atol=1e-12)
    H = np.asarray(H)
    np.testing.assert_allclose(H, H.T, rtol=1e-12, atol=1e-15)
    assert np.linalg.eigvalsh(H).min() > -1e-10 * np.abs(H).max()


def test_an_accepted_step_never_raises_the_loss_and_the_budget_counts_jacobians_and_trials(lm_run):
    p, res = lm_run
    rows = res.history.rows
    loss = np.asarray(rows["loss"])
    assert np.all(np.diff(loss) <= 0.0) and loss[-1] < loss[0]
    rep = res.method_report
    B, trials = p.settings.batch, dict(p.settings.lm)["trials"]
    assert rep["jacobian_rollouts"] == rep["jacobians"] * B
    assert res.rollouts == rep["jacobian_rollouts"] + rep["trial_rollouts"] == rows["rollouts"][-1]
    assert rep["trial_rollouts"] == len(rows["step"]) * trials * B
    assert res.rollouts <= p.settings.total_budget() < res.rollouts + trials * B + B
    assert rep["tangents_per_rollout"] == p.n_params
    # a step after a rejection reuses the Jacobian: one Jacobian per accepted step (plus the first)
    assert rep["jacobians"] == min(rep["accepted"] + 1, len(rows["step"]))


def test_the_reported_loss_is_the_tuner_loss_at_the_current_point(lm_run):
    p, res = lm_run
    m = LM(p, res.scales, 1)
    m.init(p.initial_theta())
    scales = as_scales(p, res.scales)
    f = jax.jit(lambda t: tuning.batch_loss(p, t, p.settings.eps_end, scales)[0])
    np.testing.assert_allclose(float(f(m.current(res.state))), res.history.rows["loss"][-1], rtol=1e-10)


def test_steps_avoid_the_remembered_cliff_directions():
    p = problem("lm", 40)
    m = LM(p, tuning.initial_scales(p), 4)
    st = m.init(p.initial_theta())
    d = np.zeros((m.opts["memory"], m.dim))
    d[0] = np.arange(1.0, m.dim + 1)
    d[0] /= np.linalg.norm(d[0])
    st.update(dirs=d, n_dirs=np.asarray(1))
    Z = m._basis(st)
    assert Z.shape == (m.dim, m.dim - 1)
    np.testing.assert_allclose(Z.T @ d[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(Z.T @ Z, np.eye(m.dim - 1), atol=1e-12)


@pytest.mark.parametrize("method, budget", [("lm", 40), ("cmaes_lm", 56)])
def test_resume_after_a_kill_equals_the_uninterrupted_run(method, budget, tmp_path, lm_run):
    p = lm_run[0] if method == "lm" else problem(method, budget, "tune.lm.global_budget=0.3")
    full = lm_run[1] if method == "lm" else tuning.tune(p, progress=False)
    if method == "cmaes_lm":  # CMA-ES's share (2 generations of 4 x 2), then LM from its best point
        assert full.method_report["cmaes_generations"] == 2 and full.method_report["jacobians"] >= 1
        assert full.rollouts <= p.settings.total_budget()
    resumed = kill_and_resume(p, tmp_path, full)
    assert resumed.history.gains == full.history.gains
    for k in p.shapes:
        np.testing.assert_array_equal(resumed.theta[k], full.theta[k])


def test_lm_settings_are_checked():
    with pytest.raises(errors.ConfigError, match=r"tune.lm.stride = 7 must divide"):
        tuning.make_method(problem("lm", 40, "tune.lm.stride=7"), {"rmse_steady": 1.0, "effort": 1.0,
                                                                   "overload": 1.0, "chatter": 1.0})
    with pytest.raises(errors.ConfigError, match=r"tune.aggregate = 'cvar'.*needs tune.aggregate = \"mean\""):
        problem("lm", 40, 'tune.aggregate="cvar"')
    with pytest.raises(errors.ConfigError, match=r"tune.lm.trials"):
        problem("lm", 40, "tune.lm.trials=0")


def test_the_start_is_returned_unless_the_selection_beats_it_on_the_evaluation_loop(lm_run, monkeypatch):
    """The validation scenarios run on the evaluation's loop decide between the selected point and
    the start: the loss there is the tuner's, and a selected point that does not beat the start
    there is replaced by the start (step 0)."""
    from diffctrl.tune import driver

    p, res = lm_run
    assert res.selected_step > 0 and res.final_check["selected"] < res.final_check["start"]
    # the check's loss at the start is the validation loss of the start: here both loops have the same
    # horizon and window, the evaluation's in float32 (the tuning rollouts float64), hence the tolerance
    assert p.cfg["run"]["horizon"] == dict(p.settings.run)["horizon"] and p.cfg["run"]["dtype"] == "float32"
    v0 = driver.full_validation(p, [p.initial_theta()], res.scales)[0]
    assert v0 == pytest.approx(float(tuning.batch_loss(p, p.initial_theta(), p.settings.eps_end,
                                                       as_scales(p, res.scales), "val")[0]), rel=1e-4)
    monkeypatch.setattr(driver, "full_validation", lambda problem, thetas, scales: [1.0, 1.0])
    again = tuning.tune(p, progress=False)
    assert again.selected_step == 0 and again.final_check == {"start": 1.0, "selected": 1.0}
    for k in p.shapes:
        np.testing.assert_array_equal(again.theta[k], p.initial_theta()[k])
