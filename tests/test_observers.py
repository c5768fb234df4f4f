"""Convergence of the state observer (Eq. (11)/(52)) and the NDO (Eq. (14)-(19)/(53))."""
import jax
import jax.numpy as jnp
import numpy as np

from diffctrl.observers import levant, ndo


def run_levant(dt, T=4.0, L=30.0, smooth=False, a_fn=None):
    """Differentiate y = sin(2t) + 0.5 cos(3t) (|y'''| <= 8 + 13.5 < L)."""
    cfg = levant.LevantConfig(dt=dt, sample_every=1, smooth=smooth)
    p = levant.LevantParams(*(jnp.array([v], jnp.float64) for v in (2.0, 1.5, 1.1, L)), eps=jnp.asarray(1e-4))
    y = lambda t: jnp.sin(2 * t) + 0.5 * jnp.cos(3 * t)
    yd = lambda t: 2 * jnp.cos(2 * t) - 1.5 * jnp.sin(3 * t)
    ydd = lambda t: -4 * jnp.sin(2 * t) - 4.5 * jnp.cos(3 * t)
    a_fn = a_fn or (lambda t: jnp.zeros(()))

    def body(s, k):
        t = k * dt
        s, (q, qd, qdd) = levant.step(cfg, p, s, jnp.array([y(t)]), jnp.array([a_fn(t)]), 1.0)
        t1 = t + dt
        return s, (q[0] - y(t1), qd[0] - yd(t1), qdd[0] - ydd(t1))

    n = int(round(T / dt))
    s0 = levant.init(p, jnp.array([y(0.0)]))
    _, errs = jax.lax.scan(body, s0, jnp.arange(n))
    tail = slice(n // 2, None)  # after the finite-time transient
    return [float(jnp.max(jnp.abs(e[tail]))) for e in errs]


def test_levant_converges_and_error_shrinks_with_dt(x64):
    e_coarse = run_levant(1e-3)
    e_fine = run_levant(1e-4)
    assert e_fine[1] < 1e-5 and e_fine[2] < 0.05, e_fine  # velocity / acceleration estimates
    # Levant's accuracy orders: position ~ L h^3, velocity ~ L h^2, acceleration ~ L h
    slopes = [np.log10(c / f) for c, f in zip(e_coarse, e_fine)]
    assert slopes[0] > 2.7 and slopes[1] > 1.8 and slopes[2] > 0.8, slopes


def test_levant_smooth_variant_also_converges(x64):
    e = run_levant(1e-4, smooth=True)
    assert e[1] < 5e-3, e


def test_levant_model_input_cuts_the_needed_gain(x64):
    """With the known part of q̈ fed in (hybrid form), a gain L far below |y'''| suffices."""
    ydd = lambda t: -4 * jnp.sin(2 * t) - 4.5 * jnp.cos(3 * t)
    plain = run_levant(1e-4, L=5.0)  # L below max |y'''| = 21.5: the plain form fails
    hybrid = run_levant(1e-4, L=5.0, a_fn=ydd)
    assert plain[1] > 0.1 and hybrid[1] < 1e-5, (plain, hybrid)


def test_ndo_tracks_a_known_disturbance(x64):
    """ẋ2 = f + d(t) with d a sinusoid: the NDO (poles at −20) tracks it with the error of
    s²/(s + 20)² (= (ω/20)² at low frequency)."""
    dt, T, w = 1e-4, 10.0, 1.5
    p = ndo.NDOParams(c1=jnp.array([40.0]), c2=jnp.array([400.0]))
    f = lambda t: jnp.array([2.0 * jnp.cos(t)])
    d = lambda t: jnp.array([5.0 * jnp.sin(w * t)])

    def body(c, k):
        x2, s = c
        t = k * dt
        x2_new = x2 + dt * (f(t) + d(t))
        s = ndo.step(dt, p, s, x2, f(t))
        return (x2_new, s), (ndo.estimate(p, s, x2_new) - d(t + dt))[0]

    x0 = jnp.array([0.0])
    _, err = jax.lax.scan(body, (x0, ndo.init(p, x0)), jnp.arange(int(T / dt)))
    steady = np.abs(np.asarray(err[len(err) // 3:]))  # > 1.5 periods after the transient
    predicted = 5.0 * w**2 / abs(complex(400.0 - w**2, 40.0 * w))  # |s²/(s+20)²| at s = jω
    assert steady.max() < 1.1 * predicted
    assert steady.max() > 0.9 * predicted  # ... and exactly the lag the theory says


def test_levant_multirate_correction_is_the_differentiator_at_the_sampling_period(x64):
    """At a fresh sample with sample_every = S, the correction of (52) is the one of the
    differentiator stepped at H = S h: from z1 = z2 = a = 0 one multi-rate step equals one step
    of length H in every state (issue 27: the weight also entered the recursion, v0 = S c0 + z1,
    and the velocity correction came out √S too large).  Between samples no correction acts."""
    p = levant.LevantParams(*(jnp.array([v, v], jnp.float64) for v in (2.0, 1.5, 1.1, 4.0)), eps=jnp.asarray(1e-2))
    s = levant.LevantState(z0=jnp.array([1e-3, -2e-4]), z1=jnp.zeros(2), z2=jnp.zeros(2))
    y, a = jnp.zeros(2), jnp.zeros(2)
    for smooth in (False, True):
        multi = levant.step(levant.LevantConfig(dt=0.01, sample_every=5, smooth=smooth), p, s, y, a, 1.0)[0]
        single = levant.step(levant.LevantConfig(dt=0.05, sample_every=1, smooth=smooth), p, s, y, a, 1.0)[0]
        for name in ("z0", "z1", "z2"):
            np.testing.assert_allclose(getattr(multi, name), getattr(single, name), rtol=1e-12, err_msg=name)
        held = levant.step(levant.LevantConfig(dt=0.01, sample_every=5, smooth=smooth), p, s, y, a, 0.0)[0]
        np.testing.assert_array_equal(held.z0, s.z0)  # z1 = 0: only the prediction, which is 0 here
        np.testing.assert_array_equal(held.z1, s.z1)
        np.testing.assert_array_equal(held.z2, s.z2)
