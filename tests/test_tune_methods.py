"""The tuners behind one interface (tune.method = gradient | population | cmaes): each lowers a
small problem's loss, a killed run resumed from its checkpoint equals the uninterrupted one,
the budget is counted the same way for all, and a baseline controller's gain is tuned end to
end.  Tiny rollouts (0.3 s at dt = 1e-3) and batches; float64 as the tuner's own setting."""
from __future__ import annotations

import sys

import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config, errors
from diffctrl import tune as tuning

from test_tune import as_scales, jitted_loss, kill_and_resume, make

pytestmark = pytest.mark.usefixtures("x64_module")

FIELDS = 'tune.fields=["observer.ndo_c1", "observer.ndo_c2", "controller.k1", "controller.K"]'
METHOD_SETS = {
    "gradient": ["tune.lr=0.1", "tune.lr_end=0.01"],
    "population": ["tune.lr=0.1", "tune.lr_end=0.01", "tune.population.size=3"],
    "cmaes": ["tune.cmaes.popsize=4", "tune.cmaes.sigma0=0.5"],
}


def problem(method, budget, *extra):
    return make(f'tune.method="{method}"', f"tune.budget={budget}", "tune.checkpoint_every=2", FIELDS,
                *METHOD_SETS[method], *extra)


@pytest.fixture(scope="module", params=list(METHOD_SETS))
def run(request):
    """One short run per method: (problem, result); budgets give 4 steps of each."""
    method = request.param
    budget = {"gradient": 8, "population": 24, "cmaes": 32}[method]  # batch 2: 2, 3 x 2, 4 x 2 per step
    p = problem(method, budget)
    return p, tuning.tune(p, progress=False)


def test_each_method_lowers_the_training_loss_within_the_budget(run):
    p, res = run
    rows = res.history.rows
    assert rows["step"] == [1.0, 2.0, 3.0, 4.0]
    cost = {"gradient": 2, "population": 6, "cmaes": 8}[res.method]
    assert rows["rollouts"] == [cost * k for k in (1, 2, 3, 4)] and res.rollouts == p.settings.total_budget()
    assert np.all(np.diff(rows["wall"]) > 0)
    sc = as_scales(p, res.scales)
    before = float(jitted_loss(p)(p.initial_theta(), 0.05, sc)[0])
    # normalised: 1 per unit weight (overload is 0 at the start near the reference: unit scale)
    assert before == pytest.approx(sum(w for k, w in p.weights.items() if k != "overload"), rel=1e-9)
    assert min(rows["loss"]) < before
    # the selected point is the validated one with the lowest validation loss, and its value is that loss
    val = np.asarray(rows["val_loss"])
    assert np.isnan(val[0]) and np.isfinite(val[1]) and np.isfinite(val[3])
    assert res.selected_step == int(np.nanargmin(val)) + 1
    again = float(jitted_loss(p, "val")(res.theta, 0.05, sc)[0])
    assert again == pytest.approx(np.nanmin(val), rel=1e-9)
    # every validated candidate was counted
    n_cands = {"gradient": 1, "population": 3, "cmaes": 2}[res.method]
    assert rows["val_rollouts"][-1] == 2 * n_cands * p.settings.val_batch


def test_resume_after_a_kill_equals_the_uninterrupted_run(run, tmp_path):
    p, full = run
    resumed = kill_and_resume(p, tmp_path, full)
    assert resumed.history.gains == full.history.gains
    for k in p.shapes:
        np.testing.assert_array_equal(resumed.theta[k], full.theta[k])
    assert resumed.history.rows["wall"][-1] >= resumed.history.rows["wall"][1]  # wall time accumulates

    # a checkpoint of another method (or other settings) is refused in one line
    other = "cmaes" if p.settings.method != "cmaes" else "gradient"
    with pytest.raises(errors.CheckpointError, match="written by a different config"):
        tuning.tune(problem(other, 32), out=tmp_path, resume=True, progress=False)


def test_a_run_compiles_one_forward_and_one_evaluation_program_and_a_second_run_none():
    """CMA-ES with a validation set of the training set's size: the loss scales' pass, every
    generation and every validation run through one compiled forward program (the population's
    width; the validation padded to it gives the unpadded losses), the final check and the report's
    evaluation through one evaluation program (rows computed once), and a second run of the same
    problem object compiles nothing and repeats the first exactly."""
    p = problem("cmaes", 32)  # a problem object of its own: other tests call their programs at other widths
    res = tuning.tune(p, progress=False)
    assert p.settings.val_batch == p.settings.batch
    program = tuning.metrics_program(p)
    assert program._cache_size() == 1
    ev = tuning.evaluate(p, [res.initial_gains, res.gains], trajectory=True)
    again = tuning.evaluate(p, [res.gains])[0]
    assert again["held_out"] is ev[1]["held_out"]  # served from the rows, not run again
    second = tuning.tune(p, progress=False)
    assert program._cache_size() == 1 and second.history.gains == res.history.gains
    for k in ("loss", "val_loss"):
        np.testing.assert_array_equal(second.history.rows[k], res.history.rows[k])
    X = jnp.stack([jnp.concatenate([jnp.ravel(v) for v in (p.initial_theta()[k] for k in sorted(p.shapes))])] * 2)
    X = X.at[1].multiply(1.05)
    sc = as_scales(p, res.scales)
    padded = tuning.forward_batch(p, X, p.settings.eps_end, sc, "val", width=4)
    alone = tuning.forward_batch(p, X, p.settings.eps_end, sc, "val")
    np.testing.assert_allclose(padded[0], alone[0], rtol=1e-12)
    assert padded[0][0] != padded[0][1] and list(padded[1]) == list(alone[1])


