"""diffctrl.optim: the tuner's safeguards as optax pieces, and the overflow they guard against."""
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import diffctrl
from diffctrl import optim
from diffctrl.tune import optim as tune_optim


def test_adam_takes_a_zero_step_on_a_gradient_whose_square_overflows():
    """The failure mode (float32): g = 6e25 squares to inf, Adam's update is exactly 0 and
    optax's norm-clip scales it to 0; the overflow-safe clip keeps the direction."""
    params = {"Kp": jnp.array([1.0, 2.0], jnp.float32)}
    g = {"Kp": jnp.array([6e25, -3e25], jnp.float32)}
    assert bool(optim.overflows(g)) and not bool(optim.overflows({"Kp": jnp.array([1e19], jnp.float32)}))
    adam = optax.adam(0.1)
    u, _ = adam.update(g, adam.init(params), params)
    assert np.all(np.asarray(u["Kp"]) == 0.0)
    safe = optax.chain(optim.clip_by_global_norm(1.0), optax.adam(0.1))
    u, _ = safe.update(g, safe.init(params), params)
    np.testing.assert_allclose(np.asarray(u["Kp"]), [-0.1, 0.1], rtol=1e-5)  # Adam's first step: lr * sign
    clipped, _ = optim.clip_by_global_norm(1.0).update(g, optax.EmptyState())
    np.testing.assert_allclose(np.asarray(clipped["Kp"]), np.array([2.0, -1.0]) / np.sqrt(5.0), rtol=1e-6)
    assert float(optim.global_norm(g)) == pytest.approx(np.hypot(6e25, 3e25), rel=1e-6)


def test_per_rollout_equals_a_loop_over_the_kept_rollouts():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 3)).astype(np.float32)
    b = rng.normal(size=(5,)).astype(np.float32)
    a[1, 0] = np.nan  # a failed rollout's gradient
    a[3] *= 1e24  # one near divergence: clipped, not dominating
    ok = np.array([True, True, True, True, False])  # rollout 4 failed by status
    tr = optim.per_rollout(max_norm=2.0)
    out, _ = tr.update({"a": jnp.asarray(a), "b": jnp.asarray(b)}, tr.init(None), ok=jnp.asarray(ok))
    kept = [i for i in range(5) if ok[i] and np.all(np.isfinite(a[i]))]
    assert kept == [0, 2, 3]
    ref_a, ref_b = np.zeros(3), 0.0
    for i in kept:
        n = np.sqrt(np.sum(a[i].astype(np.float64) ** 2) + float(b[i]) ** 2)
        s = min(1.0, 2.0 / n)
        ref_a, ref_b = ref_a + s * a[i] / len(kept), ref_b + s * b[i] / len(kept)
    np.testing.assert_allclose(np.asarray(out["a"]), ref_a, rtol=1e-5)
    np.testing.assert_allclose(float(out["b"]), ref_b, rtol=1e-5)
    # jit and no ok: only the non-finite rollout is dropped
    out2, _ = jax.jit(lambda g: tr.update(g, tr.init(None)))({"a": jnp.asarray(a), "b": jnp.asarray(b)})
    assert np.all(np.isfinite(np.asarray(out2["a"])))


def test_overflow_guard_counts_and_warns_from_inside_jit():
    guard = optim.overflow_guard()
    state = guard.init({"x": jnp.zeros(2)})
    step = jax.jit(guard.update)
    _, state = step({"x": jnp.array([1.0, 2.0])}, state)
    with pytest.warns(RuntimeWarning, match="squares to inf in float32"):
        u, state = step({"x": jnp.array([1e20, 2.0])}, state)
        jax.effects_barrier()
    assert int(state.count) == 1 and u["x"][0] == jnp.float32(1e20)  # passed through unchanged


def test_backtrack_is_the_tuners_and_chains_after_per_rollout():
    assert optim.backtrack_on_failure is tune_optim.backtrack_on_failure
    opt = optim.backtrack_on_failure(optax.chain(optim.clip_by_global_norm(1.0), optax.sgd(0.5)))
    theta = {"k": jnp.array([1.0])}
    st = opt.init(theta)
    u, st = opt.update({"k": jnp.array([4.0])}, st, theta, loss=jnp.array(1.0), n_ok=jnp.array(2))
    np.testing.assert_allclose(np.asarray(u["k"]), [-0.5])  # clipped to norm 1, lr 0.5: accepted
    theta2 = optax.apply_updates(theta, u)
    u, st = opt.update({"k": jnp.array([1.0])}, st, theta2, loss=jnp.array(1.0), n_ok=jnp.array(1))
    np.testing.assert_allclose(np.asarray(u["k"]), [0.25])  # fewer ok rollouts: halfway back to 1.0
    assert int(st.backtracked) == 1


def test_check_grad_hints_at_a_gradient_that_overflows():
    x = {"k": jnp.array([1.0, 2.0], jnp.float32)}
    rep = diffctrl.check_grad(lambda p: 3e19 * jnp.sum(p["k"]), x, eps=1e-2, rtol=1e-2)
    assert rep.passed and list(rep.overflow) == [True, True] and rep.dtype == "float32"
    assert "its square overflows float32" in str(rep)
    small = diffctrl.check_grad(lambda p: jnp.sum(p["k"] ** 2), x, eps=1e-2, rtol=1e-2)
    assert small.hint() is None and "overflows" not in str(small)
