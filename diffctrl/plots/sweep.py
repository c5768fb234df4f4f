"""Figures of a Monte-Carlo sweep: metric histograms and CDFs, the ranking metric against the
most influential parameters, and the worst cases' tracking errors.

Figures are built on :class:`matplotlib.figure.Figure` (the Agg canvas; no pyplot state) and
written atomically.  They take arrays and dicts (the sweep's rows, its summary), never the engine.
"""
from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from diffctrl import metrics as metrics_lib
from diffctrl.io import save_figure

MAX_POINTS = 20000  # scatter / CDF points drawn (a deterministic subsample beyond that)
SCALAR = "0.25"  # a metric with one value per rollout: not a joint's colour (C0 is joint 1's)


def _save(fig: Figure, path: Path):
    save_figure(fig, path, dpi=110)


def _outside_legend(fig: Figure, ax, **kw):
    """One legend for the figure, below the panels (never over a curve)."""
    handles, names = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, names, loc="outside lower center", ncol=min(len(names), 5), frameon=False,
                   fontsize=8, **kw)


def _grid(k: int, width: float = 3.6, height: float = 2.8):
    cols = min(k, 4)
    rows = -(-k // cols)
    fig = Figure(figsize=(width * cols, height * rows), layout="constrained")
    return fig, [fig.add_subplot(rows, cols, i + 1) for i in range(k)]


def _log_scale(v: np.ndarray) -> bool:
    """Positive data spanning more than two decades reads better on a log axis."""
    return v.size > 1 and v.min() > 0 and v.max() / v.min() > 100


def _x_ticks(ax, log: bool) -> None:
    """Tick labels that fit a narrow panel: on a log axis 1-2-5 per decade written plainly
    ("0.5", "2", "20") where the range allows (matplotlib labels a sub-decade axis's minor ticks
    "2×10^0 3×10^0 ...", which run into each other), on a linear one large or small numbers with a
    common exponent."""
    from matplotlib import ticker

    if log:
        lo, hi = ax.get_xlim()
        decades = np.log10(hi / lo) if lo > 0 and hi > lo else np.inf
        if decades > 6:
            return  # matplotlib's own labels (every n-th decade) fit already
        subs = (1.0, 2.0, 5.0) if decades <= 1.5 else (1.0,)
        ax.xaxis.set_major_locator(ticker.LogLocator(base=10, subs=subs))
        ax.xaxis.set_minor_locator(ticker.LogLocator(base=10, subs=tuple(range(2, 10))))
        ax.xaxis.set_minor_formatter(ticker.NullFormatter())
        if 1e-3 <= lo and hi <= 1e4:
            ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    else:
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))


def _thin(n: int) -> np.ndarray:
    return np.arange(n) if n <= MAX_POINTS else np.linspace(0, n - 1, MAX_POINTS).astype(int)


# Not a metric but when a rollout went non-finite (NaN: it never did): a panel only when some did
DIVERGED_T = "first_nonfinite_t"
DIVERGED_TITLE = "diverged rollouts: first non-finite t (s)"


def _series(data: dict, prefix: str) -> dict[str, list[tuple[str, np.ndarray]]]:
    """One panel per array under ``prefix`` (status excluded), one series per joint; the
    divergence time only when some rollout diverged."""
    out = {}
    for key, v in data.items():
        if key.startswith(prefix) and key != "metric/status":
            v = np.asarray(v, np.float64).reshape(len(v), -1)
            if key[len(prefix):] == DIVERGED_T and not np.isfinite(v).any():
                continue
            out[key[len(prefix):]] = [(f"joint {j + 1}" if v.shape[1] > 1 else "", v[:, j]) for j in range(v.shape[1])]
    return out


def _title(name: str) -> str:
    return DIVERGED_TITLE if name == DIVERGED_T else metrics_lib.label(name)


def _joint_legend(fig: Figure, axes, panels: dict):
    """The per-joint legend of the first multi-joint panel, once, below the grid."""
    for ax, series in zip(axes, panels.values()):
        if len(series) > 1:
            _outside_legend(fig, ax)
            return


def histograms(panels: dict, path: Path, bins: int = 60):
    fig, axes = _grid(len(panels))
    for ax, (name, series) in zip(axes, panels.items()):
        finite = [v[np.isfinite(v)] for _, v in series]
        allv = np.concatenate(finite)
        if allv.size == 0:
            ax.set_title(f"{metrics_lib.label(name)}: no finite value", fontsize=9)
            continue
        log = _log_scale(allv)
        edges = np.geomspace(allv.min(), allv.max(), bins) if log else np.linspace(allv.min(), allv.max(), bins)
        for (label, _), v in zip(series, finite):
            ax.hist(v, bins=edges, histtype="step", label=label or None, color=None if label else SCALAR)
        if log:
            ax.set_xscale("log")
        _x_ticks(ax, log)
        ax.set_title(_title(name), fontsize=9)
        ax.set_ylabel("rollouts")
    _joint_legend(fig, axes, panels)
    _save(fig, path)


