"""Every figure renders from a small synthetic trajectory into a PNG that decodes and is not
blank (no rollout: the figures take arrays; fast).  Set DIFFCTRL_FIGURES=DIR to keep them."""
import os
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from diffctrl import core, metrics
from diffctrl.plots import compare as compare_plots
from diffctrl.plots import jaka as jaka_plots
from diffctrl.plots import paper
from diffctrl.plots import sweep as sweep_plots
from diffctrl.plots import tune as tune_plots

T, N = 400, 2


def trajectory(scale: float = 1.0) -> core.StepRecord:
    """A plausible closed loop: a decaying start-up error on a sinusoid, a 1000 N·m start spike."""
    t = np.linspace(0.0, 4.0, T)
    xd = np.stack([np.sin(t), 2 * np.cos(0.5 * t)], 1)
    decay = np.exp(-5 * t)[:, None]
    q = xd - 2.0 * decay + 1e-4 * scale * np.sin(40 * t)[:, None]
    tau = np.stack([20 * np.sin(t), 10 * np.cos(t)], 1) + 1000.0 * np.exp(-50 * t)[:, None]
    f = dict(t=t, q=q, qd=np.gradient(q, t, axis=0), qdd=np.gradient(np.gradient(q, t, axis=0), t, axis=0),
             xd=xd, xd_dot=np.gradient(xd, t, axis=0), q_hat=q + 1e-5, d_true=10 * np.sin(t)[:, None] * np.ones(N),
             tau_cmd=tau, tau_applied=np.clip(tau, -50, 50))
    f["qd_hat"] = f["qd"] + 1e-3 * decay + 1e-6
    f["qdd_hat"] = f["qdd"] + 1e-1 * decay + 1e-4
    f["d_hat"] = f["d_true"] + decay + 1e-3
    return core.StepRecord(**f)


def assert_png(path: Path):
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300, (path, img.shape)
    rgb = img[..., :3]
    # not blank: many distinct colours, and a fair share of non-white pixels (curves, text, axes)
    assert rgb.std() > 0.05, path
    assert np.mean(rgb.min(axis=-1) < 0.9) > 0.01, path
    assert len(np.unique((rgb.reshape(-1, 3) * 255).astype(np.uint8), axis=0)) > 20, path


@pytest.fixture
def figures(monkeypatch):
    """The matplotlib Figure objects the plots save, by file name (saved as usual)."""
    from diffctrl import io

    seen = {}

    def keep(fig, path, **kw):
        seen[Path(path).name] = fig
        return io.save_figure(fig, path, **kw)

    for module in (paper, compare_plots, sweep_plots, tune_plots, jaka_plots):
        if hasattr(module, "save_figure"):
            monkeypatch.setattr(module, "save_figure", keep)
    return seen


def legend_texts(fig) -> list[str]:
    """Every legend entry of the figure (figure legends and axes legends)."""
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    return [t.get_text() for lg in legends for t in lg.get_texts()]


@pytest.fixture
def out(tmp_path):
    keep = os.environ.get("DIFFCTRL_FIGURES")
    d = Path(keep) if keep else tmp_path
    d.mkdir(parents=True, exist_ok=True)
    return d


def test_paper_figures(out):
    mass = lambda q: np.broadcast_to(np.array([[0.66, 0.2], [0.2, 0.08]]), (len(q), N, N))
    names = paper.paper_figures(trajectory(), out, tau_max=[50.0, 50.0], steady_start=1.0, mass_matrix=mass)
    assert len(names) == 5
    for name in names:
        assert_png(out / name)


def test_paper_figures_labels_units_and_ranges(out, figures):
    """Angles in degrees from Figure 5 on (as 6-8), units on every y axis, the legends' entries,
    and Figure 2's acceleration axis set by the steady signal, not the start-up spike."""
    tr = trajectory()
    paper.paper_figures(tr, out, tau_max=[50.0, 50.0], steady_start=1.0,
                        mass_matrix=lambda q: np.broadcast_to(np.eye(N), (len(q), N, N)))
    f2, f5, f6 = figures["figure2_state_estimation.png"], figures["figure5_tracking.png"], \
        figures["figure6_tracking_error.png"]
    assert [ax.get_ylabel() for ax in f5.axes] == ["q1 (deg)", "q2 (deg)"]
    np.testing.assert_allclose(f5.axes[0].lines[0].get_ydata(), np.degrees(tr.xd[:, 0]))
    assert legend_texts(f5) == ["desired x_d", "actual q"]
    assert all(ax.get_ylabel().endswith("(deg)") for ax in f6.axes)
    for fig in figures.values():
        assert all(ax.get_ylabel() and ax.get_ylabel().endswith(")") for ax in fig.axes), fig.texts
    acc = [ax for ax in f2.axes if ax.get_ylabel() == "q̈1 (rad/s²)"][0]
    lo, hi = acc.get_ylim()
    late = tr.t >= 1.0
    steady = np.concatenate([tr.qdd[late, 0], tr.qdd_hat[late, 0]])
    assert lo <= steady.min() and hi >= steady.max()  # the steady signal fits
    assert hi - lo < 0.5 * (np.abs(tr.qdd_hat[:, 0]).max())  # the start-up spike does not set the scale
    assert acc.get_title().startswith("axis clipped: start-up peak")
    assert legend_texts(f2) == ["true", "estimate", "steady window t ≥ 1 s"]


