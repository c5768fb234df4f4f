"""Figures 2–6 of the paper (2-DOF case) from a recorded trajectory, written atomically.

Legends sit below the panels (never over a curve); the observer errors of Figure 2 are drawn
as |error| on a log axis (the start-up transient and the steady level both readable); Figure 3
shows the disturbance as a torque (N·m, M0(q̂) d, Eq. (49)) when given the nominal mass matrix;
Figure 4's torque axis and Figure 2's acceleration axes are set by the steady window, the
start-up spike clipped with a note.  Joint angles and errors are in degrees (Figures 5–8).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl.io import save_figure  # noqa: E402
from diffctrl.metrics import RAD2DEG  # noqa: E402

FLOOR = 1e-12  # |error| drawn no lower on a log axis


def _joints(traj, fig, rows, draw, title, legend_ax=(0,)):
    """One column per joint; ``draw(axes_of_column, j)``; a figure legend below per row in
    ``legend_ax`` (the handles of joint 1's panel)."""
    fig.suptitle(title)
    n = traj.q.shape[1]
    axes = fig.subplots(rows, n, squeeze=False, sharex=True)
    for j in range(n):
        draw(axes[:, j], j)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    handles, names = [], []
    for r in legend_ax:
        h, lab = axes[r, 0].get_legend_handles_labels()
        for hh, ll in zip(h, lab):
            if ll not in names:
                handles.append(hh)
                names.append(ll)
    fig.tight_layout(rect=(0, 0.06 if handles else 0, 1, 1))
    if handles:
        fig.legend(handles, names, loc="lower center", ncol=min(len(names), 4), frameon=False, fontsize=9)
    return axes


def _steady_line(ax, steady_start):
    if steady_start is not None:
        ax.axvline(steady_start, color="0.4", lw=0.7, ls=":", label=f"steady window t ≥ {steady_start:g} s")


def _steady_ylim(ax, t, late, *series, unit=""):
    """The y-range of ``series`` over the steady samples ``late`` (x 1.25), with a note giving the
    clipped start-up peak when it lies outside (as Figure 4's torque axis)."""
    vals = np.concatenate([np.asarray(x)[late] for x in series])
    vals = vals[np.isfinite(vals)]
    if not vals.size:
        return
    lo, hi = float(vals.min()), float(vals.max())
    pad = 0.125 * max(hi - lo, 1e-12)
    ax.set_ylim(lo - pad, hi + pad)
    full = np.asarray(series[0])
    finite = np.where(np.isfinite(full), np.abs(full), 0.0)
    k = int(finite.argmax())
    if full[k] < lo - pad or full[k] > hi + pad:
        ax.set_title(f"axis clipped: start-up peak {full[k]:.3g} {unit} at t = {t[k]:.2g} s", fontsize=8, color="0.3")


def figure_2(traj, path, steady_start=None):
    """State estimation: x2 = q̇ and x3 = q̈, estimates, and |estimation error| on a log axis.
    The acceleration rows' y-range is the steady signal's (t ≥ steady_start, default the second
    half), the start-up spike clipped with a note; the velocity rows show the whole run."""
    t = np.asarray(traj.t)
    late = t >= (steady_start if steady_start is not None else t[-1] / 2)
    if not late.any():
        late = np.ones_like(t, bool)
    fig = plt.figure(figsize=(10, 9.5))

    def draw(ax, j):
        ax[0].plot(t, traj.qd[:, j], label="true")
        ax[0].plot(t, traj.qd_hat[:, j], "--", label="estimate")
        ax[0].set_ylabel(f"q̇{j + 1} (rad/s)")
        ax[1].semilogy(t, np.maximum(np.abs(traj.qd_hat[:, j] - traj.qd[:, j]), FLOOR), lw=0.7)
        ax[1].set_ylabel(f"|x̂2 − x2| joint {j + 1} (rad/s)")
        ax[2].plot(t, traj.qdd[:, j], label="true")
        ax[2].plot(t, traj.qdd_hat[:, j], "--", label="estimate")
        ax[2].set_ylabel(f"q̈{j + 1} (rad/s²)")
        _steady_ylim(ax[2], t, late, traj.qdd[:, j], traj.qdd_hat[:, j], unit="rad/s²")
        ax[3].semilogy(t, np.maximum(np.abs(traj.qdd_hat[:, j] - traj.qdd[:, j]), FLOOR), lw=0.7)
        ax[3].set_ylabel(f"|x̂3 − x3| joint {j + 1} (rad/s²)")
        for a in ax[[1, 3]]:
            _steady_line(a, steady_start)
            a.grid(alpha=0.3, which="major")

    _joints(traj, fig, 4, draw, "Figure 2: state estimation (errors on a log scale)", legend_ax=(0, 1))
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def figure_3(traj, path, mass_matrix=None, steady_start=None):
    """Disturbance estimate against the lumped disturbance actually felt.

    ``mass_matrix(q) -> M0(q)`` (vectorised over time: (T, n) -> (T, n, n)), the nominal
    model's: the panels show the paper's d of Eq. (49), a torque, as M0(q̂) d̂ and M0(q̂) d with
    d = q̈ − f (N·m).  Without it: the acceleration-level d̂ and d (rad/s²)."""
    t = np.asarray(traj.t)
    d_hat, d_true = np.asarray(traj.d_hat), np.asarray(traj.d_true)
    if mass_matrix is not None:
        M = np.asarray(mass_matrix(np.asarray(traj.q_hat)))
        d_hat, d_true = np.einsum("tij,tj->ti", M, d_hat), np.einsum("tij,tj->ti", M, d_true)
        unit, what = "N·m", "M0(q̂)"
    else:
        unit, what = "rad/s²", ""
    fig = plt.figure(figsize=(10, 5.5))

    def draw(ax, j):
        ax[0].plot(t, d_true[:, j], label=f"d = {what}(q̈ − f) (true)")
        ax[0].plot(t, d_hat[:, j], "--", label=f"{what}d̂ (estimate)")
        ax[0].set_ylabel(f"d{j + 1} ({unit})")
        ax[1].semilogy(t, np.maximum(np.abs(d_hat[:, j] - d_true[:, j]), FLOOR), lw=0.7)
        ax[1].set_ylabel(f"|estimation error| ({unit})")
        _steady_line(ax[1], steady_start)
        ax[1].grid(alpha=0.3)

    _joints(traj, fig, 2, draw, f"Figure 3: disturbance observation ({unit})", legend_ax=(0, 1))
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def figure_4(traj, path, tau_max=None, steady_start=None):
    """Control torque, demanded and applied (after deadzone and saturation), with ±τ_max; the
    y-range covers the steady torque (t ≥ steady_start, default the second half) and ±τ_max,
    and a note gives the clipped start-up peak."""
    t = np.asarray(traj.t)
    cmd, app = np.asarray(traj.tau_cmd), np.asarray(traj.tau_applied)
    late = t >= (steady_start if steady_start is not None else t[-1] / 2)
    if not late.any():
        late = np.ones_like(t, bool)
    if tau_max is not None:
        tau_max = np.broadcast_to(np.asarray(tau_max, float), (cmd.shape[1],))
    fig = plt.figure(figsize=(10, 4))

    def draw(ax, j):
        ax[0].plot(t, cmd[:, j], lw=0.8, label="demanded τ (controller)")
        ax[0].plot(t, app[:, j], "--", lw=0.8, label="applied τ (after deadzone, saturation)")
        steady = np.abs(np.concatenate([cmd[late, j], app[late, j]]))
        steady = steady[np.isfinite(steady)]  # a diverged run: the finite part sets the range
        lim = 1.25 * max(steady.max() if steady.size else 0.0, 1e-9)
        if tau_max is not None:
            for s in (-1, 1):
                ax[0].axhline(s * tau_max[j], color="k", lw=0.8, ls=":",
                              label=f"±τ_max = {tau_max[j]:g} N·m (saturation)" if s == 1 else None)
            lim = max(lim, 1.15 * tau_max[j])
        ax[0].set_ylim(-lim, lim)
        finite = np.where(np.isfinite(cmd[:, j]), np.abs(cmd[:, j]), 0.0)
        peak = finite.max()
        if peak > lim:
            k = int(finite.argmax())
            ax[0].set_title(f"axis clipped: demanded peak {cmd[k, j]:.3g} N·m at t = {t[k]:.2g} s",
                            fontsize=8, color="0.3")
        ax[0].set_ylabel(f"τ{j + 1} (N·m)")
        ax[0].grid(alpha=0.3)

    _joints(traj, fig, 1, draw, "Figure 4: joint control torque")
    save_figure(fig, path, dpi=110, bbox_inches="tight")


def figure_5(traj, path):
    """Tracking: desired and actual joint trajectories, in degrees (as Figures 6–8)."""
    t = np.asarray(traj.t)
    fig = plt.figure(figsize=(10, 4))

    def draw(ax, j):
        ax[0].plot(t, RAD2DEG * np.asarray(traj.xd[:, j]), lw=2.0, color="0.6", label="desired x_d")
        ax[0].plot(t, RAD2DEG * np.asarray(traj.q[:, j]), "--", lw=1.0, color="C0", label="actual q")
        ax[0].set_ylabel(f"q{j + 1} (deg)")
        ax[0].grid(alpha=0.3)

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


def nominal_mass_matrix(sim):
    """``q (T, n) -> M0(q) (T, n, n)`` of the nominal model of ``sim`` (a :class:`diffctrl.Sim`;
    what the controller and observer believe), for :func:`figure_3`; None when the plant kind
    has no such model."""
    import importlib

    import jax

    from diffctrl.config import kinds

    build = importlib.import_module("diffctrl.config.build")  # the module (the package exports a function of that name)
    cfg = sim.config
    _, model = kinds.plant_kind(cfg["plant"]["kind"]).make(cfg["plant"], build.context(cfg))
    if not callable(getattr(model, "mass_matrix", None)):  # a figure falls back to the acceleration level
        return None
    _, nominal, _ = build.plant_and_nominal(cfg, build.field_values(cfg))
    return jax.jit(jax.vmap(lambda q: model.mass_matrix(nominal, q)))


def paper_figures(traj, out_dir, *, tau_max=None, steady_start=None, mass_matrix=None) -> list[str]:
    """Write Figures 2–6 into ``out_dir``; returns the file names.  ``mass_matrix``: see
    :func:`figure_3` (:func:`nominal_mass_matrix` gives it from a Sim)."""
    out = Path(out_dir)
    names = []
    for name, fn, kw in [("figure2_state_estimation.png", figure_2, {"steady_start": steady_start}),
                         ("figure3_disturbance.png", figure_3, {"mass_matrix": mass_matrix,
                                                                "steady_start": steady_start}),
                         ("figure4_torque.png", figure_4, {"tau_max": tau_max, "steady_start": steady_start}),
                         ("figure5_tracking.png", figure_5, {}),
                         ("figure6_tracking_error.png", figure_6, {"steady_start": steady_start})]:
        fn(traj, out / name, **kw)
        names.append(name)
    return names
