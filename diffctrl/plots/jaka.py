"""Figure 9 of the paper: tracking and tracking error of the six JAKA Zu 7 joints.

Panels (a), (b), (c) hold joints (q1, q2), (q3, q4), (q5, q6); for each joint the reference and
the measured angle with the barrier bound ±k_a (left) and the error q − x_d (right), in
degrees.  The error panels show the claim the figure tests -- the paper's "average tracking
error within 0.01 degree" (section 4.2) -- as a ±0.01° band, the steady window's start as a
dotted line, and are scaled to the steady window (the start-up transient clipped, with a note).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from diffctrl.io import save_figure

CLAIM_DEG = 0.01  # the paper's bound on the average tracking error of every joint (section 4.2)


def figure_9(traj, out_path, *, k_a=None, steady_start: float | None = None, band_deg: float = CLAIM_DEG) -> Path:
    """Write Figure 9 from a :class:`diffctrl.core.StepRecord` of arrays ``t`` (T,), ``q`` and
    ``xd`` (T, 6) (radians), atomically; returns the path written.  ``k_a``: the barrier bound
    (rad, scalar or per joint) drawn as ±k_a; ``steady_start``: the steady window's start (s,
    default half the run); ``band_deg``: the ±band of the claim on the error panels."""
    t = np.asarray(traj.t)
    q, xd = np.rad2deg(np.asarray(traj.q)), np.rad2deg(np.asarray(traj.xd))
    n = q.shape[1]
    t0 = float(steady_start) if steady_start is not None else float(t[-1]) / 2
    late = t >= t0
    if not late.any():
        late = np.ones_like(t, bool)
    bound = None if k_a is None else np.rad2deg(np.broadcast_to(np.asarray(k_a, float), (n,)))
    fig, axes = plt.subplots(3, 4, figsize=(16, 9.5), sharex=True, constrained_layout=True)
    for j in range(n):
        row, col = divmod(j, 2)
        ax_track, ax_err = axes[row, 2 * col], axes[row, 2 * col + 1]
        ax_track.plot(t, xd[:, j], "k--", lw=1.0, label="reference x_d")
        ax_track.plot(t, q[:, j], "C0", lw=1.0, label="actual q")
        if bound is not None:
            for s in (-1, 1):
                ax_track.axhline(s * bound[j], color="C3", lw=0.8, ls=":",
                                 label="barrier bound ±k_a" if s == 1 else None)
        ax_track.set_ylabel(f"q{j + 1} (deg)")
        e = q[:, j] - xd[:, j]
        ax_err.axhspan(-band_deg, band_deg, color="C2", alpha=0.18, lw=0, label=f"±{band_deg:g}° (the paper's claim)")
        ax_err.plot(t, e, "C3", lw=0.8, label="error q − x_d")
        ax_err.axvline(t0, color="0.4", lw=0.8, ls=":", label=f"steady window t ≥ {t0:g} s")
        steady = np.abs(e[late][np.isfinite(e[late])])
        lim = 1.3 * max(steady.max() if steady.size else 0.0, band_deg)
        ax_err.set_ylim(-lim, lim)
        finite = np.where(np.isfinite(e), np.abs(e), 0.0)
        if finite.max() > lim:
            k = int(finite.argmax())
            ax_err.set_title(f"axis set by t ≥ {t0:g} s: start-up peak {e[k]:.3g}° at t = {t[k]:.2g} s clipped",
                             fontsize=7, color="0.3", loc="right")
        ax_err.set_ylabel(f"error q{j + 1} (deg)")
        if col == 0:
            ax_track.set_title(f"({'abc'[row]}) q{j + 1}, q{j + 2}", loc="left")
    handles, names = [], []
    for ax in (axes[0, 0], axes[0, 1]):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in names:
                handles.append(h)
                names.append(lab)
    fig.legend(handles, names, loc="outside lower center", ncol=len(names), frameon=False, fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("Figure 9: JAKA Zu 7 tracking performance and errors, Eq. (54)")
    return save_figure(fig, out_path, dpi=120)
