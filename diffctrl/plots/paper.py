"""Figures 2–6 of the paper (2-DOF case) from a recorded trajectory, written atomically."""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from diffctrl.io import save_figure

RAD2DEG = 180.0 / np.pi


def _joints(traj, fig, rows, draw, title):
    fig.suptitle(title)
    n = traj.q.shape[1]
    axes = fig.subplots(rows, n, squeeze=False, sharex=True)
    for j in range(n):
        draw(axes[:, j], j)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.tight_layout()
    return axes


def figure_2(traj, path):
    """State estimation: x2 = q̇ and x3 = q̈, estimates and errors (Fig. 2a–d)."""
    t = np.asarray(traj.t)
    fig = plt.figure(figsize=(10, 9))

    def draw(ax, j):
        ax[0].plot(t, traj.qd[:, j], label="x2 true")
        ax[0].plot(t, traj.qd_hat[:, j], "--", label="x2 estimate")
        ax[0].set_ylabel(f"q̇{j + 1} (rad/s)")
        ax[1].plot(t, traj.qd_hat[:, j] - traj.qd[:, j])
        ax[1].set_ylabel(f"x2 error joint {j + 1}")
        ax[2].plot(t, traj.qdd[:, j], label="x3 true")
        ax[2].plot(t, traj.qdd_hat[:, j], "--", label="x3 estimate")
        ax[2].set_ylabel(f"q̈{j + 1} (rad/s²)")
        ax[3].plot(t, traj.qdd_hat[:, j] - traj.qdd[:, j])
        ax[3].set_ylabel(f"x3 error joint {j + 1}")
        ax[0].legend(loc="upper right")
        ax[2].legend(loc="upper right")

    _joints(traj, fig, 4, draw, "Figure 2: state estimation")
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def figure_3(traj, path):
    """Disturbance estimate against the lumped disturbance actually felt (acceleration level)."""
    t = np.asarray(traj.t)
    fig = plt.figure(figsize=(10, 5))

    def draw(ax, j):
        ax[0].plot(t, traj.d_true[:, j], label="d (true, q̈ − f)")
        ax[0].plot(t, traj.d_hat[:, j], "--", label="d̂")
        ax[0].set_ylabel(f"joint {j + 1} (rad/s²)")
        ax[0].legend(loc="upper right")
        ax[1].plot(t, traj.d_hat[:, j] - traj.d_true[:, j])
        ax[1].set_ylabel("estimation error")

    _joints(traj, fig, 2, draw, "Figure 3: disturbance observation")
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def figure_4(traj, path, tau_max=None):
    """Control torque: command and applied (after deadzone and saturation)."""
    t = np.asarray(traj.t)
    fig = plt.figure(figsize=(10, 3.5))

    def draw(ax, j):
        ax[0].plot(t, traj.tau_cmd[:, j], label="demanded τ")
        ax[0].plot(t, traj.tau_applied[:, j], "--", label="applied τ")
        if tau_max is not None:
            for s in (-1, 1):
                ax[0].axhline(s * tau_max[j], color="k", lw=0.6, ls=":")
        ax[0].set_ylabel(f"τ{j + 1} (N·m)")
        ax[0].legend(loc="upper right")

    _joints(traj, fig, 1, draw, "Figure 4: joint control torque")
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def figure_5(traj, path):
    """Tracking: desired and actual joint trajectories."""
    t = np.asarray(traj.t)
    fig = plt.figure(figsize=(10, 3.5))

    def draw(ax, j):
        ax[0].plot(t, traj.xd[:, j], label="desired")
        ax[0].plot(t, traj.q[:, j], "--", label="actual")
        ax[0].set_ylabel(f"q{j + 1} (rad)")
        ax[0].legend(loc="upper right")

    _joints(traj, fig, 1, draw, "Figure 5: tracking performance")
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def figure_6(traj, path, steady_start=None):
    """Tracking error in degrees (full run, and zoomed on the steady-state window)."""
    t = np.asarray(traj.t)
    e = (np.asarray(traj.q) - np.asarray(traj.xd)) * RAD2DEG
    fig = plt.figure(figsize=(10, 5))

    def draw(ax, j):
        ax[0].plot(t, e[:, j])
        ax[0].set_ylabel(f"e{j + 1} (deg)")
        if steady_start is not None:
            m = t >= steady_start
            ax[1].plot(t[m], e[m, j])
            ax[1].set_ylabel(f"e{j + 1}, t ≥ {steady_start:g} s (deg)")

    _joints(traj, fig, 2 if steady_start is not None else 1, draw, "Figure 6: tracking error")
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def paper_figures(traj, out_dir, *, tau_max=None, steady_start=None) -> list[str]:
    """Write Figures 2–6 into ``out_dir``; returns the file names."""
    out = Path(out_dir)
    names = []
    for name, fn, kw in [("figure2_state_estimation.png", figure_2, {}),
                         ("figure3_disturbance.png", figure_3, {}),
                         ("figure4_torque.png", figure_4, {"tau_max": tau_max}),
                         ("figure5_tracking.png", figure_5, {}),
                         ("figure6_tracking_error.png", figure_6, {"steady_start": steady_start})]:
        fn(traj, out / name, **kw)
        names.append(name)
    return names
