"""Remat as a config field: run.checkpoint / run.checkpoint_segment reach core.LoopConfig and
leave the gradient unchanged (remat recomputes, it does not approximate: equal up to the round-off of another op order)."""
import jax
import numpy as np
import pytest

import diffctrl
from diffctrl import config

from conftest import short_sim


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


def test_remat_leaves_the_gradient_unchanged(x64):
    grads = []
    for extra in ([], ["run.checkpoint=true"], ["run.checkpoint=true", "run.checkpoint_segment=23"]):  # 23 ∤ 500
        sim = short_sim("run.dtype='float64'", *extra)
        build = diffctrl.param_builder(sim.config, ["controller.k1", "observer.ndo_c1"])
        loss = lambda g: diffctrl.rollout(sim.loop, build(g)).metrics["mse_steady"]
        g = jax.jit(jax.grad(loss))({"controller.k1": 100.0, "observer.ndo_c1": 40.0})
        grads.append(np.array([g["controller.k1"], g["observer.ndo_c1"]]))
    assert np.all(np.isfinite(grads[0])) and np.all(grads[0] != 0)
    np.testing.assert_allclose(grads[1], grads[0], rtol=1e-6)  # round-off of another op order only
    np.testing.assert_allclose(grads[2], grads[0], rtol=1e-6)  # round-off of another op order only


@pytest.mark.parametrize("setting, message", [("run.checkpoint=1", "run.checkpoint must be true or false"),
                                              ("run.checkpoint_segment=-1", "run.checkpoint_segment must be >= 0")])
def test_bad_values_are_one_line_errors(setting, message):
    with pytest.raises(config.ConfigError, match=message):
        config.load(None, [setting])
