"""Figures of the linear analysis (diffctrl.analysis): eigenvalues and Floquet exponents, the
Bode plot of the equilibrium's LTI model, the margin along gain slices (Agg only)."""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from diffctrl.io import save_figure


def eigenvalues(path, result: dict) -> None:
    """Left: the equilibrium's step-Jacobian eigenvalues in the unit disc.  Right: the periodic
    orbit's Floquet exponents ln|μ_i| / T (1/s), slowest first."""
    fig = Figure(figsize=(9, 4), layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    eq, per = result["equilibrium"], result["periodic"]
    th = np.linspace(0, 2 * np.pi, 400)
    ax.plot(np.cos(th), np.sin(th), "k-", lw=0.8)
    ax.plot(eq["eigenvalues_re"], eq["eigenvalues_im"], "x", color="C0")
    ax.set(xlabel="Re λ", ylabel="Im λ", aspect="equal",
           title=f"equilibrium q* = {np.round(eq['q_star'], 3).tolist()} rad\n1 − max|λ| = {eq['margin']:.4f}")
    ax.title.set_fontsize(9)
    ins = ax.inset_axes([0.13, 0.62, 0.33, 0.33])  # the slow modes near 1
    ins.plot(np.cos(th), np.sin(th), "k-", lw=0.8)
    ins.plot(eq["eigenvalues_re"], eq["eigenvalues_im"], "x", color="C0")
    ins.set(xlim=(0.9, 1.01), ylim=(-0.05, 0.05))
    ins.tick_params(labelsize=6)
    ex = np.asarray(per["floquet_exponents"], float)
    finite = np.isfinite(ex)
    ax2.plot(np.flatnonzero(finite), ex[finite], "o", color="C1")
    ax2.axhline(0.0, color="k", lw=0.8)
    ax2.text(0.98, 0.9, "from the product of N Jacobians: only the slowest\nmode is resolved (the others to ~ε max|μ|)",
             transform=ax2.transAxes, ha="right", va="top", fontsize=7)
    ax2.set(xlabel="mode (slowest first)", ylabel="ln|μ| / T (1/s)",
            title=f"periodic orbit, T = {per['period_s']:.3f} s = {per['steps']} steps\n"
                  f"1 − max|μ|^(1/N) = {per['margin_step']:.4f}")
    ax2.title.set_fontsize(9)
    save_figure(fig, path, dpi=120)


def bode(path, result: dict) -> None:
    """|H| (dB) and ∠H (deg) of the tracking error per input torque, each input → output pair."""
    w, H = np.asarray(result["bode"]["omega"]), np.asarray(result["bode"]["response"])
    n_out, n_in = H.shape[1:]
    fig = Figure(figsize=(9, 5), layout="constrained")
    mag, ph = fig.subplots(2, 1, sharex=True)
    for i in range(n_out):
        for j in range(n_in):
            label = f"e{i + 1} / τ{j + 1}"
            mag.semilogx(w, 20 * np.log10(np.abs(H[:, i, j])), label=label)
            ph.semilogx(w, np.degrees(np.unwrap(np.angle(H[:, i, j]))), label=label)
    mag.set(ylabel="|H| (dB rad/(N·m))", title="tracking error per input torque at the equilibrium (discrete LTI)")
    ph.set(xlabel="ω (rad/s)", ylabel="∠H (deg)")
    mag.legend(fontsize=8, ncol=n_in * n_out)
    save_figure(fig, path, dpi=120)


def slices(path, result: dict) -> None:
    """Per gain: the periodic orbit's margin_step (left axis) and the full config's steady MAE
    (right axis, log) against the gain's factor; a failed rollout or a diverged orbit is marked."""
    sl = result["slices"]
    fields = list(sl)
    cols = min(4, len(fields))
    rows = -(-len(fields) // cols)
    fig = Figure(figsize=(3.2 * cols, 2.8 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, f in zip(axes, fields):
        r = sl[f]["rows"]
        x = np.array([row["factor"] for row in r])
        m = np.array([row["margin_step"] for row in r])
        me = np.array([row["margin_equilibrium"] for row in r])
        bad = np.array([row["status"] != 0 for row in r])
        mae = np.array([np.max(row["mae_steady_deg"]) for row in r])
        ok = np.isfinite(m)
        ax.semilogx(x[ok], m[ok], "o-", color="C0", label="periodic 1 − max|μ|^(1/N)")
        ok_e = np.isfinite(me)
        ax.semilogx(x[ok_e], me[ok_e], "s--", color="C2", ms=4, label="equilibrium 1 − max|λ|")
        ax.plot(x[~ok], np.zeros((~ok).sum()), "rv", label="orbit diverged")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set(title=f, xlabel=f"{f}, × config value", ylabel="margin per step (1)")
        ax2 = ax.twinx()
        good = np.isfinite(mae)
        ax2.semilogy(x[good], mae[good], ".:", color="C3", label="max_j steady MAE (deg), right axis")
        if (bad & good).any():
            ax2.plot(x[bad & good], mae[bad & good], "x", color="C3", ms=8, label="rollout status not ok")
        ax2.set_ylabel("max_j steady MAE (deg)", color="C3", fontsize=8)
        ax2.tick_params(labelsize=7, colors="C3")
    for ax in axes[len(fields):]:
        ax.set_visible(False)
    # one legend for the figure: both axes' entries of every panel, each once
    seen = {}
    for a in fig.axes:
        for h, name in zip(*a.get_legend_handles_labels()):
            seen.setdefault(name, h)
    fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncol=min(len(seen), 3), fontsize=7,
               frameon=False)
    save_figure(fig, path, dpi=120)
