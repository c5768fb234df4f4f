"""Every figure renders from a small synthetic trajectory into a PNG that decodes and is not
blank (no rollout: the figures take arrays; fast).  Set DIFFCTRL_FIGURES=DIR to keep them."""
import os
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from diffctrl import core, metrics
from diffctrl.plots import analysis as analysis_plots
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

    for module in (paper, compare_plots, sweep_plots, tune_plots, jaka_plots, analysis_plots):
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
        assert_inside(fig)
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
    for fig in figures.values():
        assert_inside(fig)


def test_sweep_figures_diverged_time_and_tick_labels(out, figures):
    """The divergence time is a panel only when a rollout diverged (NaN means it never did: the
    panel said "no finite value"), and x tick labels do not run into each other, on a log axis
    over one decade (matplotlib's sub-decade labels "2×10^0 3×10^0 ...") or a linear one in 1e5."""
    rng = np.random.default_rng(2)
    n = 64
    omega = np.exp(rng.uniform(np.log(0.5), np.log(5.0), n))
    mae = np.abs(rng.normal(0.005, 0.001, (n, N))) * omega[:, None]
    base = {"metric/mae_steady_deg": mae, "metric/effort": 3e5 * rng.uniform(0.1, 1.0, n),
            "metric/status": np.zeros(n, np.int32)}
    by = {"disturbance.omega": {"eta2": 0.9, "spearman": 1.0}}
    for name, t in (("never", np.full(n, np.nan)), ("some", np.where(np.arange(n) < 3, 1.5, np.nan))):
        d = out / name
        d.mkdir(exist_ok=True)
        sweep_plots.all_figures(d, {**base, "metric/first_nonfinite_t": t}, {"disturbance.omega": omega}, mae.max(1),
                                by, {}, "mae_steady_deg", param_labels={"disturbance.omega": "disturbance.omega (rad/s)"},
                                log_params={"disturbance.omega"})
        titles = [ax.get_title() for ax in figures["metrics_hist.png"].axes]
        assert ("diverged rollouts: first non-finite t (s)" in titles) == (name == "some"), titles
        assert not [x for x in titles if "no finite value" in x], titles
        for fig in figures.values():
            assert_x_ticks_apart(fig)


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
    assert_inside(fig)


def test_every_metric_key_has_a_unit():
    table = (Path(__file__).resolve().parents[1] / "docs" / "metrics.md").read_text()
    keys = {line.split("|")[1].strip().strip("`"): line.split("|")[2].strip()
            for line in table.splitlines() if line.startswith("| `")}
    assert keys and set(keys) == set(metrics.UNITS)
    for key, unit in keys.items():
        assert unit and unit == metrics.UNITS[key], (key, unit)


# ----------------------------------------------------------------------------------------------
# Every figure: its labels (with units), legend entries, and no text outside the canvas.


def assert_inside(fig):
    """Every panel as drawn (its labels, title, tick labels), every legend and the figure's title
    lie on the canvas: nothing clipped."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = fig.canvas if hasattr(fig.canvas, "get_renderer") else FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    W, H = fig.bbox.width, fig.bbox.height
    parts = [(f"axes {ax.get_ylabel()!r}", ax.get_tightbbox(renderer)) for ax in fig.axes if ax.get_visible()]
    parts += [(f"legend {[t.get_text() for t in lg.get_texts()]}", lg.get_window_extent(renderer))
              for lg in list(fig.legends) + [ax.get_legend() for ax in fig.axes] if lg is not None]
    parts += [(t.get_text(), t.get_window_extent(renderer)) for t in [fig._suptitle, *fig.texts]
              if t is not None and t.get_text()]
    for what, bb in parts:
        assert bb.x0 >= -1 and bb.y0 >= -1 and bb.x1 <= W + 1 and bb.y1 <= H + 1, (what, bb, W, H)


def assert_x_ticks_apart(fig):
    """No two drawn x tick labels of a panel overlap (major and minor alike)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = fig.canvas if hasattr(fig.canvas, "get_renderer") else FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    for ax in fig.axes:
        lo, hi = sorted(ax.get_xlim())
        ticks = ax.xaxis.get_major_ticks() + ax.xaxis.get_minor_ticks()
        boxes = sorted(((t.label1.get_window_extent(renderer), t.label1.get_text()) for t in ticks
                        if t.label1.get_visible() and t.label1.get_text() and lo <= t.get_loc() <= hi),
                       key=lambda b: b[0].x0)
        for (a, ta), (b, tb) in zip(boxes, boxes[1:]):
            assert a.x1 <= b.x0 + 0.5, (ax.get_title(), ta, tb)


