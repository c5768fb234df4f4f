"""The NumPy closed loop used as the benchmarks' baseline is the same loop as the JAX one."""
import numpy as np

from diffctrl import numpy_loop, runner
from tests.conftest import short_sim


def test_numpy_loop_matches_jax_loop(x64):
    base = ["run.horizon=0.5", "run.dt=1e-4", "run.steady_start=0.1", "run.save_every=1"]
    sim = short_sim("run.dtype='float64'", "observer.discretization='explicit'", base=base)  # numpy_loop is explicit
    traj = runner.run(sim, trajectory=True).trajectory
    qs, mae = numpy_loop.run(numpy_loop.Paper(sim.config), B=2)
    # 1e-6 rad: a warm-start bracket test can flip on a 1e-16 difference (one step, ~1e-2 N·m)
    np.testing.assert_allclose(qs[:, 0], np.asarray(traj.q), atol=1e-6)
    np.testing.assert_allclose(qs[:, 1], qs[:, 0])
    m = runner.run(sim).metrics
    np.testing.assert_allclose(mae[0], m["mae_steady_deg"], rtol=1e-4)
