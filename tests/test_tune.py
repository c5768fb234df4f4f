"""The gradient tuner (diffctrl.tune, diffctrl tune): gradients, masking, resume, outputs.

Everything here runs in float64 (the tuner's own setting) through a module fixture that turns
x64 on and restores the previous value.  Rollouts are tiny: 0.3 s at dt = 1e-3, starting
near the reference (q0 close to x_d(0) = [2, 2] rad) so the torque does not saturate and every
gain has an effect from the first step.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

from diffctrl import config, errors
from diffctrl import tune as tuning
from diffctrl.tune.optim import backtrack_on_failure

ROOT = Path(__file__).resolve().parents[1]
TUNE_TOML = config.packaged_config("tune_two_link.toml")

# a 0.3 s loop for the evaluation and the tuning rollouts (shared with test_tune_targets)
TINY_RUN = [
    "run.horizon=0.3", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1",
    "plant.q0=[1.95, 2.05]",
    "tune.run.horizon=0.3", "tune.run.dt=1e-3", "tune.run.steady_start=0.1", 'tune.run.dtype="float64"',
    # one descent of tune.steps x tune.batch rollouts (the packaged config runs CMA-ES)
    'tune.method="gradient"', "tune.budget=0",
]
TINY = TINY_RUN + [
    "tune.batch=2", "tune.val_batch=2", "tune.val_every=2", "tune.eval_batch=2",
    "tune.eps_start=0.05", "tune.eps_end=0.05",
    # the 8 gains of the paper, k_a included (the packaged config tunes L instead of k_a)
    'tune.fields=["observer.l1", "observer.l2", "observer.l3", "observer.ndo_c1", "observer.ndo_c2", '
    '"controller.k_a", "controller.k1", "controller.K"]',
    'tune.vary={"plant.err_m1" = {dist = "uniform", low = -0.1, high = 0.1}, '
    '"disturbance.phase" = {dist = "uniform", low = 0.0, high = 6.0}}',
]


pytestmark = pytest.mark.usefixtures("x64_module")


def make(*overrides) -> tuning.Problem:
    raw = config.load_raw(TUNE_TOML, TINY + list(overrides))
    return tuning.make_problem(config.validate(raw, extra_sections=("tune",)))



def ones(p):
    return {k: jnp.ones((), p.dtype) for k in p.weights}


def jitted_loss(problem: tuning.Problem, which: str = "train"):
    """``batch_loss(theta, eps, scales)`` -> (loss, (ok, metrics)) of ``problem`` through the
    tuner's own forward program (:func:`diffctrl.tune.forward_batch`, one row): compiled once per
    problem and set shape for every call of a test, and the very program the loss scales' pass of
    a one-candidate method (gradient) runs."""
    def f(theta, eps, scales):
        loss, _, ok, m = tuning.forward_batch(problem, ravel_pytree(theta)[0][None], eps, scales, which)
        return loss[0], (ok[0], {k: v[0] for k, v in m.items()})

    return f


def as_scales(problem: tuning.Problem, scales: dict) -> dict:
    return {k: jnp.asarray(v, problem.dtype) for k, v in scales.items()}


@pytest.fixture(scope="module")
def problem():
    return make()


@pytest.fixture(scope="module")
def reverse_grad(problem):
    th, sc = problem.initial_theta(), ones(problem)
    return jax.jit(lambda t: tuning.value_and_grad(problem, t, 0.05, sc, "reverse")[:2])(th)


def test_gradient_matches_central_differences(problem, reverse_grad):
    """d loss / d theta_i by reverse mode vs central differences, for every tuned entry."""
    th, sc = problem.initial_theta(), ones(problem)
    loss0, grad = reverse_grad
    assert np.isfinite(float(loss0))
    flat0 = np.concatenate([np.ravel(th[p]) for p in problem.shapes])
    sizes = [int(np.size(th[p])) for p in problem.shapes]

    def unflat(v):
        out, i = {}, 0
        for p, n in zip(problem.shapes, sizes):
            out[p] = v[i:i + n].reshape(np.shape(th[p]))
            i += n
        return out

    h = 1e-5
    pert = np.concatenate([flat0 + h * np.eye(flat0.size), flat0 - h * np.eye(flat0.size)])
    f = jax.jit(jax.vmap(lambda v: tuning.batch_loss(problem, unflat(v), 0.05, sc)[0]))
    vals = np.asarray(f(jnp.asarray(pert)))
    fd = (vals[:flat0.size] - vals[flat0.size:]) / (2 * h)
    ad = np.concatenate([np.ravel(grad[p]) for p in problem.shapes])
    scale = np.abs(ad).max()
    assert scale > 0
    np.testing.assert_allclose(ad, fd, rtol=1e-4, atol=1e-6 * scale)


def test_forward_and_reverse_mode_agree(problem, reverse_grad):
    th, sc = problem.initial_theta(), ones(problem)
    loss_f, grad_f = jax.jit(lambda t: tuning.value_and_grad(problem, t, 0.05, sc, "forward")[:2])(th)
    loss_r, grad_r = reverse_grad
    assert float(loss_f) == pytest.approx(float(loss_r), rel=1e-12)
    for p in problem.shapes:
        np.testing.assert_allclose(grad_f[p], grad_r[p], rtol=1e-8, atol=1e-12)


def test_joint_normalization_weighs_each_joint_by_its_own_start_error(problem):
    """tune.normalize = "joint": the tracking term is the joints' mean of rmse_j / rmse_j(start),
    rmse_j the joint's own steady-window error (whose squares average to the pooled mse_steady),
    rmse_j(start) its training-batch mean at the starting values; the pooled form differs."""
    pj = make('tune.normalize="joint"', "tune.weights={rmse_steady = 1.0}")
    sj = as_scales(pj, tuning.initial_scales(pj))
    th0 = pj.initial_theta()
    th = dict(th0, **{"controller.k1": th0["controller.k1"] + 0.3, "controller.K": th0["controller.K"] - 0.2})
    eps = pj.settings.eps_start
    f_j = jitted_loss(pj)
    loss, (ok, m) = f_j(th, eps, sj)
    _, (_, m0) = f_j(th0, eps, sj)
    _, (_, mb) = jitted_loss(problem)(th, eps, ones(problem))
    assert np.all(np.asarray(ok))
    rmse, rmse0 = np.asarray(m["rmse_steady"]), np.asarray(m0["rmse_steady"])
    assert rmse.shape == (pj.settings.batch, 2)
    np.testing.assert_allclose((rmse ** 2).mean(axis=1), np.asarray(mb["mse_steady"]), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(sj["rmse_steady"]), rmse0.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(float(loss), (rmse / rmse0.mean(axis=0)).mean(), rtol=1e-10)
    pooled = np.sqrt((rmse ** 2).mean(axis=1)).mean() / np.sqrt((rmse0 ** 2).mean(axis=1)).mean()
    assert abs(float(loss) / pooled - 1.0) > 1e-3  # the joints' start errors differ: the two forms do too


def test_feasible_k_a_and_positive_gains_for_any_theta(problem):
    """k_a >= max|x_d| + margin (> max|x_d|) and every gain > 0, however extreme theta is."""
    xd_max = np.asarray(problem.k_lo["controller.k_a"]) - problem.settings.k_a_margin
    rng = np.random.default_rng(0)
    for scale in (1.0, 30.0, 300.0):
        th = {p: jnp.asarray(rng.normal(0, scale, s)) for p, s in problem.shapes.items()}
        g = problem.gains(th)
        assert np.all(np.asarray(g["controller.k_a"]) > xd_max)
        if scale < 100:  # exp underflows only far beyond any optimiser step
            assert all(np.all(np.asarray(v) > 0) for v in g.values())
    # the inverse maps the config's gains back to themselves
    g0 = problem.gains(problem.initial_theta())
    for p in problem.shapes:
        np.testing.assert_allclose(g0[p], config.get_field(problem.cfg, p), rtol=1e-12)
    # the tuned config of the extreme corner still validates (k_a feasible over the eval horizon)
    th = {p: jnp.full(s, -50.0) for p, s in problem.shapes.items()}
    cfg = tuning.tuned_config(problem, tuning.gains_report(problem, th))
    config.validate(cfg)


def test_softplus_transform_round_trips():
    p = make("tune.transform=\"softplus\"", "tune.per_joint=false")
    g0 = p.gains(p.initial_theta())
    assert all(s == () for s in p.shapes.values())
    for k in p.shapes:
        np.testing.assert_allclose(np.broadcast_to(g0[k], (2,)), config.get_field(p.cfg, k), rtol=1e-10)


@pytest.fixture(scope="module")
def short():
    return make("tune.steps=4", "tune.lr=0.1", "tune.lr_end=0.01", "tune.checkpoint_every=2",
                'tune.fields=["observer.ndo_c1", "observer.ndo_c2", "controller.k1", "controller.K"]')


@pytest.fixture(scope="module")
def short_run(short, tmp_path_factory):
    """The uninterrupted run of ``short``, checkpointing to its folder: the tiny-run test reads
    its result and the resume test compares a killed and resumed run with it (one run for both:
    each tune() call traces its loops anew)."""
    out = tmp_path_factory.mktemp("short_run")
    return tuning.tune(short, out=out, progress=False)


def test_tiny_run_lowers_loss_and_validation_is_reported(short, short_run):
    res = short_run
    sc, loss = as_scales(short, res.scales), jitted_loss(short)
    before = float(loss(short.initial_theta(), 0.05, sc)[0])
    after = float(loss(res.theta, 0.05, sc)[0])
    assert after < before
    rows = res.history.rows
    assert rows["step"] == [1.0, 2.0, 3.0, 4.0]
    assert np.isfinite(rows["val_loss"][1]) and np.isfinite(rows["val_loss"][3])
    assert math.isnan(rows["val_loss"][0])
    # each term is normalised by its initial batch mean; starting near the reference nothing
    # saturates, so overload starts at 0 and keeps its unit scale
    assert res.scales["overload"] == 1.0
    expected = sum(w for k, w in short.weights.items() if k != "overload")
    assert rows["loss"][0] == pytest.approx(expected, rel=1e-9)


def kill_and_resume(problem, out, full):
    """Kill a run in ``out`` after step 3 (checkpoints at steps 2 and 4: step 3 is lost and
    redone), resume it, and check its history against the uninterrupted ``full`` result."""

    class Killed(Exception):
        pass

    def kill_at_3(step, row):
        if step == 3:
            raise Killed

    with pytest.raises(Killed):
        tuning.tune(problem, out=out, progress=False, callback=kill_at_3)
    resumed = tuning.tune(problem, out=out, resume=True, progress=False)
    for k in tuning.HISTORY_KEYS:
        if k not in tuning.TIMING_KEYS:
            np.testing.assert_array_equal(resumed.history.rows[k], full.history.rows[k], err_msg=k)
    return resumed


def test_resume_after_a_kill_reproduces_the_uninterrupted_run(short, short_run, tmp_path):
    full = short_run
    resumed = kill_and_resume(short, tmp_path / "b", full)
    for p in short.shapes:
        np.testing.assert_array_equal(resumed.theta[p], full.theta[p])
    assert resumed.history.gains == full.history.gains

    other = make("tune.steps=4", "tune.lr=0.2", "tune.lr_end=0.01", "tune.checkpoint_every=2",
                 'tune.fields=["observer.ndo_c1", "observer.ndo_c2", "controller.k1", "controller.K"]')
    with pytest.raises(errors.CheckpointError, match="different config"):
        tuning.tune(other, out=tmp_path / "b", resume=True, progress=False)

    # a damaged checkpoint is named when the resume starts, before any step is recomputed
    ckpt = tmp_path / "b" / "checkpoint.npz"
    ckpt.write_bytes(ckpt.read_bytes()[:200])
    with pytest.raises(errors.CheckpointError, match=f"{ckpt} is damaged .*--fresh"):
        tuning.tune(short, out=tmp_path / "b", resume=True, progress=False,
                    callback=lambda step, row: pytest.fail("stepped before checking the checkpoint"))


NAN_VARY = 'tune.vary={"disturbance.amplitude" = {dist = "grid", values = [10.0, 1.0e200]}}'


def test_nan_scenario_is_masked_and_all_nan_step_is_skipped():
    p = make(NAN_VARY, "tune.steps=1", 'tune.fields=["controller.k1", "controller.K"]')
    th, sc = p.initial_theta(), ones(p)
    loss, grad, (ok, m) = jax.jit(lambda t: tuning.value_and_grad(p, t, 0.05, sc))(th)
    assert np.asarray(ok).tolist() == [True, False]
    assert int(m["status"][1]) == 1  # non-finite
    assert all(np.all(np.isfinite(g)) for g in grad.values())
    good = make('tune.vary={"disturbance.amplitude" = {dist = "fixed", value = 10.0}}', "tune.batch=1",
                "tune.steps=1", 'tune.fields=["controller.k1", "controller.K"]')
    loss1, grad1, _ = jax.jit(lambda t: tuning.value_and_grad(good, t, 0.05, sc))(th)
    # the ok rollout alone, plus fail_penalty x 1/2 for the failed one
    assert float(loss) == pytest.approx(float(loss1) + 0.5 * p.settings.fail_penalty, rel=1e-12)
    for k in grad:
        np.testing.assert_allclose(grad[k], grad1[k], rtol=1e-12)

    # a batch where every rollout fails: the step is skipped and counted, theta unchanged
    bad = make('tune.vary={"disturbance.amplitude" = {dist = "fixed", value = 1.0e200}}', "tune.batch=1",
               "tune.val_batch=0", "tune.steps=2", 'tune.fields=["controller.k1", "controller.K"]')
    res = tuning.tune(bad, progress=False)
    assert int(res.state.skipped) == 2 and res.skipped == 2
    assert res.history.rows["skipped"] == [1.0, 2.0]
    for k in th:
        np.testing.assert_array_equal(res.theta[k], th[k])


def test_failed_step_after_progress_moves_halfway_back_and_damps():
    """Backtrack and skip never leave theta where the evaluation failed (a repeat of the same
    non-finite evaluation would stall the run) and halve the trust in the next update."""
    bad = make('tune.vary={"disturbance.amplitude" = {dist = "fixed", value = 1.0e200}}', "tune.batch=1",
               "tune.val_batch=0", "tune.steps=2", 'tune.fields=["controller.k1", "controller.K"]')
    opt = tuning.make_optimizer(bad.settings)
    ref = bad.initial_theta()
    state = tuning.init_state(opt, ref)
    state = state._replace(theta=jax.tree.map(lambda x: x + 0.4, ref),
                           opt_state=state.opt_state._replace(n_ok_ref=jnp.asarray(1, jnp.int32)))
    new, info = jax.jit(lambda st: tuning.train_step(bad, opt, ones(bad), st))(state)
    assert int(info.n_ok) == 0 and int(new.skipped) == 0 and int(new.backtracked) == 1  # 0 < 1 ok: back
    for k in ref:
        np.testing.assert_allclose(new.theta[k], ref[k] + 0.2, rtol=1e-12)
    assert float(new.trust) == 0.5
    new2, _ = jax.jit(lambda st: tuning.train_step(bad, opt, ones(bad), st))(
        new._replace(opt_state=new.opt_state._replace(n_ok_ref=jnp.asarray(0, jnp.int32))))
    assert int(new2.skipped) == 1 and float(new2.trust) == 0.25  # nothing ok: skipped, still moves back
    for k in ref:
        np.testing.assert_allclose(new2.theta[k], ref[k] + 0.1, rtol=1e-12)


def test_a_step_that_jumps_the_loss_is_backtracked():
    """Past the start-up cliff the rollouts stay finite and ok but stop tracking: a loss above
    LOSS_JUMP x the last accepted one is backtracked (halfway back, trust halved) although no
    rollout failed; at or below it the step is taken."""
    good = make('tune.vary={"disturbance.amplitude" = {dist = "fixed", value = 10.0}}', "tune.batch=1",
                "tune.val_batch=0", "tune.steps=2", 'tune.fields=["controller.k1", "controller.K"]')
    opt = tuning.make_optimizer(good.settings)
    ref = good.initial_theta()
    step = jax.jit(lambda st: tuning.train_step(good, opt, ones(good), st))
    start = tuning.init_state(opt, ref)
    start = start._replace(theta=jax.tree.map(lambda x: x + 0.4, ref),
                           opt_state=start.opt_state._replace(n_ok_ref=jnp.asarray(1, jnp.int32)))
    loss = float(step(start)[1].loss)
    assert np.isfinite(loss) and loss > 0
    for loss_ref, backtracked in ((loss / tuning.LOSS_JUMP * 0.99, True), (loss / tuning.LOSS_JUMP * 1.01, False)):
        st = start._replace(opt_state=start.opt_state._replace(loss_ref=jnp.asarray(loss_ref, start.trust.dtype)))
        new, info = step(st)
        assert int(info.n_ok) == 1 and int(new.skipped) == 0
        assert int(new.backtracked) == int(backtracked)
        if backtracked:
            for k in ref:
                np.testing.assert_allclose(new.theta[k], ref[k] + 0.2, rtol=1e-6)
            assert float(new.trust) == 0.5 and float(new.opt_state.loss_ref) == pytest.approx(loss_ref)
        else:
            assert float(new.trust) == 1.0 and float(new.opt_state.loss_ref) == pytest.approx(loss)


def test_a_retreat_within_an_ulp_of_the_reference_lands_on_it():
    """Halfway between two neighbouring floats rounds to one of them: a rejected θ one ulp from
    the last accepted point must move onto that point, not stay where the step was rejected
    (the default tune once sat at one θ for 78 steps, every step rejected)."""
    opt = backtrack_on_failure(optax.sgd(1.0))
    up = lambda x: jnp.nextafter(x, jnp.asarray(10.0, jnp.float32))
    # odd last bits: the midpoint of ref and its upper neighbour ties to the (even) neighbour
    ref = {"a": up(jnp.asarray([1.0, 2.0, -3.0], jnp.float32))}
    theta = {"a": up(ref["a"])}
    state = opt.init(ref)._replace(n_ok_ref=jnp.asarray(1, jnp.int32), loss_ref=jnp.asarray(1.0, jnp.float32))
    grads = {"a": jnp.ones(3, jnp.float32)}
    for loss, n_ok in ((3.0, 1), (1.0, 0)):  # a loss jump, then a lost rollout: both backtrack
        u, new = opt.update(grads, state, theta, loss=jnp.asarray(loss, jnp.float32), n_ok=jnp.asarray(n_ok))
        assert int(new.backtracked) == 1
        np.testing.assert_array_equal(optax.apply_updates(theta, u)["a"], ref["a"])
    # farther away the retreat is still halfway
    far = {"a": ref["a"] + 0.5}
    u, _ = opt.update(grads, state, far, loss=jnp.asarray(3.0, jnp.float32), n_ok=jnp.asarray(1))
    np.testing.assert_allclose(optax.apply_updates(far, u)["a"], ref["a"] + 0.25, rtol=1e-6)


@pytest.mark.parametrize("override, message", [
    ('tune.fields=["observer.nope"]', "tune.fields: 'observer.nope' is not a field of this config"),
    ('tune.fields=["observer.use_ndo"]', "tune.fields: 'observer.use_ndo' is static"),
    ('tune.fields=["observer.eps"]', "tune.fields: 'observer.eps' is reserved"),
    ('tune.gains=["controller.k1"]', "tune.gains was renamed tune.fields"),
    ("tune.weights.torque=1.0", "tune.weights.torque: unknown metric"),
    ("tune.steps=0", "tune.steps must be in (0, 2147483648), got 0"),
    ('tune.optimizer="lbfgs"', "tune.optimizer must be one of"),
    ("tune.eps_end=0.5", "tune.eps_end = 0.5 must be <="),
    ("tune.run.dt=7e-4", "tune.run: run.horizon"),
    ("controller.k_a=2.1", "controller.k_a = [2.1, 2.1] must exceed max |x_d| + tune.k_a_margin"),
    ('tune.vary={"controller.k1" = {dist = "fixed", value = 1.0}}', "tune.fields: controller.k1 is varied"),
])
def test_bad_settings_give_one_line_errors(override, message):
    with pytest.raises(config.ConfigError) as exc:
        make(override)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_python_run_writes_the_jobs_files_through_one_run_folder(tmp_path):
    """tune.run, the library call behind `diffctrl tune`: a Python user gets the same files, the
    figures callback draws into the folder with both evaluations, the default record carries the
    settings as its tune table, and a second run into the same folder is refused."""
    p = make("tune.steps=2", 'tune.fields=["controller.k1", "controller.K"]')
    seen = {}
    done = tuning.run(p, tmp_path, progress=False,
                      figures=lambda out, pr, res, before, after: seen.update(out=out, before=before, after=after))
    assert done.refused is None and Path(done.out).resolve() == tmp_path.resolve() == Path(seen["out"]).resolve()
    for name in ("tuned.toml", "history.json", "result.json", "checkpoint.npz"):
        assert (tmp_path / name).stat().st_size > 0, name
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["config"]["tune"]["steps"] == 2 and result["rollouts"] == done.result.rollouts
    assert result["after"] == json.loads(json.dumps(done.report["after"], default=float))
    assert seen["after"]["trajectory"].q.shape[-1] == 2
    sim = config.load(tmp_path / "tuned.toml")
    assert sim.config["controller"]["k1"] == pytest.approx(result["tuned_gains"]["controller.k1"])
    with pytest.raises(errors.RunFolderError, match="already holds this tune run"):
        tuning.run(p, tmp_path, progress=False)


def test_cli_tune_writes_loadable_outputs_and_reports_errors(tmp_path, capsys):
    from diffctrl import cli

    args = ["tune", "--config", str(TUNE_TOML), "--out", str(tmp_path), "--no-progress"]
    sets = [a for s in TINY + ["tune.steps=2", 'tune.fields=["controller.k1", "controller.K"]']
            for a in ("--set", s)]
    assert cli.main(args + sets) == 0
    out = capsys.readouterr().out  # the held-out failure rates with their exact interval
    assert "held-out failures (any status but ok), initial / tuned gains: " in out and " at 95 %" in out
    for name in ("tuned.toml", "history.json", "result.json", "loss.png", "tracking.png", "checkpoint.npz"):
        assert (tmp_path / name).stat().st_size > 0, name
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["seed"] == 0 and result["versions"]["jax"] and result["config"]["tune"]["steps"] == 2
    # what `diffctrl simulate --config tuned.toml` does: config.load of the file
    sim = config.load(tmp_path / "tuned.toml")
    assert sim.config["controller"]["k1"] == pytest.approx(result["tuned_gains"]["controller.k1"])
    assert sim.config["observer"]["smooth"] is False  # evaluated with the exact observer
    from diffctrl import runner
    m = runner.run(sim).metrics
    np.testing.assert_allclose(m["mae_steady_deg"], result["after"]["nominal"]["mae_steady_deg"], rtol=1e-3)  # float32: batched vs single evaluation order

    capsys.readouterr()
    assert cli.main(args + sets) == 2  # a checkpoint is there and --resume was not given
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "--resume" in err and "\n" not in err
    assert cli.main(args + sets + ["--set", "tune.lr=0.07", "--resume"]) == 2
    assert "different config" in capsys.readouterr().err
    assert cli.main(args + sets + ["--set", "tune.lr=0.07"]) == 2  # another run on the same --out
    err = capsys.readouterr().err
    assert "holds a run of a different config (tune.lr: 0.15 there, 0.07 here)" in err and "--fresh" in err
    assert json.loads((tmp_path / "result.json").read_text()) == result  # the first run's results kept
    assert result["command"].startswith("diffctrl tune --config") and "tune.steps=2" in result["command"]
