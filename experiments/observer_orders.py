"""The state observer's accuracy laws, shown: the differentiator of Eq. (11)/(52) alone (model
input a = 0) on joint 1 of the reference (51), x_d = sin(t/2) + 2 cos t (|x_d'''| <= 2.125),
explicit (Livne–Levant Euler) vs implicit (Eq. (I1)–(I4), diffctrl.observers.levant_implicit).

    python experiments/observer_orders.py [--out experiments/results/observer_orders/observer_orders.png]

Prints the max errors of position, velocity and acceleration over t in [T/2, T] against the
step h (noise-free) and against the amplitude ε of uniform measurement noise (h fixed), with the
fitted log-log slopes next to Levant's orders (h³, h², h; ε, ε^(2/3), ε^(1/3)); saves a PNG.
float64 throughout (float32 round-off on a 2 rad signal is itself noise of ~1e-7).
"""
from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import diffctrl  # noqa: E402,F401  (first: applies the default XLA flags)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from diffctrl import references  # noqa: E402
from diffctrl.io import write_bytes  # noqa: E402
from diffctrl.observers import levant, levant_implicit as li  # noqa: E402

GAINS = (10.0, 15.0, 15.0)  # the paper's l1, l2, l3 (Eq. (52))
L = 3.0  # >= max |x_d'''| of joint 1
HS = (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3)
EPS = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4)
H_NOISE = 1e-4


def signal(t):
    p = references.paper_two_link()
    ref = references.sum_of_sines(references.SumOfSinesParams(
        *(jnp.asarray(p[k], jnp.float64) for k in ("offset", "amplitude", "omega", "phase"))), t)
    jerk = jax.jacfwd(lambda s: references.sum_of_sines(references.SumOfSinesParams(
        *(jnp.asarray(p[k], jnp.float64) for k in ("offset", "amplitude", "omega", "phase"))), s).xd_ddot)(t)
    return ref.xd[0], ref.xd_dot[0], ref.xd_ddot[0], jerk[0]


