"""Remat (core.rollout's jax.checkpoint of the step, whole or in segments) as a config field:
run.checkpoint / run.checkpoint_segment reach core.LoopConfig and leave the rollout and its
gradient unchanged (remat recomputes, it does not approximate)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffctrl
from diffctrl import config

from conftest import SHORT, short_sim

SHORT_Q0 = SHORT + ["plant.q0=[1.95, 2.05]"]  # near the reference: every gain acts from the start


def _has_fields() -> bool:
    try:
        config.load(None, ["run.checkpoint=true"])
        return True
    except config.ConfigError:
        return False


pytestmark = pytest.mark.skipif(not _has_fields(), reason="run.checkpoint / run.checkpoint_segment are not in "
                                "the config schema yet (port them: see the pkg branch's report)")


def test_fields_reach_the_loop_config():
    sim = short_sim("run.checkpoint=true", "run.checkpoint_segment=25")
    assert sim.loop.config.checkpoint is True and sim.loop.config.checkpoint_segment == 25
    default = short_sim()
    assert default.loop.config.checkpoint is False and default.loop.config.checkpoint_segment == 0


def test_remat_leaves_the_rollout_and_its_gradient_unchanged(x64):
    """run.checkpoint / run.checkpoint_segment, set in the config, reach the loop and recompute
    rather than approximate: the same loss and gradient without remat, with the step body
    rematerialised, in segments of 23 steps (23 does not divide the 500 steps: a remainder scan)
    and in one segment of all 500, on the tuner's smoothed observer in float64.  (This test and
    tests/test_tune_support.py's segment test were one property twice, seven reverse-mode
    compiles; now four.)"""
    base = SHORT_Q0 + ['run.dtype="float64"', "observer.smooth=true", "observer.eps=0.05"]
    v = {"controller.k1": jnp.asarray([100.0, 100.0]), "observer.ndo_c1": jnp.asarray([40.0, 40.0])}
    out = []
    for ckpt, seg in ((False, 0), (True, 0), (True, 23), (True, 500)):
        sim = config.load(None, base + [f"run.checkpoint={str(ckpt).lower()}", f"run.checkpoint_segment={seg}"])
        assert (sim.loop.config.checkpoint, sim.loop.config.checkpoint_segment) == (ckpt, seg)
        build = diffctrl.param_builder(sim.config, ["controller.k1", "observer.ndo_c1"])
        loss = lambda g, loop=sim.loop: diffctrl.rollout(loop, build(g), jax.random.PRNGKey(0)).metrics["mse_steady"]
        out.append(jax.jit(jax.value_and_grad(loss))(v))
    g0 = np.concatenate([np.asarray(out[0][1][k]) for k in v])
    assert np.all(np.isfinite(g0)) and np.all(g0 != 0)
    for val, grad in out[1:]:
        assert float(val) == pytest.approx(float(out[0][0]), rel=1e-12)
        for k in grad:
            np.testing.assert_allclose(grad[k], out[0][1][k], rtol=1e-9)


@pytest.mark.parametrize("setting, message", [("run.checkpoint=1", "run.checkpoint must be true or false"),
                                              ("run.checkpoint_segment=-1", "run.checkpoint_segment must be >= 0")])
def test_bad_values_are_one_line_errors(setting, message):
    with pytest.raises(config.ConfigError, match=message):
        config.load(None, [setting])
