"""Figures of the gain tuner: loss curves, tracking before/after, tuner comparison (Agg only)."""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from diffctrl.io import save_figure
from diffctrl.metrics import RAD2DEG


def _save(fig: Figure, path) -> None:
    save_figure(fig, path, dpi=120)


def loss_curves(path, rows: dict) -> None:
    """Training and validation loss against step, and the annealed eps / learning rate."""
    fig = Figure(figsize=(9, 3.6), layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    step = np.asarray(rows["step"])
    ax.semilogy(step, rows["loss"], label="training batch")
    val = np.asarray(rows["val_loss"], float)
    has = np.isfinite(val)
    if has.any():
        ax.semilogy(step[has], val[has], "o-", label="validation (held out)")
    ax.set(xlabel="step", ylabel="loss", title="loss (1.0 per weight at the initial gains)")
    ax.legend()
    ax2.semilogy(step, rows["eps"], label="observer eps (s)")
    ax2.semilogy(step, rows["lr"], label="learning rate")
    ax2.set(xlabel="step", title="schedules")
    ax2.legend()
    _save(fig, path)


def tracking(path, before, after, steady_start: float, labels=("paper gains", "tuned gains")) -> None:
    """Tracking error (deg) and commanded torque of two trajectories (core.StepRecord); the error
    axis is scaled to the steady-state window so the start-up transient does not hide it."""
    fig = Figure(figsize=(10, 6), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True)
    for traj, label in zip((before, after), labels):
        t = np.asarray(traj.t)
        e = (np.asarray(traj.q) - np.asarray(traj.xd)) * RAD2DEG
        tau = np.asarray(traj.tau_cmd)
        for j in range(e.shape[1]):
            axes[0, j].plot(t, e[:, j], lw=0.8, label=label)
            axes[1, j].plot(t, tau[:, j], lw=0.8, label=label)
    for j in range(axes.shape[1]):
        err = np.concatenate([(np.asarray(tr.q) - np.asarray(tr.xd))[:, j] for tr in (before, after)]) * RAD2DEG
        t = np.asarray(before.t)
        late = np.abs(err[np.concatenate([t, t]) >= steady_start])
        if late.size and late.max() > 0:
            axes[0, j].set_ylim(-1.5 * late.max(), 1.5 * late.max())
        axes[0, j].set(title=f"joint {j + 1}: tracking error", ylabel="q - x_d (deg)")
        axes[1, j].set(title=f"joint {j + 1}: commanded torque", xlabel="t (s)", ylabel="N·m")
        axes[1, j].set_ylim(-60, 60)
        axes[0, j].legend(loc="upper right")
    _save(fig, path)


def tuner_comparison(path, curves: dict) -> None:
    """Best loss so far against rollouts used and against wall-clock, one curve per tuner.

    ``curves``: name -> dict(rollouts=..., seconds=..., best=...).
    """
    fig = Figure(figsize=(10, 4), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2, sharey=True)
    for name, c in curves.items():
        ax1.semilogy(c["rollouts"], c["best"], label=name)
        ax2.semilogy(c["seconds"], c["best"], label=name)
    ax1.set(xscale="log", xlabel="rollouts used", ylabel="best training loss so far")
    ax2.set(xscale="log", xlabel="wall-clock (s)")
    ax1.legend()
    _save(fig, path)