def errors(disc: str, h: float, eps: float = 0.0, T: float = 10.0, seed: int = 0, kind: str = "uniform"):
    """Max |error| of (q̂, q̂̇, q̂̈) over t in [T/2, T].  Noise ``kind``: "uniform" (i.i.d. in
    [−ε, ε] each sample) or "scaled" (ε sin(t/τ_ε), τ_ε = (ε/L)^(1/3): the noise whose i-th
    derivative is ε^((3−i)/3) L^(i/3), Levant's worst-case scaling, which an exact differentiator
    must follow)."""
    p = levant.LevantParams(*(jnp.array([v], jnp.float64) for v in GAINS + (L,)), eps=jnp.asarray(1e-3))
    n = int(round(T / h))
    if kind == "scaled":
        tau_e = (max(eps, 1e-300) / L) ** (1.0 / 3.0)
        noise = eps * jnp.sin(jnp.arange(n + 1) * h / tau_e)
    else:
        noise = jnp.asarray(eps * np.random.default_rng(seed).uniform(-1.0, 1.0, n + 1))
    y0 = jnp.array([signal(0.0)[0]])
    if disc == "implicit":
        cfg, s0, stepper, lag = li.ImplicitConfig(dt=h, sample_every=1), li.init(p, y0, 1), li.step, 1  # y of t_{k+1}
    else:
        cfg, s0, stepper, lag = levant.LevantConfig(dt=h, sample_every=1), levant.init(p, y0), levant.step, 0  # y of t_k

    def body(s, k):
        y = signal((k + lag) * h)[0] + noise[k + lag]
        s, est = stepper(cfg, p, s, jnp.array([y]), jnp.zeros(1), 1.0)
        truth = signal((k + 1) * h)  # both forms' estimates refer to t_{k+1}
        return s, jnp.stack([est[i][0] - truth[i] for i in range(3)])

    _, e = jax.jit(lambda s: jax.lax.scan(body, s, jnp.arange(n)))(s0)
    return np.abs(np.asarray(e[n // 2:])).max(0)


def slope(xs, ys):
    if np.any(ys <= 0):
        return float("nan")
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="experiments/results/observer_orders/observer_orders.png")
    args = ap.parse_args(argv)
    names = ("position", "velocity", "acceleration")
    res_h = {d: np.array([errors(d, h) for h in HS]) for d in ("explicit", "implicit")}
    res_e = {d: np.array([errors(d, H_NOISE, e, kind="scaled") for e in EPS]) for d in ("explicit", "implicit")}
    res_u = {d: np.array([errors(d, H_NOISE, e) for e in EPS]) for d in ("explicit", "implicit")}

    print(f"Differentiator alone on x_d,1 of Eq. (51), l = {GAINS}, L = {L}, a = 0, float64; max error on t in [5, 10] s")
    print("\nerror against the step h (noise-free)")
    print(f"{'h (s)':>8} " + " ".join(f"{d[:3]}:{n[:3]:>9}" for d in res_h for n in names))
    for i, h in enumerate(HS):
        print(f"{h:8.0e} " + " ".join(f"{res_h[d][i, j]:13.3e}" for d in res_h for j in range(3)))
    for res, what in ((res_e, "scaled: eps sin(t/tau_eps), tau_eps = (eps/L)^(1/3)"), (res_u, "uniform i.i.d.")):
        print(f"\nerror against the noise amplitude eps ({what}, h = {H_NOISE:g} s)")
        print(f"{'eps':>8} " + " ".join(f"{d[:3]}:{n[:3]:>9}" for d in res for n in names))
        for i, e in enumerate(EPS):
            print(f"{e:8.0e} " + " ".join(f"{res[d][i, j]:13.3e}" for d in res for j in range(3)))
    print("\nfitted log-log slopes (Levant: h^3, h^2, h; eps^1, eps^(2/3), eps^(1/3));"
          " 'exact' = zero error (implicit on the sliding set: q̂ = y)")
    print(f"{'':24} {'position':>9} {'velocity':>9} {'acceleration':>12}")
    # the h fit over h >= 5e-4 (below, float64 round-off of a 2 rad signal floors the position error)
    hs, big = np.array(HS), np.array(HS) >= 5e-4
    es, noisy = np.array(EPS), np.array(EPS) >= 1e-6  # where noise dominates the h terms
    for d in res_h:
        sh = [slope(hs[big], res_h[d][big, j]) for j in range(3)]
        se = [slope(es[noisy], res_e[d][noisy, j]) for j in range(3)]
        su = [slope(es[noisy], res_u[d][noisy, j]) for j in range(3)]
        fmt = lambda x, w: f"{'exact':>{w}}" if not np.isfinite(x) else f"{x:{w}.2f}"
        print(f"{d + ' vs h':24} {fmt(sh[0], 9)} {fmt(sh[1], 9)} {fmt(sh[2], 12)}")
        print(f"{d + ' vs eps (scaled)':24} {se[0]:9.2f} {se[1]:9.2f} {se[2]:12.2f}")
        print(f"{d + ' vs eps (uniform)':24} {su[0]:9.2f} {su[1]:9.2f} {su[2]:12.2f}")
    print(f"{'Levant vs h':24} {3:9.2f} {2:9.2f} {1:12.2f}")
    print(f"{'Levant vs eps':24} {1:9.2f} {2 / 3:9.2f} {1 / 3:12.2f}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, xs, res, lab in ((axes[0], HS, res_h, "step h (s)"), (axes[1], EPS, res_e, "noise amplitude ε (rad)")):
        for d, ls in (("explicit", "--"), ("implicit", "-")):
            for j, (n, c) in enumerate(zip(names, ("C0", "C1", "C2"))):
                ax.loglog(xs, np.maximum(res[d][:, j], 1e-16), ls, color=c, marker="o", ms=3, label=f"{d} {n}")
        ax.set_xlabel(lab)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("max |error| on t ∈ [5, 10] s")
    axes[0].legend(fontsize=7)
    axes[0].set_title("noise-free (Levant: h³, h², h)")
    axes[1].set_title(f"scaled noise, h = {H_NOISE:g} s (Levant: ε, ε^(2/3), ε^(1/3))")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_bytes(args.out, buf.getvalue())
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
