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


def _legend(fig, ax) -> None:
    handles, names = ax.get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=3, fontsize=7, frameon=False)


def figure7(trajs: dict, labels: dict, steady_start: float, path) -> None:
    """Figure 7: desired and actual trajectory of every joint under every method (deg); left the
    whole run, right the start-up (t < steady_start), where the methods differ visibly."""
    first = next(iter(trajs.values()))
    n = first["q"].shape[-1]
    fig, axes = _axes(n, 2)
    early = first["t"] < steady_start
    for j in range(n):
        for col, sel in enumerate((slice(None), early)):
            ax = axes[j, col]
            ax.plot(first["t"][sel], first["xd"][sel, j] * RAD2DEG, "k--", lw=2.0, label="desired $x_d$")
            for name, tr in trajs.items():
                ax.plot(tr["t"][sel], tr["q"][sel, j] * RAD2DEG, lw=1.0, label=labels[name])
            ax.grid(alpha=0.3)
        axes[j, 0].set_ylabel(f"$q_{j + 1}$ (deg)")
    axes[0, 0].set_title("whole run", fontsize=9)
    axes[0, 1].set_title(f"start-up, t < {steady_start:g} s", fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("Fig. 7: trajectory tracking under different methods")
    _legend(fig, axes[0, 0])
    _png(fig, path)


def figure8(trajs: dict, labels: dict, steady_start: float, path) -> None:
    """Figure 8: tracking error |q − x_d| of every joint under every method (deg, log scale)."""
    first = next(iter(trajs.values()))
    n = first["q"].shape[-1]
    fig, axes = _axes(n)
    for j, ax in enumerate(axes[:, 0]):
        for name, tr in trajs.items():
            err = np.abs(tr["q"][:, j] - tr["xd"][:, j]) * RAD2DEG
            ax.semilogy(tr["t"], np.maximum(err, 1e-6), lw=0.8, label=labels[name])
        ax.axvline(steady_start, color="k", lw=0.8, ls=":")
        ax.set_ylabel(f"$|e_{j + 1}|$ (deg)")
        ax.grid(alpha=0.3, which="both")
    axes[-1, 0].set_xlabel("t (s); dotted: start of the steady-state window")
    fig.suptitle("Fig. 8: tracking error under different methods")
    _legend(fig, axes[0, 0])
    _png(fig, path)