def test_nominal_mass_matrix_of_the_paper_case_is_m0():
    import diffctrl
    from diffctrl.plants import two_link

    sim = diffctrl.load_config()
    q = np.array([[0.3, -1.2], [2.0, 0.5]], np.float32)
    got = np.asarray(paper.nominal_mass_matrix(sim)(q))
    want = np.stack([np.asarray(two_link.mass_matrix(two_link.default_params(), qq)) for qq in q])
    np.testing.assert_allclose(got, want, rtol=1e-5)  # δ = 0.2 is the true plant's, not M0's


def test_compare_figures(out):
    trajs = {name: {k: np.asarray(v) for k, v in trajectory(s)._asdict().items()}
             for name, s in (("proposed", 1.0), ("proposed_ndo60", 1.1), ("pd", 30.0))}
    labels = {"proposed": "Proposed", "proposed_ndo60": "NDO pole -60", "pd": "PD"}
    compare_plots.figure7(trajs, labels, 1.0, out / "fig7.png")
    compare_plots.figure8(trajs, labels, 1.0, out / "fig8.png")
    assert_png(out / "fig7.png")
    assert_png(out / "fig8.png")


def test_tune_figures(out):
    rows = {"step": list(range(20)), "loss": list(np.geomspace(1, 0.1, 20)),
            "val_loss": [np.nan if k % 5 else 1 - k / 30 for k in range(20)],
            "eps": list(np.geomspace(1e-2, 1e-3, 20)), "lr": [0.05] * 20}
    tune_plots.loss_curves(out / "loss.png", rows)
    tune_plots.tracking(out / "tracking.png", trajectory(), trajectory(0.3), 1.0, tau_max=50.0)
    assert_png(out / "loss.png")
    assert_png(out / "tracking.png")


def test_tune_tracking_figure_has_a_column_per_joint(out):
    """A six-joint arm (the JAKA tune job) gets six columns, each joint its own limit line."""
    six = lambda s: trajectory(s)._replace(**{k: np.tile(v, (1, 3)) for k, v in trajectory(s)._asdict().items()
                                             if np.ndim(v) == 2})
    tune_plots.tracking(out / "tracking6.png", six(1.0), six(0.3), 1.0, tau_max=[150.0] * 3 + [28.0] * 3)
    tune_plots.tracking(out / "tracking2.png", trajectory(), trajectory(0.3), 1.0)
    assert_png(out / "tracking6.png")
    assert mpimg.imread(out / "tracking6.png").shape[1] > 2.5 * mpimg.imread(out / "tracking2.png").shape[1]


def test_sweep_figures(out):
    rng = np.random.default_rng(0)
    n = 200
    m1 = rng.uniform(1.5, 2.5, n)
    mae = np.abs(rng.normal(0.005, 0.001, (n, N))) * m1[:, None]
    rollouts = {"metric/mae_steady_deg": mae, "metric/mse_steady": (mae ** 2).mean(1) * 1e-4,
                "metric/status": np.zeros(n, np.int32)}
    by_param = {"plant.m1": {"eta2": 0.8, "spearman": 0.9}}
    tr = trajectory()
    traj = {"index": [3, 7], "traj/t": np.stack([tr.t] * 2), "traj/q": np.stack([tr.q, tr.q * 1.01]),
            "traj/xd": np.stack([tr.xd] * 2)}
    sweep_plots.all_figures(out, rollouts, {"plant.m1": m1}, mae.max(1), by_param, traj, "mae_steady_deg")
    for name in ("metrics_hist.png", "metrics_cdf.png", "influence.png", "worst_cases.png"):
        assert_png(out / name)


