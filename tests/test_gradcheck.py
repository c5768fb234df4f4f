"""diffctrl.check_grad: AD against central differences on functions with known derivatives, and
on a closed-loop rollout."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffctrl
from diffctrl.gradcheck import GradCheckError

from conftest import short_sim


def f_known(p):
    """f = sin(a0) b² + a1³ b, so ∂f/∂a = [cos(a0) b², 3 a1² b], ∂f/∂b = 2 sin(a0) b + a1³."""
    a, b = p["a"], p["b"]
    return jnp.sin(a[0]) * b ** 2 + a[1] ** 3 * b


def test_passes_on_a_known_function_and_matches_the_analytic_gradient(x64):
    p = {"a": jnp.array([0.3, -1.2]), "b": jnp.array(2.0)}
    for mode in ("rev", "fwd"):
        r = diffctrl.check_grad(f_known, p, order=2, mode=mode)
        assert r.passed
        a0, a1, b = 0.3, -1.2, 2.0
        grad = [np.cos(a0) * b ** 2, 3 * a1 ** 2 * b, 2 * np.sin(a0) * b + a1 ** 3]
        np.testing.assert_allclose(r.ad[r.order == 1], grad, rtol=1e-12)
        np.testing.assert_allclose(r.fd[r.order == 1], grad, rtol=1e-8)
        hess = np.array([[-np.sin(a0) * b ** 2, 0.0, 2 * np.cos(a0) * b],
                         [0.0, 6 * a1 * b, 3 * a1 ** 2],
                         [2 * np.cos(a0) * b, 3 * a1 ** 2, 2 * np.sin(a0)]])
        np.testing.assert_allclose(r.ad[r.order == 2], hess.ravel(), rtol=1e-12, atol=1e-12)
        assert r.names[:3] == ["a[0]", "a[1]", "b"]
        assert r.value == pytest.approx(float(f_known(p)))
        assert "MISMATCH" not in str(r)


def test_float32_defaults_pass_a_smooth_function():
    r = diffctrl.check_grad(lambda x: jnp.sum(jnp.sin(x) * x), jnp.array([0.5, 2.0, -1.0], jnp.float32))
    assert r.passed and r.step[0] == pytest.approx(np.finfo(np.float32).eps ** (1 / 3), rel=1e-3)


@jax.custom_jvp
def square(x):
    return x ** 2


square.defjvp(lambda primals, tangents: (square(primals[0]), 3.0 * primals[0] * tangents[0]))  # wrong: 3x, not 2x


def test_flags_a_wrong_custom_jvp(x64):
    f = lambda x: jnp.sum(square(x))
    with pytest.raises(GradCheckError) as info:
        diffctrl.check_grad(f, jnp.array([1.0, -2.0]))
    r = info.value.report
    assert not r.ok.any()
    np.testing.assert_allclose(r.ad, [3.0, -6.0])
    np.testing.assert_allclose(r.fd, [2.0, -4.0], rtol=1e-8)
    np.testing.assert_allclose(r.rel_err, 1 / 3, rtol=1e-6)
    assert "MISMATCH" in str(info.value)
    flagged = diffctrl.check_grad(f, jnp.array([1.0, -2.0]), raise_on_mismatch=False, vmap=False)
    assert not flagged.passed


def test_flags_a_nan_gradient(x64):
    # the jnp.where trap: the untaken sqrt branch makes the gradient NaN where the value is 0
    f = lambda x: jnp.sum(jnp.where(x > 0, jnp.sqrt(x), 0.0))
    r = diffctrl.check_grad(f, jnp.array([-1.0]), raise_on_mismatch=False)
    assert not np.isfinite(r.ad[0]) and r.fd[0] == 0.0 and not r.passed and r.rel_err[0] == np.inf


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="scalar"):
        diffctrl.check_grad(lambda x: x * 2, jnp.ones(2))
    with pytest.raises(ValueError, match="float"):
        diffctrl.check_grad(lambda x: jnp.sum(x), jnp.ones(2, jnp.int32))
    with pytest.raises(ValueError, match="order"):
        diffctrl.check_grad(lambda x: jnp.sum(x), jnp.ones(2), order=3)


def test_closed_loop_gradient_matches_central_differences(x64):
    """The use it is for: d(steady MSE)/d(gains) of a rollout, float64, smoothed observer."""
    sim = short_sim("run.dtype='float64'", "observer.smooth=true", "observer.eps=0.02")
    build = diffctrl.param_builder(sim.config, ["controller.k1", "observer.l1"])
    loss = lambda g: diffctrl.rollout(sim.loop, build(g)).metrics["mse_steady"]
    r = diffctrl.check_grad(loss, {"controller.k1": jnp.array(100.0), "observer.l1": jnp.array(10.0)},
                            eps=1e-4, rtol=1e-3)
    assert r.passed and np.all(r.ad != 0)
    assert r.names == ["controller.k1", "observer.l1"]
