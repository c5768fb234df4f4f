"""Figure 9 of the paper: tracking and tracking error of the six JAKA Zu 7 joints.

Panels (a), (b), (c) hold joints (q1, q2), (q3, q4), (q5, q6); for each joint the reference and
the measured angle (left) and the error q − x_d (right), in degrees.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from diffctrl.io import save_figure


def figure_9(traj, out_path) -> Path:
    """Write Figure 9 from a :class:`diffctrl.core.StepRecord` of arrays ``t`` (T,), ``q`` and
    ``xd`` (T, 6) (radians), atomically; returns the path written."""
    t = np.asarray(traj.t)
    q, xd = np.rad2deg(np.asarray(traj.q)), np.rad2deg(np.asarray(traj.xd))
    fig, axes = plt.subplots(3, 4, figsize=(16, 9), sharex=True, constrained_layout=True)
    for j in range(6):
        row, col = divmod(j, 2)
        ax_track, ax_err = axes[row, 2 * col], axes[row, 2 * col + 1]
        ax_track.plot(t, xd[:, j], "k--", lw=1.0, label="reference")
        ax_track.plot(t, q[:, j], "C0", lw=1.0, label="actual")
        ax_track.set_ylabel(f"q{j + 1} (deg)")
        ax_err.plot(t, q[:, j] - xd[:, j], "C3", lw=0.8)
        ax_err.set_ylabel(f"error q{j + 1} (deg)")
        if col == 0:
            ax_track.set_title(f"({'abc'[row]}) q{j + 1}, q{j + 2}", loc="left")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("Figure 9: JAKA Zu 7 tracking performance and errors, Eq. (54)")
    return save_figure(fig, out_path, dpi=120)