@pytest.mark.parametrize("library", ["cma", "evosax"])
def test_cmaes_evaluates_each_generation_as_one_batch_and_replays_deterministically(library):
    p = problem("cmaes", 32, f'tune.cmaes.library="{library}"')
    scales = {k: 1.0 for k in p.weights}
    m = tuning.make_method(p, scales)
    assert (m.popsize, m.cost, m.n_steps) == (4, 8, 4)
    state = m.init(p.initial_theta())
    for _ in range(3):
        state, _ = m.step(state)
    # a new method object (as after a restart) replays the recorded generations exactly
    m2 = tuning.make_method(p, scales)
    s2 = m2.from_arrays(m.to_arrays(state))
    a, _ = m.step(state)
    b, _ = m2.step(s2)
    np.testing.assert_array_equal(a["X"], b["X"])
    np.testing.assert_array_equal(a["f"], b["f"])
    assert len({tuple(x) for x in a["X"].reshape(-1, a["X"].shape[-1])}) == a["X"].shape[0] * m.popsize  # all differ
    # the fitness of a generation equals the batch loss of each candidate alone
    from jax.flatten_util import ravel_pytree
    x = a["X"][-1]
    loss, sc = jitted_loss(p), as_scales(p, scales)
    one = [float(loss(m.unravel(jnp.asarray(xi)), p.settings.eps_end, sc)[0]) for xi in x]
    np.testing.assert_allclose(a["f"][-1], one, rtol=1e-9)  # batched vs alone: float64 rounding only
    assert ravel_pytree(p.initial_theta())[0].shape == (x.shape[1],)
    # a tampered record is refused on replay
    bad = m.to_arrays(state)
    bad["X"] = bad["X"] + 1e-3
    with pytest.raises(errors.CheckpointError, match="replay of generation 1"):
        m2.step(m2.from_arrays(bad))


@pytest.mark.parametrize("library, module", [("cma", "cma"), ("evosax", "evosax.algorithms")])
def test_missing_cma_package_is_a_one_line_error(monkeypatch, library, module):
    monkeypatch.setitem(sys.modules, module, None)  # the import raises ImportError
    p = problem("cmaes", 32, f'tune.cmaes.library="{library}"')
    with pytest.raises(config.ConfigError) as exc:
        tuning.make_method(p, {k: 1.0 for k in p.weights})
    assert f"pip install {library}" in str(exc.value) and "\n" not in str(exc.value)


def test_baseline_controller_gain_is_tuned_end_to_end(tmp_path):
    """pd_gravity's Kp and Kd (declared >= 0, bounded log scale) tuned by gradient through the
    CLI: the loss falls, the tuned values stay in their bounds and tuned.toml runs."""
    from diffctrl import cli
    from test_tune import TINY, TUNE_TOML

    sets = TINY + ['controller.kind="pd_gravity"', "task.constraint=100.0", "controller.Kp=100.0",
                   "controller.Kd=10.0", "observer.use_ndo=false", "tune.steps=4", "tune.lr=0.3", "tune.lr_end=0.1",
                   'tune.fields=[{field = "controller.Kp", low = 10.0, high = 10000.0}, '
                   '{field = "controller.Kd", low = 1.0, high = 1000.0}]']
    args = ["tune", "--config", str(TUNE_TOML), "--out", str(tmp_path), "--no-progress"]
    assert cli.main(args + [a for s in sets for a in ("--set", s)]) == 0
    import json
    res = json.loads((tmp_path / "result.json").read_text())
    hist = json.loads((tmp_path / "history.json").read_text())
    assert res["method"] == "gradient" and res["rollouts"] == 8
    assert min(hist["rows"]["loss"]) < hist["rows"]["loss"][0]
    kp, kd = res["tuned_gains"]["controller.Kp"], res["tuned_gains"]["controller.Kd"]
    assert all(10.0 <= v <= 1e4 for v in kp) and all(1.0 <= v <= 1e3 for v in kd)
    assert kp != res["initial_gains"]["controller.Kp"]
    sim = config.load(tmp_path / "tuned.toml")
    assert sim.config["controller"]["kind"] == "pd_gravity"
    assert sim.config["controller"]["Kp"] == pytest.approx(kp)


def test_a_run_that_only_gets_worse_returns_the_starting_values():
    """Selection by validation includes the start: with an absurd learning rate (each Adam step
    multiplies the gains by e^±20) no validated point beats the initial gains, and the result is
    them, step 0 — never a point worse than where the user started."""
    p = problem("gradient", 4, "tune.lr=20.0", "tune.lr_end=20.0", 'tune.schedule="constant"', "tune.val_every=1")
    res = tuning.tune(p, progress=False)
    val = np.asarray(res.history.rows["val_loss"], float)
    assert res.selected_step == 0 and res.gains == res.initial_gains
    start = float(jitted_loss(p, "val")(p.initial_theta(), p.settings.eps_end, as_scales(p, res.scales))[0])
    assert np.all(~np.isfinite(val) | (val >= start))
