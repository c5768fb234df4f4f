"""The small shared additions the tuner relies on: the observer's output timing
(``observer.aligned``), the homogeneous smoothing of the Levant observer, and ``config.to_toml``
(segment checkpointing of the rollout scan: tests/test_remat_config.py)."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from diffctrl import config, core
from diffctrl.observers import levant

SHORT = ["run.horizon=0.5", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1", "plant.q0=[1.95, 2.05]"]


def _traj(*overrides):
    sim = config.load(None, SHORT + list(overrides))
    return jax.jit(lambda p: core.rollout(sim.loop, p, trajectory=True).trajectory)(sim.params)


def test_unaligned_observer_reports_the_next_step_aligned_the_current_one():
    """Default: q̂ is the Euler prediction for t_{k+1}, i.e. q(t_k) + q̇ dt; aligned: q(t_k)."""
    dt = 2e-4
    for aligned in (False, True):
        tr = _traj(f"observer.aligned={str(aligned).lower()}", f"run.dt={dt}")
        late = slice(len(tr.t) // 2, None)  # the observer has converged
        lead = np.asarray(tr.q_hat - tr.q)[late]
        step = np.abs(np.asarray(tr.qd)[late] * dt).mean()
        expected = 0.0 if aligned else np.asarray(tr.qd)[late] * dt
        assert np.abs(lead - expected).mean() < 0.02 * step


def test_smoothed_stages_are_linear_with_gain_l_over_tau_near_zero():
    """Homogeneous widths ε_i = L τ^(3−i): each stage's slope at 0 is l_i/τ (units 1/s)."""
    L, tau = 100.0, 0.01
    l1, l2, l3 = 10.0, 15.0, 15.0
    slope = lambda f: float(jax.grad(f)(0.0))
    s0 = slope(lambda x: l1 * L ** (1 / 3) * levant.spow(x, 2 / 3, L * tau ** 3, True))
    s1 = slope(lambda x: l2 * L ** 0.5 * levant.spow(x, 0.5, L * tau ** 2, True))
    s2 = slope(lambda x: l3 * L * levant.sgn(x, L * tau, True))
    assert (s0, s1, s2) == pytest.approx((l1 / tau, l2 / tau, l3 / tau), rel=1e-5)


def test_smoothed_observer_tends_to_the_exact_one_as_tau_shrinks():
    fine = ["observer.aligned=true", "observer.discretization='explicit'", "run.dt=1e-4", "run.save_every=10"]  # 1e-4·15/τ <= 0.3: stable
    exact = _traj(*fine)
    errs = [float(np.abs(np.asarray(_traj(*fine, "observer.smooth=true", f"observer.eps={tau}").q - exact.q)).max())
            for tau in (0.05, 0.02, 0.005)]
    assert errs[0] > errs[1] > errs[2]


def test_to_toml_round_trips_a_validated_config(tmp_path):
    cfg = config.load(None, ["controller.k1=[123.456789012345, 7.5e-05]", "observer.aligned=true"]).config
    path = tmp_path / "c.toml"
    path.write_text(config.to_toml(cfg, header="a header\nover two lines"))
    again = config.load(path).config
    assert again == cfg
    assert path.read_text().startswith("# a header\n# over two lines\n")