def test_compare_figures_labels_legend_and_degrees(out, figures):
    trajs = {name: {k: np.asarray(v) for k, v in trajectory(s)._asdict().items()}
             for name, s in (("proposed", 1.0), ("pd", 30.0))}
    labels = {"proposed": "Proposed", "pd": "PD"}
    compare_plots.figure7(trajs, labels, 1.0, out / "fig7.png")
    compare_plots.figure8(trajs, labels, 1.0, out / "fig8.png")
    f7, f8 = figures["fig7.png"], figures["fig8.png"]
    # both columns of Fig. 7 (whole run, start-up) carry the joint's angle in degrees
    assert [ax.get_ylabel() for ax in f7.axes] == ["$q_1$ (deg)", "$q_1$ (deg)", "$q_2$ (deg)", "$q_2$ (deg)"]
    np.testing.assert_allclose(f7.axes[0].lines[0].get_ydata(), np.degrees(trajs["proposed"]["xd"][:, 0]))
    assert legend_texts(f7) == ["desired $x_d$", "Proposed", "PD"]
    assert [ax.get_ylabel() for ax in f8.axes] == ["$|e_1|$ (deg)", "$|e_2|$ (deg)"]
    assert legend_texts(f8) == ["Proposed", "PD"]
    for fig in (f7, f8):
        assert_inside(fig)


def test_tune_figures_labels_and_legends(out, figures):
    tune_plots.tracking(out / "tracking.png", trajectory(), trajectory(0.3), 1.0, tau_max=50.0)
    tr = figures["tracking.png"]
    assert [ax.get_ylabel() for ax in tr.axes] == ["e1 = q1 − x_d (deg)", "e2 = q2 − x_d (deg)",
                                                   "τ1 (N·m)", "τ2 (N·m)"]
    assert legend_texts(tr) == ["paper gains", "tuned gains", "±τ_max = 50 N·m"]
    assert_inside(tr)


@pytest.mark.parametrize("method,entry", [("gradient", "learning rate"), ("cmaes", "CMA-ES step size σ"),
                                          ("lm", "LM damping μ")])
def test_tune_loss_names_what_the_methods_step_size_is(out, figures, method, entry):
    """history.json's "lr" column is a learning rate, CMA-ES's σ or the LM damping μ: the panel
    says which (it called σ and μ a learning rate)."""
    rows = {"step": list(range(5)), "rollouts": [32 * k for k in range(5)], "loss": [1.0, 0.8, 0.7, 0.6, 0.5],
            "val_loss": [1.0] + [np.nan] * 4, "eps": [1e-2] * 5, "lr": [0.1] * 5}
    tune_plots.loss_curves(out / f"loss_{method}.png", rows, smoothing=False, method=method)
    fig = figures[f"loss_{method}.png"]
    assert legend_texts(fig) == ["training batch", "validation (held out)", entry]
    loss_ax, step_ax = fig.axes
    assert loss_ax.get_xlabel() == "training rollouts" and loss_ax.get_ylabel() == "loss (1)"
    assert ("learning rate" in step_ax.get_ylabel()) == (method == "gradient"), step_ax.get_ylabel()
    assert_inside(fig)


def test_analysis_figures_labels_and_legends(out, figures):
    lam = 0.97 * np.exp(1j * np.linspace(-0.3, 0.3, 6))
    result = {
        "equilibrium": {"q_star": [0.1, -0.2], "margin": 0.03, "eigenvalues_re": lam.real.tolist(),
                        "eigenvalues_im": lam.imag.tolist()},
        "periodic": {"floquet_exponents": [-0.5, -3.0, float("nan")], "period_s": 12.566, "steps": 6283,
                     "margin_step": 1e-4},
        "bode": {"omega": np.geomspace(0.1, 100, 50).tolist(),
                 "response": 1.0 / (1j * np.geomspace(0.1, 100, 50)[:, None, None] + np.ones((1, 2, 2)))},
        "slices": {f: {"rows": [{"factor": x, "margin_step": 1e-4 / x if x < 8 else float("nan"),
                                 "margin_equilibrium": 0.03, "status": 0 if x < 8 else 1,
                                 "mae_steady_deg": [0.005 * x, 0.004 * x]} for x in (0.25, 1.0, 4.0, 16.0)]}
                   for f in ("controller.k1", "controller.K")},
    }
    analysis_plots.eigenvalues(out / "eigenvalues.png", result)
    analysis_plots.bode(out / "bode.png", result)
    analysis_plots.slices(out / "slices.png", result)
    eig, bode, sl = figures["eigenvalues.png"], figures["bode.png"], figures["slices.png"]
    assert [eig.axes[0].get_ylabel(), eig.axes[1].get_ylabel()] == ["Im λ", "ln|μ| / T (1/s)"]
    assert bode.axes[0].get_ylabel() == "|H| (dB rad/(N·m))" and bode.axes[1].get_ylabel() == "∠H (deg)"
    assert legend_texts(bode) == ["e1 / τ1", "e1 / τ2", "e2 / τ1", "e2 / τ2"]
    # the slices: both y axes labelled with units, one legend naming the right axis' curve and the failures
    labelled = [ax.get_ylabel() for ax in sl.axes if ax.get_visible()]
    assert labelled.count("margin per step (1)") == 2 and labelled.count("max_j steady MAE (deg)") == 2, labelled
    assert legend_texts(sl) == ["periodic 1 − max|μ|^(1/N)", "equilibrium 1 − max|λ|", "orbit diverged",
                                "max_j steady MAE (deg), right axis", "rollout status not ok"]
    for fig in (eig, bode, sl):
        assert_inside(fig)
