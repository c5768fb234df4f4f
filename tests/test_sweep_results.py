"""Sweep results for analysis: influence statistics from scipy.stats (the same numbers as the
hand-written ranks they replace) and diffctrl.sweep.load_results (labelled arrays, joints as a
dimension)."""
import json

import numpy as np
import pytest

from diffctrl import sweep as sweeps
from diffctrl.sweep import summary as summary_lib


def _old_ranks(x):
    order = np.argsort(x, kind="stable")
    _, first, counts = np.unique(x[order], return_index=True, return_counts=True)
    r = np.empty(len(x))
    r[order] = np.repeat(first + (counts - 1) / 2.0, counts)
    return r


def _old_influence(x, y, bins=10):
    """The hand-written statistics diffctrl had before scipy.stats (the reference)."""
    ok = ~np.isnan(x) & ~np.isnan(y)
    if ok.sum() < 3:
        return {"spearman": None, "eta2": None}
    rx, ry = _old_ranks(x[ok]), _old_ranks(y[ok])
    if rx.std() == 0 or ry.std() == 0:
        return {"spearman": None, "eta2": None}
    dy = ry - ry.mean()
    rho = np.mean((rx - rx.mean()) * dy) / (rx.std() * ry.std())
    b = np.minimum((rx * bins / len(rx)).astype(int), bins - 1)
    counts = np.bincount(b, minlength=bins)
    means = np.bincount(b, weights=dy, minlength=bins) / np.maximum(counts, 1)
    return {"spearman": float(rho), "eta2": float(np.sum(counts * means ** 2) / np.sum(dy ** 2))}


@pytest.mark.parametrize("case", ["smooth", "ties", "inf_and_nan", "tiny", "constant", "non_monotone"])
def test_influence_equals_the_old_numbers(case):
    rng = np.random.default_rng(3)
    n = {"tiny": 4}.get(case, 500)
    x = rng.uniform(-1, 1, n)
    y = x + 0.3 * rng.normal(size=n)
    if case == "ties":
        x, y = np.round(x, 1), np.round(y, 1)
    if case == "inf_and_nan":
        y[::17], x[::23] = np.inf, np.nan
    if case == "constant":
        x[:] = 0.5
    if case == "non_monotone":
        y = x ** 2 + 0.05 * rng.normal(size=n)
    new, old = summary_lib.influence(x, y), _old_influence(x, y)
    for k in ("spearman", "eta2"):
        if old[k] is None:
            assert new[k] is None
        else:
            assert new[k] == pytest.approx(old[k], rel=1e-12, abs=1e-12), (k, new[k], old[k])
    if case == "non_monotone":  # eta2 sees the parabola, Spearman does not
        assert new["eta2"] > 0.8 and abs(new["spearman"]) < 0.2


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep_results")
    sw = sweeps.load("sweep_two_link.toml", [
        "sweep.n=6", "sweep.batch=6", "sweep.worst=1", "sweep.trajectories=0", 'sweep.metrics=["mae_steady_deg", "effort"]',
        "run.horizon=0.2", "run.dt=2e-3", "run.steady_start=0.1", "run.save_every=1", "observer.discretization='implicit'",
        "task.track_tol_deg=360.0"])  # a smoke case: its 0.1 s window holds the start-up
    res = sweeps.sweep(sw, out, progress=False)
    return out, res


def test_load_results_labels_joints_and_agrees_with_the_files(finished):
    out, res = finished
    data = sweeps.load(out)  # a folder: its results (sweeps.load_results(out) is the same)
    assert isinstance(data, sweeps.SweepData) and list(data.joints) == [1, 2]
    np.testing.assert_array_equal(data.index, np.arange(6))
    assert data.metrics["mae_steady_deg"].shape == (6, 2) and data.metrics["effort"].shape == (6,)
    np.testing.assert_array_equal(data.metric("mae_steady_deg", joint=2), res.rollouts["metric/mae_steady_deg"][:, 1])
    np.testing.assert_array_equal(data.param("plant.q0", joint=1), res.rollouts["param/plant.q0"][:, 0])
    summary = json.loads((out / "summary.json").read_text())
    # the summary's "name[j]" column is the joint axis' label j
    assert summary["metrics"]["mae_steady_deg[2]"]["max"] == float(data.metric("mae_steady_deg", 2).max())
    assert set(data.status) == {"ok"} and data.summary["n"] == 6
    from diffctrl.errors import UserError

    with pytest.raises(UserError, match=r"joint must be 1..2 \(joints are counted from 1\), got 0"):
        data.metric("mae_steady_deg", joint=0)
    with pytest.raises(UserError, match="no metric 'mae' in this sweep"):
        data.metric("mae")
    with pytest.raises(UserError, match="not a finished sweep"):
        sweeps.load_results(out / "nowhere")


def test_load_results_converters(finished):
    data = sweeps.load_results(finished[0])
    try:
        import pandas  # noqa: F401
    except ModuleNotFoundError:
        from diffctrl.errors import UserError

        with pytest.raises(UserError, match="needs pandas: pip install pandas"):
            data.to_pandas()
    else:
        frame = data.to_pandas()
        np.testing.assert_array_equal(frame[("metric", "mae_steady_deg", 1)].to_numpy(), data.metric("mae_steady_deg", 1))
    try:
        import xarray  # noqa: F401
    except ModuleNotFoundError:
        pass
    else:
        ds = data.to_xarray()
        assert ds["metric/mae_steady_deg"].dims == ("rollout", "joint")
