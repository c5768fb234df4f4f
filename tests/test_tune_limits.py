"""``[tune.limits]``: the hinge penalty "metric <= ratio x its value at the starting values".

Its mathematics (zero at or below the limit, the relative excess above it, summed over joints),
the references (batch max / each rollout's own), the gradient of the hinge through the rollouts
against central differences, the config errors, and a resumed run with the array references in
its checkpoint.  Float64 (module fixture); tiny rollouts (0.3 s at dt = 1e-3) as in test_tune.py.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config
from diffctrl import tune as tuning
from diffctrl.config import ConfigError
from diffctrl.tune import loss as loss_lib

from test_tune import TINY_RUN, kill_and_resume
from test_tune_targets import TINY_VARY

TUNE_TOML = config.packaged_config("tune_two_link.toml")
GAINS = 'tune.fields=["observer.ndo_c2", "controller.k1", "controller.K"]'
TINY = TINY_RUN + ["tune.batch=3", "tune.val_batch=2", "tune.val_every=1", "tune.eval_batch=2", TINY_VARY]

pytestmark = pytest.mark.usefixtures("x64_module")


def make(*overrides) -> tuning.Problem:
    raw = config.load_raw(TUNE_TOML, TINY + [GAINS] + list(overrides))
    return tuning.make_problem(config.validate(raw, extra_sections=("tune",)))


class Free:
    """The problem without limits (the same scales, no hinge), its initial scales, and its batch
    loss at eps 0.05 compiled once for the module's tests (made anew in each test, it was traced
    and compiled anew in each): ``loss(theta, scales, which)`` with the scales of the weighted
    terms only (a limited problem's scales hold its limit references as well)."""

    def __init__(self):
        self.problem = make()
        self.scales = tuning.initial_scales(self.problem)
        self._loss = jax.jit(lambda th, sc, which: tuning.batch_loss(self.problem, th, 0.05, sc, which),
                             static_argnums=2)

    def loss(self, theta, scales, which="train"):
        return self._loss(theta, {k: jnp.asarray(scales[k], self.problem.dtype) for k in self.problem.weights}, which)


@pytest.fixture(scope="module")
def free(x64_module):
    return Free()


def test_hinge_is_zero_at_or_below_the_limit_and_the_relative_excess_above():
    ref = jnp.asarray([10.0, 20.0])
    h = lambda v, r=1.0: float(loss_lib.limit_hinge(jnp.asarray(v), ref, r))
    assert h([10.0, 20.0]) == 0.0 and h([3.0, 19.999]) == 0.0  # at and below: no penalty
    assert h([11.0, 20.0]) == pytest.approx(0.1, rel=1e-12)  # joint 1 10 % above
    assert h([11.0, 25.0]) == pytest.approx(0.1 + 0.25, rel=1e-12)  # summed over joints
    assert h([11.0, 20.0], 1.1) == pytest.approx(0.0, abs=1e-15)  # the ratio scales the limit
    assert h([11.0, 20.0], 0.5) == pytest.approx(11.0 / 5.0 - 1.0 + 1.0, rel=1e-12)
    # a reference that is not finite and > 0 sets no limit
    bad = jnp.asarray([jnp.inf, 0.0])
    assert float(loss_lib.limit_hinge(jnp.asarray([1e9, 1e9]), bad, 1.0)) == 0.0
    # the derivative: 1 / (ratio ref) above the limit, 0 below
    g = jax.grad(lambda v: loss_lib.limit_hinge(v, ref, 2.0))(jnp.asarray([30.0, 30.0]))
    np.testing.assert_allclose(np.asarray(g), [1 / 20.0, 0.0], rtol=1e-12)


def test_references_batch_max_or_each_rollout_own():
    v = np.asarray([[1.0, 5.0], [3.0, 2.0], [9.0, 9.0]])
    ok = np.asarray([True, True, False])
    np.testing.assert_array_equal(loss_lib.limit_references(v, ok, "batch"), [[3.0, 5.0]] * 3)
    np.testing.assert_array_equal(loss_lib.limit_references(v, ok, "rollout"), [[1.0, 5.0], [3.0, 2.0], [3.0, 5.0]])
    assert np.all(np.isinf(loss_lib.limit_references(v, ok & False, "batch")))  # no ok rollout: no limit
    np.testing.assert_array_equal(loss_lib.limit_references(np.asarray([2.0, 1.0]), ok[:2], "batch"), [[2.0], [2.0]])


@pytest.mark.parametrize("how", ["batch", "rollout"])
def test_the_start_is_within_its_limits_and_validation_has_its_own_references(how, free):
    p = make("tune.limits={tau_cmd_peak_steady = 1.0}", f'tune.limit_ref="{how}"', "tune.limit_penalty=1000.0")
    sc = tuning.initial_scales(p)
    assert {k: sc[k] for k in free.problem.weights} == pytest.approx(free.scales)  # the same problem without limits
    for which in ("train", "val"):
        ref = sc[loss_lib.limit_key("tau_cmd_peak_steady", which)]
        assert ref.shape == (p.sets[which][1].shape[0], 2) and np.all(ref > 0)
        th = p.initial_theta()
        a = float(tuning.batch_loss(p, th, 0.05, sc, which)[0])
        b = float(free.loss(th, sc, which)[0])
        assert a == pytest.approx(b, rel=1e-9)  # at their limit: hinge 0 (to rounding x the penalty)
    if how == "batch":
        assert np.ptp(ref, axis=0).max() == 0.0


def test_slow_time_limit_is_free_at_the_start_and_fences_a_slower_loop(free):
    """``slow_time_steady`` = 1 / (−λ), λ the steady window's finite-time Lyapunov exponent: a
    positive time constant at the stable start (NaN, never read, when nothing names it); the
    limit's hinge is zero at the start and positive for a loop made slower (K × 0.5)."""
    lim = make("tune.limits={slow_time_steady = 1.0}", "tune.limit_penalty=10.0")
    sc = tuning.initial_scales(lim)
    th = lim.initial_theta()
    lim_loss = jax.jit(lambda t: tuning.batch_loss(lim, t, 0.05, sc, "train"))  # one compile for both points
    loss_l, (ok, m) = lim_loss(th)
    loss_f, (_, m_free) = free.loss(th, sc)
    t = np.asarray(m["slow_time_steady"])
    assert np.all(np.asarray(ok)) and np.all((t > 0) & (t < 1.0 / loss_lib.SLOW_RATE_FLOOR)), t
    assert np.all(np.isnan(np.asarray(m_free["slow_time_steady"])))
    assert float(loss_l) == pytest.approx(float(loss_f), rel=1e-9)
    g = lim.gains(th)
    slow = lim.theta(dict(g, **{"controller.K": np.asarray(g["controller.K"]) * 0.5}))
    loss_ls, (ok_s, ms) = lim_loss(slow)
    loss_fs = free.loss(slow, sc)[0]
    assert np.all(np.asarray(ok_s))  # still tracking: the hinge, not the failure penalty, separates them
    assert np.all(np.asarray(ms["slow_time_steady"]) > t.max())  # weaker feedback, slower decay
    assert float(loss_ls) > float(loss_fs) + 1e-3  # the hinge


def test_hinge_gradient_through_the_rollouts_matches_central_differences(free):
    """With the limit at half the start's peak the hinge is active in every rollout: the tuner's
    loss and forward-mode gradient against central differences of the forward batch loss."""
    p = make("tune.limits={tau_cmd_peak_steady = 0.5}", 'tune.limit_ref="rollout"', "tune.limit_penalty=3.0")
    sc = tuning.initial_scales(p)
    th = p.initial_theta()
    loss, grad, (ok, m) = jax.jit(lambda t: tuning.value_and_grad(p, t, 0.05, sc, "forward"))(th)
    assert bool(np.all(ok))
    loss_free = float(free.loss(th, sc)[0])
    # every rollout at twice its limit on both joints: the hinge is 1 per joint, 2 per rollout
    assert float(loss) == pytest.approx(loss_free + 3.0 * 2.0, rel=1e-9)
    _, g_free, _ = jax.jit(lambda t: tuning.value_and_grad(free.problem, t, 0.05, sc, "forward"))(th)
    assert any(abs(float(grad[k]) - float(g_free[k])) > 1e-3 * abs(float(g_free[k])) for k in p.shapes)
    f = jax.jit(lambda t: tuning.batch_loss(p, t, 0.05, sc)[0])
    assert float(f(th)) == pytest.approx(float(loss), rel=1e-12)
    h = 1e-6
    for k in p.shapes:
        fd = (float(f({**th, k: th[k] + h})) - float(f({**th, k: th[k] - h}))) / (2 * h)
        assert float(grad[k]) == pytest.approx(fd, rel=1e-4, abs=1e-8 * abs(float(loss))), k


@pytest.mark.parametrize("sets, match", [
    (["tune.limits={bogus = 1.0}"], r"tune\.limits\.bogus: unknown metric"),
    (["tune.limits={tau_cmd_peak_steady = 0.0}"], r"tune\.limits\.tau_cmd_peak_steady must be a ratio > 0.*got 0\.0"),
    (["tune.limits={tau_cmd_peak_steady = -1.0}"], r"tune\.limits\.tau_cmd_peak_steady must be a ratio > 0.*-1\.0"),
    (['tune.limits={tau_cmd_peak_steady = "x"}'], r"tune\.limits\.tau_cmd_peak_steady must be a ratio > 0.*'x'"),
    (["tune.limits=3.0"], r"tune\.limits must be a table of metric = ratio, got 3\.0"),
    (["tune.limit_penalty=-1.0"], r"tune\.limit_penalty"),
    (['tune.limit_ref="max"'], r"tune\.limit_ref"),
])
def test_config_errors_are_one_line_and_name_the_field(sets, match):
    raw = config.load_raw(TUNE_TOML, sets)
    with pytest.raises(ConfigError, match=match) as err:
        tuning.parse_settings(config.validate(raw, extra_sections=("tune",))["tune"])
    assert "\n" not in str(err.value)


def test_resume_restores_the_array_references(tmp_path):
    p = make("tune.limits={tau_cmd_peak_steady = 0.9}", "tune.steps=5", "tune.val_every=2", "tune.checkpoint_every=2",
             "tune.lr=0.3", "tune.lr_end=0.1")
    full = tuning.tune(p, out=tmp_path / "a", progress=False)
    ref = full.scales[loss_lib.limit_key("tau_cmd_peak_steady", "train")]
    resumed = kill_and_resume(p, tmp_path / "b", full)
    np.testing.assert_array_equal(resumed.scales[loss_lib.limit_key("tau_cmd_peak_steady", "train")], ref)
    assert resumed.history.gains == full.history.gains