def test_sweep_figures_labels_colours_and_axes(out, figures):
    """A scalar metric is not drawn in joint 1's colour under the per-joint legend; the influence
    panels carry the fields' labels with units, a log axis for a log-uniform draw, and a title."""
    rng = np.random.default_rng(1)
    n = 100
    lip = np.exp(rng.uniform(np.log(30.0), np.log(300.0), n))
    mae = np.abs(rng.normal(0.005, 0.001, (n, N))) * (lip[:, None] / 100)
    rollouts = {"metric/mae_steady_deg": mae, "metric/effort": mae.sum(1), "metric/status": np.zeros(n, np.int32)}
    sweep_plots.all_figures(out, rollouts, {"observer.lipschitz": lip}, mae.max(1),
                            {"observer.lipschitz": {"eta2": 0.9, "spearman": 1.0}}, {}, "mae_steady_deg",
                            param_labels={"observer.lipschitz": "observer.lipschitz (1/s)"},
                            log_params={"observer.lipschitz"})
    hist = figures["metrics_hist.png"]
    assert legend_texts(hist) == ["joint 1", "joint 2"]
    joint_ax, scalar_ax = hist.axes[:2]
    assert joint_ax.get_title() == "mae_steady_deg (deg)" and scalar_ax.get_title().startswith("effort (")
    import matplotlib.colors as mcolors

    joint1 = mcolors.to_rgb(joint_ax.patches[0].get_edgecolor())
    assert all(mcolors.to_rgb(p.get_edgecolor()) != joint1 for p in scalar_ax.patches)
    infl = figures["influence.png"]
    ax = infl.axes[0]
    assert ax.get_xlabel() == "observer.lipschitz (1/s)" and ax.get_xscale() == "log"
    assert ax.get_ylabel() == "max_j mae_steady_deg (deg)" and infl.get_suptitle().startswith("The worst joint's")


def test_tune_loss_plots_eps_only_when_the_observer_uses_it(out, figures):
    rows = {"step": list(range(5)), "loss": [1.0, 0.8, 0.7, 0.6, 0.5], "val_loss": [1.0] + [np.nan] * 4,
            "eps": [1e-2] * 5, "lr": [0.1] * 5}
    tune_plots.loss_curves(out / "loss.png", rows, smoothing=False)
    assert "observer eps (s)" not in legend_texts(figures["loss.png"])
    tune_plots.loss_curves(out / "loss_smooth.png", rows, smoothing=True)
    assert "observer eps (s)" in legend_texts(figures["loss_smooth.png"])


def test_figure_9_shows_the_claim_band_the_window_and_the_bound(out, figures):
    t = np.linspace(0.0, 10.0, 500)
    xd = np.deg2rad(7.0) * np.sin(np.outer(t, np.ones(6)))
    q = xd + np.deg2rad(0.005) * np.cos(3 * t)[:, None] + np.deg2rad(2.0) * np.exp(-10 * t)[:, None]
    jaka_plots.figure_9(core.StepRecord(**{**{f: None for f in core.StepRecord._fields}, "t": t, "q": q, "xd": xd}),
                        out / "fig9.png", k_a=0.2, steady_start=5.0)
    fig = figures["fig9.png"]
    assert legend_texts(fig) == ["reference x_d", "actual q", "barrier bound ±k_a", "±0.01° (the paper's claim)",
                                 "error q − x_d", "steady window t ≥ 5 s"]
    err_ax = [a for a in fig.axes if a.get_ylabel() == "error q1 (deg)"][0]
    lo, hi = err_ax.get_ylim()
    assert -0.02 < lo < -0.01 and 0.01 < hi < 0.02  # scaled to the steady error and the band, not the start-up
    assert "start-up peak" in err_ax.get_title(loc="right")
    track = [a for a in fig.axes if a.get_ylabel() == "q1 (deg)"][0]
    assert sorted(round(l.get_ydata()[0], 3) for l in track.lines[2:]) == [-11.459, 11.459]  # ±0.2 rad


def test_every_metric_key_has_a_unit():
    table = (Path(__file__).resolve().parents[1] / "docs" / "metrics.md").read_text()
    keys = {line.split("|")[1].strip().strip("`"): line.split("|")[2].strip()
            for line in table.splitlines() if line.startswith("| `")}
    assert keys and set(keys) == set(metrics.UNITS)
    for key, unit in keys.items():
        assert unit and unit == metrics.UNITS[key], (key, unit)
