"""Loop-level reliability (issue 14): empty steady window, tracking-lost status, seed range,
memory estimate."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config, core, memory, metrics
from tests.conftest import SHORT, short_sim


def _metrics(sim, loop=None):
    loop = loop or sim.loop
    return jax.jit(lambda p: core.rollout(loop, p).metrics)(sim.params)


# -- empty steady window ---------------------------------------------------------------------

def test_empty_steady_window_is_refused_at_validation():
    with pytest.raises(config.ConfigError) as exc:
        config.load(None, ["run.horizon=2", "run.dt=1e-2", "run.steady_start=1.995"])
    msg = str(exc.value)
    assert "\n" not in msg and "run.steady_start = 1.995" in msg
    assert "run.horizon = 2.0" in msg and "run.dt = 0.01" in msg
    config.load(None, ["run.horizon=2", "run.dt=1e-2", "run.steady_start=1.99", "run.save_every=1"])  # last step


def test_empty_steady_window_gives_nan_and_a_failure_status_not_zero():
    sim = short_sim()
    cfg = sim.loop.config
    loop = sim.loop._replace(config=dataclasses.replace(cfg, steady_start=cfg.n_steps * cfg.dt + 1.0))
    m = _metrics(sim, loop)
    assert int(m["status"]) == metrics.STATUS_NO_WINDOW
    assert metrics.STATUS_NAMES[int(m["status"])] == "empty steady window"
    for key in ("mae_steady_deg", "rmse_steady_deg", "max_err_steady_deg", "mse_steady"):
        assert np.all(np.isnan(np.asarray(m[key]))), key
    assert np.all(np.isfinite(np.asarray(m["mae_deg"])))  # the whole-run metrics stand


# -- tracking lost -----------------------------------------------------------------------------

SPIN = ["run.horizon=4", "run.dt=1e-3", "run.steady_start=2", "run.save_every=1", "actuator.tau_max=3"]


def test_a_spinning_arm_is_tracking_lost_not_ok():
    """tau_max = 3 N·m cannot hold the arm: joint 2 spins (|q2| reaches ~24 rad, |e2| ~1400° in
    the window, inside the loose k_a = 100 rad barrier, all finite).  It used to be status ok."""
    m = _metrics(config.load(None, SPIN))
    assert np.all(np.asarray(m["max_abs_q"]) < 100.0)  # no breach, no non-finite
    assert np.max(np.asarray(m["max_abs_q"])) > 2 * np.pi  # really spinning
    assert int(m["status"]) == metrics.STATUS_TRACKING_LOST
    assert metrics.STATUS_NAMES[metrics.STATUS_TRACKING_LOST] == "tracking lost"
    # the threshold is the config's: raised above the error, the same rollout does not track
    # (its mean error is 72 / 421 deg), and with that threshold raised too it is ok
    m2 = _metrics(config.load(None, SPIN + ["task.track_fail_deg=1e5"]))
    assert int(m2["status"]) == metrics.STATUS_NOT_TRACKING
    m3 = _metrics(config.load(None, SPIN + ["task.track_fail_deg=1e5", "task.track_tol_deg=1e4"]))
    assert int(m3["status"]) == metrics.STATUS_OK


def test_the_paper_case_tracks_and_a_window_inside_the_transient_does_not():
    """Issue 25, defect 7: status "not tracking" when a joint's steady mean |e| exceeds
    task.track_tol_deg (1 deg): the paper case is 200x below it; the short test runs' window
    t in [0.1, 0.5] s lies inside the start-up transient (28 / 6 deg) and says so."""
    m = _metrics(config.load(None, ["run.dt=1e-3", "run.save_every=1"]))  # full 20 s paper case
    assert int(m["status"]) == metrics.STATUS_OK
    assert np.max(np.asarray(m["mae_steady_deg"])) < metrics.TRACK_TOL_DEG / 100
    m = _metrics(short_sim())
    assert np.max(np.asarray(m["max_err_steady_deg"])) < metrics.TRACK_FAIL_DEG
    assert np.max(np.asarray(m["mae_steady_deg"])) > metrics.TRACK_TOL_DEG
    assert int(m["status"]) == metrics.STATUS_NOT_TRACKING
    assert metrics.STATUS_NAMES[metrics.STATUS_NOT_TRACKING] == "not tracking" and metrics.N_STATUS == 6
    loose = _metrics(short_sim("task.track_tol_deg=360"))  # a smoke test's threshold
    assert int(loose["status"]) == metrics.STATUS_OK
    np.testing.assert_array_equal(loose["mae_steady_deg"], m["mae_steady_deg"])  # only the status moves


def test_a_fallen_arm_does_not_track_and_sample_every_beyond_the_run_is_refused():
    """The issue's cases: an actuator that gives nothing (tau_max = 1e-30) and an observer that
    never converges (lipschitz = 1e-9) are failures, never ok."""
    for o in (["actuator.tau_max=1e-30"], ["observer.lipschitz=1e-9"]):
        m = _metrics(config.load(None, SHORT + o))
        assert int(m["status"]) != metrics.STATUS_OK, o
    with pytest.raises(config.ConfigError, match=r"run.sample_every = 1000 exceeds the run's 500 control steps"):
        config.load(None, SHORT + ["run.sample_every=1000"])


def test_tracking_lost_in_a_batch_counts_as_failure():
    spin = config.load(None, SPIN)
    build = config.param_builder(spin.config, ["actuator.tau_max"])
    ps = jax.vmap(build)({"actuator.tau_max": jnp.array([3.0, 50.0])})
    m = jax.jit(jax.vmap(lambda p: core.rollout(spin.loop, p).metrics))(ps)
    st = np.asarray(m["status"])
    assert st.tolist() == [metrics.STATUS_TRACKING_LOST, metrics.STATUS_OK]
    counts = metrics.status_counts(st)
    assert counts["tracking lost"] == 1 and counts["ok"] == 1 and sum(counts.values()) == 2
    assert list(counts) == [metrics.STATUS_NAMES[s] for s in range(metrics.N_STATUS)]


# -- seeds -------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [2 ** 32, 2 ** 32 + 5, 2 ** 63, 2 ** 70])
def test_seeds_outside_the_documented_range_are_refused(seed):
    with pytest.raises(config.ConfigError, match=r"run.seed must be in \[0, 4294967296\)"):
        config.load(None, SHORT + [f"run.seed={seed}"])


def test_largest_seed_is_accepted_and_distinct_from_seed_zero():
    a = config.load(None, SHORT + ["run.seed=4294967295", "noise.enabled=true", "noise.position_std=1e-3"])
    b = config.load(None, SHORT + ["run.seed=0", "noise.enabled=true", "noise.position_std=1e-3"])
    run = lambda s: jax.jit(lambda p, k: core.rollout(s.loop, p, k).metrics)(s.params, jax.random.PRNGKey(s.seed))
    assert float(run(a)["mae_deg"][0]) != float(run(b)["mae_deg"][0])


# -- memory estimate -------------------------------------------------------------------------

def test_memory_estimate_matches_the_recorded_trajectory():
    sim = short_sim("run.save_every=5")
    traj = jax.eval_shape(lambda p: core.rollout(sim.loop, p, trajectory=True).trajectory, sim.params)
    actual = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(traj))
    assert memory.estimate_rollout_bytes(sim.loop.config, jnp.float32) == actual
    assert memory.estimate_rollout_bytes(sim.loop.config, jnp.float32, batch=8) == 8 * actual
    assert memory.estimate_rollout_bytes(sim.loop.config, jnp.float32, trajectory=False) == 0


def test_a_huge_trajectory_is_refused_before_allocating():
    """run.horizon = 1e5 s at dt = 1e-4 with save_every = 100: 1e7 samples of 25 floats = 1 GB
    per copy; refused against 1 GB available with one line naming the fields."""
    sim = config.load(None, ["run.horizon=1e5", "run.dt=1e-4", "run.save_every=100"])
    with pytest.raises(memory.ResourceError) as exc:
        memory.check_rollout_memory(sim.loop.config, "float32", available=10 ** 9)
    msg = str(exc.value)
    every = sim.config["run"]["save_every"]
    assert "\n" not in msg and "run.horizon = 100000 s" in msg and f"run.save_every = {every} " in msg
    assert "2.00 GB" in msg and "1.00 GB is available" in msg
    assert memory.check_rollout_memory(sim.loop.config, "float32", trajectory=False, available=10 ** 9) == 0
    small = short_sim()
    assert memory.check_rollout_memory(small.loop.config, "float32", available=10 ** 9) < 10 ** 6
    assert memory.available_memory_bytes() is None or memory.available_memory_bytes() > 0


# -- failure rates -------------------------------------------------------------------------------

def test_failure_rate_is_the_exact_clopper_pearson_interval():
    """Known values (0 of 1024: <= 0.36 %; 5 of 20: [0.0866, 0.4910]) and the defining property:
    for any true rate p the interval covers p with probability >= 95 % (exact binomial sum)."""
    from scipy.stats import binom

    r = metrics.failure_rate(0, 1024)
    assert r["rate"] == 0.0 and r["low"] == 0.0 and abs(r["high"] - 0.0036) < 5e-5
    assert abs(r["high"] - (1 - 0.025 ** (1 / 1024))) < 1e-12  # closed form at count 0
    assert metrics.rate_text(r) == "0 of 1024: rate <= 0.36 % at 95 %"
    r = metrics.failure_rate(5, 20)
    assert r["rate"] == 0.25 and round(r["low"], 4) == 0.0866 and round(r["high"], 4) == 0.4910
    r = metrics.failure_rate(20, 20)
    assert r["high"] == 1.0 and abs(r["low"] - 0.025 ** (1 / 20)) < 1e-12
    n = 20
    bounds = [metrics.failure_rate(k, n) for k in range(n + 1)]
    for p in (0.01, 0.1, 0.25, 0.5, 0.9):
        cover = sum(binom.pmf(k, n, p) for k, b in enumerate(bounds) if b["low"] <= p <= b["high"])
        assert cover >= 0.95, (p, cover)
    with pytest.raises(ValueError):
        metrics.failure_rate(3, 2)
