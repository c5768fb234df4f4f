"""Figures of the gain tuner: loss curves, tracking before/after, tuner comparison (Agg only)."""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from diffctrl.io import save_figure
from diffctrl.metrics import RAD2DEG


def _save(fig: Figure, path) -> None:
    save_figure(fig, path, dpi=120)


# What history.json's "lr" column holds, per tune.method: (legend entry, axis label)
STEP_SIZE = {
    "gradient": ("learning rate", "learning rate (log-gain per step)"),
    "population": ("learning rate", "learning rate (log-gain per step)"),
    "cmaes": ("CMA-ES step size σ", "σ (in θ = log-gain)"),
    "lm": ("LM damping μ", "μ (relative to diag(J'J))"),
    "cmaes_lm": ("CMA-ES σ, then LM damping μ", "σ (in θ), then μ (relative to diag(J'J))"),
}


def loss_curves(path, rows: dict, *, smoothing: bool = True, method: str = "gradient") -> None:
    """Training and validation loss against training rollouts spent, and the method's step size
    against step (``method``: the ``tune.method`` whose history this is, which says what its "lr"
    column holds: a learning rate, CMA-ES's σ or the LM damping μ), with the annealed observer eps
    when the tuning loop smooths the observer (``smoothing``: the explicit observer; the implicit
    one uses no eps)."""
    fig = Figure(figsize=(9, 3.6), layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    step = np.asarray(rows["step"])
    spent = np.asarray(rows.get("rollouts", rows["step"]))
    ax.semilogy(spent, rows["loss"], label="training batch")
    val = np.asarray(rows["val_loss"], float)
    has = np.isfinite(val)
    if has.any():
        ax.semilogy(spent[has], val[has], "o-", label="validation (held out)")
    ax.set(xlabel="training rollouts" if "rollouts" in rows else "step", ylabel="loss (1)",
           title="loss (1.0 per weight at the initial gains)")
    ax.legend(loc="upper left", bbox_to_anchor=(0, -0.18), ncol=2, frameon=False, fontsize=8)
    entry, unit = STEP_SIZE.get(method, ("step size", "step size"))
    if smoothing:
        ax2.semilogy(step, rows["eps"], label="observer eps (s)")
    ax2.semilogy(step, rows["lr"], label=entry)
    ax2.set(xlabel="step", ylabel=f"eps (s), {unit}" if smoothing else unit,
            title=(f"observer eps and {entry}\n(tune.method = {method})" if smoothing else
                   f"{entry} (tune.method = {method})\n(the implicit observer uses no eps)"))
    ax2.legend(loc="upper left", bbox_to_anchor=(0, -0.18), ncol=2, frameon=False, fontsize=8)
    _save(fig, path)


def _steady_ylim(ax, t, series, steady_start: float, unit: str, floor: float = 0.0) -> None:
    """y-range from the steady window (t ≥ steady_start) of ``series``; when the whole run
    reaches beyond it, say so in the panel (no silent clipping)."""
    finite = lambda v: v[np.isfinite(v)]  # a diverged rollout: its finite part sets the range
    allv = finite(np.concatenate([np.abs(v) for v in series]))
    late = finite(np.concatenate([np.abs(v[t >= steady_start]) for v in series]))
    if not late.size:
        return
    lim = max(1.5 * np.max(late), floor)
    if lim <= 0:
        return
    ax.set_ylim(-lim, lim)
    peak = np.max(allv)
    if peak > lim:
        ax.text(0.99, 0.97, f"axis set by t ≥ {steady_start:g} s; start-up peak |·| = {peak:.3g} {unit} clipped",
                transform=ax.transAxes, ha="right", va="top", fontsize=7, color="0.3",
                bbox=dict(facecolor="white", edgecolor="none", alpha=0.8))


def tracking(path, before, after, steady_start: float, labels=("paper gains", "tuned gains"),
             tau_max=None) -> None:
    """Tracking error (deg) and commanded torque (N·m) of two trajectories (core.StepRecord).
    Both axes are scaled to the steady-state window so the start-up transient does not hide it;
    a note in the panel gives the clipped start-up peak.  ``tau_max``: dotted ±limit lines."""
    n = np.asarray(before.q).shape[1]  # one column per joint (2 for the 2-DOF arm, 6 for the JAKA)
    fig = Figure(figsize=(5 * n, 6.4), layout="constrained")
    axes = fig.subplots(2, n, sharex=True, squeeze=False)
    t = np.asarray(before.t)
    errs, taus = [], []
    for traj, label, ls in zip((before, after), labels, ("-", "--")):
        e = (np.asarray(traj.q) - np.asarray(traj.xd)) * RAD2DEG
        tau = np.asarray(traj.tau_cmd)
        errs.append(e)
        taus.append(tau)
        for j in range(e.shape[1]):
            axes[0, j].plot(t, e[:, j], lw=0.8, ls=ls, label=label)
            axes[1, j].plot(t, tau[:, j], lw=0.8, ls=ls, label=label)
    for j in range(axes.shape[1]):
        _steady_ylim(axes[0, j], t, [e[:, j] for e in errs], steady_start, "deg")
        limit = None if tau_max is None else float(np.broadcast_to(np.asarray(tau_max, float), (axes.shape[1],))[j])
        _steady_ylim(axes[1, j], t, [x[:, j] for x in taus], steady_start, "N·m",
                     floor=0.0 if limit is None else 1.15 * limit)
        if limit is not None:
            for sgn in (-1, 1):
                axes[1, j].axhline(sgn * limit, color="k", lw=0.7, ls=":",
                                   label=f"±τ_max = {limit:g} N·m" if sgn == 1 else None)
        axes[0, j].set(title=f"joint {j + 1}: tracking error", ylabel=f"e{j + 1} = q{j + 1} − x_d (deg)")
        axes[1, j].set(title=f"joint {j + 1}: commanded torque", xlabel="t (s)", ylabel=f"τ{j + 1} (N·m)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    handles, names = axes[1, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncol=len(names), frameon=False, fontsize=8)
    _save(fig, path)


def tuner_comparison(path, curves: dict, ylabel: str = "best training loss so far") -> None:
    """Best loss so far (or any score, ``ylabel``) against rollouts used and against
    wall-clock, one curve per tuner.

    ``curves``: name -> dict(rollouts=..., seconds=..., best=...).
    """
    fig = Figure(figsize=(10, 4), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2, sharey=True)
    for name, c in curves.items():
        ax1.semilogy(c["rollouts"], c["best"], label=name)
        ax2.semilogy(c["seconds"], c["best"], label=name)
    ax1.set(xscale="log", xlabel="training rollouts used", ylabel=ylabel)
    ax2.set(xscale="log", xlabel="wall-clock (s)")
    ax1.legend()
    _save(fig, path)
