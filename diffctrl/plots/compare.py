"""Figures of the comparison, from stored trajectories (dicts of ``core.StepRecord`` fields,
angles in rad): Figure 7 (joint trajectories of all methods) and Figure 8 (tracking errors).
Each writes its PNG atomically to ``path``."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl.io import save_figure  # noqa: E402
from diffctrl.metrics import RAD2DEG  # noqa: E402


def _png(fig, path) -> None:
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    save_figure(fig, path, dpi=130)


def _axes(n, columns=1):
    fig, axes = plt.subplots(n, columns, figsize=(max(8.0, 5.5 * columns), 2.8 * n), sharex="col", squeeze=False)
    return fig, axes


def _legend(fig, ax, labels: dict | None = None) -> None:  # noqa: ARG001  (labels: the order drawn)
    handles, names = ax.get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=3, fontsize=7, frameon=False)


STYLES = ("--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (3, 1)))


def _styles(trajs: dict) -> dict:
    """Per method: plot keywords.  The first (the reference, "Proposed") is a thick solid band;
    the others thinner on top of it, each with its own dash pattern, so curves that coincide
    (the proposed controller and its NDO-pole variant) both stay visible."""
    out = {}
    for i, name in enumerate(trajs):
        out[name] = (dict(lw=3.0, color="C0", zorder=2) if i == 0 else
                     dict(lw=1.0, color=f"C{i}", ls=STYLES[(i - 1) % len(STYLES)], zorder=3))
    return out


def _drawing_order(trajs: dict) -> list:
    return list(trajs)


def figure7(trajs: dict, labels: dict, steady_start: float, path) -> None:
    """Figure 7: desired and actual trajectory of every joint under every method (deg); left the
    whole run, right the start-up (t < steady_start), where the methods differ visibly."""
    first = next(iter(trajs.values()))
    n = first["q"].shape[-1]
    fig, axes = _axes(n, 2)
    style = _styles(trajs)
    early = first["t"] < steady_start
    for j in range(n):
        for col, sel in enumerate((slice(None), early)):
            ax = axes[j, col]
            ax.plot(first["t"][sel], first["xd"][sel, j] * RAD2DEG, color="0.75", lw=4.0, zorder=1,
                    label="desired $x_d$")
            for name in _drawing_order(trajs):
                tr = trajs[name]
                ax.plot(tr["t"][sel], tr["q"][sel, j] * RAD2DEG, label=labels[name], **style[name])
            ax.grid(alpha=0.3)
        for ax in axes[j]:  # the start-up column has its own y range: its own label
            ax.set_ylabel(f"$q_{j + 1}$ (deg)")
    axes[0, 0].set_title("whole run", fontsize=9)
    axes[0, 1].set_title(f"start-up, t < {steady_start:g} s", fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("Fig. 7: trajectory tracking under different methods")
    _legend(fig, axes[0, 0], labels)
    _png(fig, path)


def figure8(trajs: dict, labels: dict, steady_start: float, path) -> None:
    """Figure 8: tracking error |q − x_d| of every joint under every method (deg, log scale)."""
    first = next(iter(trajs.values()))
    n = first["q"].shape[-1]
    fig, axes = _axes(n)
    style = _styles(trajs)
    for j, ax in enumerate(axes[:, 0]):
        for name in _drawing_order(trajs):
            tr = trajs[name]
            err = np.abs(tr["q"][:, j] - tr["xd"][:, j]) * RAD2DEG
            ax.semilogy(tr["t"], np.maximum(err, 1e-6), label=labels[name], **{**style[name], "lw": style[name]["lw"] * 0.7})
        ax.axvline(steady_start, color="k", lw=0.8, ls=":")
        ax.set_ylabel(f"$|e_{j + 1}|$ (deg)")
        ax.grid(alpha=0.3, which="both")
    axes[-1, 0].set_xlabel("t (s); dotted: start of the steady-state window")
    fig.suptitle("Fig. 8: tracking error under different methods")
    _legend(fig, axes[0, 0], labels)
    _png(fig, path)