def cdfs(panels: dict, path: Path):
    fig, axes = _grid(len(panels))
    for ax, (name, series) in zip(axes, panels.items()):
        log = False
        for label, v in series:
            v = np.sort(v[np.isfinite(v)])
            if v.size == 0:
                continue
            keep = _thin(v.size)
            ax.step(v[keep], (keep + 1) / v.size, where="post", label=label or None, color=None if label else SCALAR)
            log = log or _log_scale(v)
        if log:
            ax.set_xscale("log")
        _x_ticks(ax, log)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.set_title(_title(name), fontsize=9)
        ax.set_ylabel("fraction of rollouts <= x")
    _joint_legend(fig, axes, panels)
    _save(fig, path)


def influence(params: dict[str, np.ndarray], y: np.ndarray, by_param: dict, ylabel: str, status: np.ndarray,
              path: Path, top: int = 4, *, labels: dict | None = None, log_x=(), title: str | None = None):
    """The ranking metric against the ``top`` parameters of ``by_param`` (ordered, most
    influential first; see :func:`diffctrl.sweep.summary.influence`).  ``labels``: axis labels
    of the parameter columns (default the column names); ``log_x``: columns drawn on a log axis
    (a log-uniform draw); ``title``: the figure's title."""
    labels = labels or {}
    names = [k for k, r in by_param.items() if r["eta2"] is not None][:top]
    if not names:
        return
    fig, axes = _grid(len(names), 4.0, 3.2)
    keep = _thin(len(y))
    finite = y[np.isfinite(y)]
    top = 2.0 * finite.max() if finite.size else 1.0  # where non-finite rollouts are drawn
    for ax, name in zip(axes, names):
        x, yy, st = params[name][keep], y[keep], status[keep]
        for s, color in ((metrics_lib.STATUS_OK, "C0"), (metrics_lib.STATUS_BREACHED, "C1")):
            m = (st == s) & np.isfinite(yy)
            if m.any():
                ax.scatter(x[m], yy[m], s=3, alpha=0.4, color=color, rasterized=True,
                           label=metrics_lib.STATUS_NAMES[s])
        m = ~np.isfinite(yy)
        if m.any():
            ax.scatter(x[m], np.full(m.sum(), top), s=12, marker="x", color="C3",
                       label="non-finite (drawn at top)")
        if finite.size and np.all(finite > 0):
            ax.set_yscale("log")
        if name in log_x:
            ax.set_xscale("log")
        _x_ticks(ax, name in log_x)
        ax.set_xlabel(labels.get(name, name))
        ax.set_ylabel(ylabel)
        ax.set_title(f"eta2 = {by_param[name]['eta2']:.2f}, Spearman rho = {by_param[name]['spearman']:+.2f}",
                     fontsize=9)
    if title:  # wrapped to the figure's width (one panel is 4 inches: ~11 characters an inch at 10 pt)
        fig.suptitle(textwrap.fill(title, max(20, int(11 * fig.get_figwidth()))), fontsize=10)
    _outside_legend(fig, axes[0], markerscale=3)
    _save(fig, path)


def worst_cases(traj: dict, path: Path, rank_by: str | None = None):
    """|q − x_d| (degrees, log axis) of the worst rollouts, one panel per joint."""
    t, q, xd = traj["traj/t"], traj["traj/q"], traj["traj/xd"]
    n = q.shape[-1]
    fig, axes = _grid(n, 5.0, 3.2)
    by = f" by {metrics_lib.label(rank_by)}" if rank_by else ""
    fig.suptitle(f"The {len(traj['index'])} worst rollouts{by}: tracking error", fontsize=10)
    for j, ax in enumerate(axes):
        for c, i in enumerate(traj["index"]):
            err = np.abs(q[c, :, j] - xd[c, :, j]) * metrics_lib.RAD2DEG
            ax.semilogy(t[c], np.where(np.isfinite(err), np.maximum(err, 1e-8), np.nan), lw=0.8,
                        label=f"rollout {i}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"|e_{j + 1}| = |q_{j + 1} − x_d,{j + 1}| (deg)")
        ax.set_title(f"joint {j + 1}", fontsize=9)
        ax.grid(alpha=0.3, which="major")
    _outside_legend(fig, axes[0])
    _save(fig, path)


def all_figures(out: Path, rollouts: dict, params: dict[str, np.ndarray], rank: np.ndarray, by_param: dict,
                traj: dict, rank_by: str, *, param_labels: dict | None = None, log_params=()):
    """metrics_hist.png, metrics_cdf.png, influence.png and (if any) worst_cases.png, from the
    rows (``metric/<name>`` arrays), the parameter columns, the ranking value per rollout (+inf:
    failed) and the summary's influence table.  ``param_labels``: the columns' axis labels (with
    units); ``log_params``: the columns of log-uniform draws (log axes)."""
    out = Path(out)
    panels = _series(rollouts, "metric/")
    histograms(panels, out / "metrics_hist.png")
    cdfs(panels, out / "metrics_cdf.png")
    influence(params, np.where(np.isinf(rank), np.nan, rank), by_param, f"max_j {metrics_lib.label(rank_by)}",
              rollouts["metric/status"], out / "influence.png", labels=param_labels, log_x=set(log_params),
              title=f"The worst joint's {metrics_lib.label(rank_by)} against the most influential drawn fields")
    if traj:
        worst_cases(traj, out / "worst_cases.png", rank_by)
