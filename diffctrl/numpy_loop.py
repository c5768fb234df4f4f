"""The 2-DOF closed loop of diffctrl written in plain NumPy: the benchmarks' baseline
(``experiments/bench_two_link.py``, ``bench.py``) and an independent check of the JAX loop.

Same equations, same discretisation, same order of operations as ``diffctrl.core.rollout`` with
the paper config (paper deadzone with its hump-wise compensation, saturation, hybrid observer, BLF; no noise,
sample_every = 1): plant RK4 with the torque held, Levant differentiator (with the h²/2 term),
Euler NDO, BLF with α̇ written out by hand.  Arrays are (B, 2): ``run(cfg, B)`` steps a batch
in one Python loop over time (what a NumPy user writes for a sweep); with B = 1 it is what a
paper's script does.  ``tests/test_numpy_reference.py`` checks it against the JAX loop.
"""
from __future__ import annotations

import math

import numpy as np


class Paper:
    """Numbers of a validated diffctrl config (two_link plant, blf controller)."""

    def __init__(self, cfg: dict):
        p, d, a, o, c, r = (cfg[k] for k in ("plant", "disturbance", "actuator", "observer", "controller", "reference"))
        assert a["deadzone"] == "paper" and a["compensate"] and a["saturation"] and not a["hysteresis"]
        assert r.get("blend_time", 0.0) == 0.0, "the paper-style loop runs the paper's reference (no blended start)"
        self.m1, self.m2, self.l1, self.l2, self.g = p["m1"], p["m2"], p["l1"], p["l2"], p["g"]
        self.delta, self.visc = p["delta"], np.array(p["viscous"])
        self.q0, self.qd0 = np.array(p["q0"]), np.array(p["qd0"])
        self.A, self.beta = np.array(d["amplitude"]), d["rise_rate"]
        self.om, self.ph = np.array(d["omega"]), np.array(d["phase"])
        self.b_r, self.b_l, self.tau_max = np.array(a["nominal_b_r"]), np.array(a["nominal_b_l"]), np.array(a["tau_max"])
        self.true_b_r, self.true_b_l = np.array(a["b_r"]), np.array(a["b_l"])
        self.l1g, self.l2g, self.l3g = (np.array(o[k]) for k in ("l1", "l2", "l3"))
        self.L, self.c1, self.c2 = np.array(o["lipschitz"]), np.array(o["ndo_c1"]), np.array(o["ndo_c2"])
        self.k_a, self.k1, self.K = (np.array(c[k]) for k in ("k_a", "k1", "K"))
        self.off, self.amp = np.array(r["offset"]), np.array(r["amplitude"])
        self.w, self.phase = np.array(r["omega"]), np.array(r["phase"])
        self.dt, self.n_steps = cfg["run"]["dt"], int(round(cfg["run"]["horizon"] / cfg["run"]["dt"]))
        self.steady = cfg["run"]["steady_start"]
        self.humps = _humps(self.b_r, _n_humps(a))  # (start, peak_u, peak), each (2, K)


def _n_humps(act):
    need, b_r, k = 1.2 * max(act["tau_max"]), min(act["nominal_b_r"]), 0
    while 4.0 * (math.pi / 2 + 2 * math.pi * (k + math.ceil((b_r - 1.5 * math.pi) / (2 * math.pi))) - b_r) < need:
        k += 1
    return k + 2


def _D(u, b):
    return 2 * (u - b) * (np.sin(u) + 1)


def _dD(u, b):
    return 2 * (np.sin(u) + 1) + 2 * (u - b) * np.cos(u)


def _humps(b_r, K):
    m0 = np.ceil((b_r - 1.5 * np.pi) / (2 * np.pi))
    zeros = 1.5 * np.pi + 2 * np.pi * (m0[:, None] + np.arange(K))
    start = np.concatenate([b_r[:, None], zeros[:, :-1]], axis=1)
    lo, hi = start.copy(), zeros.copy()
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        rising = _dD(mid, b_r[:, None]) > 0
        lo, hi = np.where(rising, mid, lo), np.where(rising, hi, mid)
    peak_u = 0.5 * (lo + hi)
    curv = -(4 * np.cos(peak_u) - 2 * (peak_u - b_r[:, None]) * np.sin(peak_u))
    return start, peak_u, np.maximum.accumulate(_D(peak_u, b_r[:, None]), axis=1), np.maximum(curv, 1e-6)


def terms(P, m1, m2, l1, l2, g, q, qd, v):
    c1, c2, s2 = np.cos(q[:, 0]), np.cos(q[:, 1]), np.sin(q[:, 1])
    c12 = np.cos(q[:, 0] + q[:, 1])
    m22 = m2 * l2 * l2
    m12 = m22 + m2 * l1 * l2 * c2
    m11 = m1 * l1 * l1 + m2 * (l1 * l1 + l2 * l2 + 2 * l1 * l2 * c2)
    h = m2 * l1 * l2 * s2
    Cv = np.stack([-h * (qd[:, 1] * v[:, 0] + (qd[:, 0] + qd[:, 1]) * v[:, 1]), h * qd[:, 0] * v[:, 0]], 1)
    g2 = m2 * l2 * g * c12
    G = np.stack([(m1 + m2) * l1 * g * c1 + g2, g2], 1)
    return m11, m12, m22, Cv, G


def solve(m11, m12, m22, b):
    inv = 1.0 / (m11 * m22 - m12 * m12)
    return np.stack([(m22 * b[:, 0] - m12 * b[:, 1]) * inv, (m11 * b[:, 1] - m12 * b[:, 0]) * inv], 1)


def spow(x, p):
    return np.sign(x) * np.abs(x) ** p


def reference(P, t):
    arg = P.w * t + P.phase
    s, c = np.sin(arg), np.cos(arg)
    return (P.off + (P.amp * s).sum(-1), (P.amp * P.w * c).sum(-1), -(P.amp * P.w * P.w * s).sum(-1))


def deadzone_inverse(P, w, u_warm, newton_steps=6):
    """Smallest-root inverse of the paper deadzone (hump + 6 safeguarded Newton steps from the
    better of the previous command and the secant / peak model), (B, 2)."""
    start, peak_u, peak, curv = P.humps
    pos = w > 0
    ww = np.where(pos, w, 1.0)
    k = np.clip((peak[None] < ww[..., None]).sum(-1), 0, peak.shape[1] - 1)  # (B, 2)
    j = np.arange(2)[None, :]
    lo, hi, top, c = start[j, k], peak_u[j, k], peak[j, k], curv[j, k]
    ww = np.minimum(ww, top)
    secant = lo + (hi - lo) * ww / np.maximum(top, 1e-12)
    quad = np.clip(hi - np.sqrt(2 * (top - ww) / c), lo, hi)
    u = np.where(ww > 0.5 * top, quad, secant)
    better = np.abs(_D(u_warm, P.b_r) - ww) < np.abs(_D(u, P.b_r) - ww)
    u = np.where((u_warm >= lo) & (u_warm <= hi) & better, u_warm, u)
    for _ in range(newton_steps):
        r = _D(u, P.b_r) - ww
        lo, hi = np.where(r < 0, u, lo), np.where(r < 0, hi, u)
        d = _dD(u, P.b_r)
        nxt = u - r / np.where(np.abs(d) > 1e-9, d, 1e-9)
        u = np.where((nxt >= lo) & (nxt <= hi), nxt, 0.5 * (lo + hi))
    left = P.b_l - np.abs(np.minimum(w, 0.0)) ** (1 / 3)
    return np.where(pos, u, np.where(w < 0, left, 0.0))


def deadzone(P, u):
    right = 2 * (u - P.true_b_r) * (np.sin(u) + 1)
    left = (u - P.true_b_l) ** 3
    return np.where(u >= P.true_b_r, right, np.where(u <= P.true_b_l, left, 0.0))


def artanh_ratio(w):
    small = np.abs(w) < 1e-3
    safe = np.where(small, 0.5, w)
    return np.where(small, 1 + w * w / 3 + w ** 4 / 5, np.arctanh(safe) / safe)


def artanh_ratio_d(w):
    small = np.abs(w) < 1e-3
    safe = np.where(small, 0.5, w)
    return np.where(small, 2 * w / 3 + 4 * w ** 3 / 5, (1 / (1 - safe * safe) - np.arctanh(safe) / safe) / safe)


def alpha_and_dot(P, x1, x2, xd, xdd, xddd):
    k, k2 = P.k_a, P.k_a * P.k_a
    e = x1 - xd
    den1 = np.maximum(k2 - x1 * x1, 1e-6 * k2)
    den2 = np.maximum(k2 - xd * x1, 1e-6 * k2)
    w = np.clip(e * k / den2, -1 + 1e-6, 1 - 1e-6)
    g, gp = artanh_ratio(w), artanh_ratio_d(w)
    phi = den1 / den2 * g
    dw_dx1 = k / den2 + k * e * xd / den2 ** 2
    dw_dxd = -k / den2 + k * e * x1 / den2 ** 2
    phi_x1 = phi * (-2 * x1 / den1 + xd / den2) + den1 / den2 * gp * dw_dx1
    phi_xd = phi * (x1 / den2) + den1 / den2 * gp * dw_dxd
    a = -P.k1 * e + phi * xdd
    a_dot = -P.k1 * (x2 - xdd) + (phi_x1 * x2 + phi_xd * xdd) * xdd + phi * xddd
    return a, a_dot


def accel_true(P, q, qd, tau, t):
    m11, m12, m22, Cv, G = terms(P, P.m1, P.m2, P.l1, P.l2, P.g, q, qd, qd)
    ext = P.A * (1 - np.exp(-P.beta * t)) * np.sin(P.om * t + P.ph)
    return solve(m11, m12, m22, (tau + ext - P.visc * qd) / (1 + P.delta) - Cv - G)


def run(P: Paper, B: int = 1, n_steps: int | None = None):
    """Closed loop for B identical scenarios; returns (q trajectory (T, B, 2), steady MAE deg)."""
    n = n_steps or P.n_steps
    h = P.dt
    q = np.tile(P.q0, (B, 1)).astype(float)
    qd = np.tile(P.qd0, (B, 1)).astype(float)
    z0, z1, z2 = q.copy(), np.zeros_like(q), np.zeros_like(q)
    oa, ob = -P.c1 * z1, -P.c2 * z1
    tau_model = np.zeros_like(q)
    u_cmd = np.zeros_like(q)
    L3, L2 = P.L ** (1 / 3), np.sqrt(P.L)
    sum_abs, n_ss = np.zeros_like(q), 0
    qs = np.empty((n, B, 2))
    for k in range(n):
        t = k * h
        y = q
        # hybrid observer
        m11, m12, m22, Cv, G = terms(P, P.m1, P.m2, P.l1, P.l2, P.g, z0, z1, z1)
        f = solve(m11, m12, m22, tau_model - Cv - G)
        d_hat = oa + P.c1 * z1
        a = f + d_hat
        v0 = -P.l1g * L3 * spow(z0 - y, 2 / 3) + z1
        v1 = -P.l2g * L2 * spow(z1 - v0, 0.5) + z2 + a
        dz2 = -P.l3g * P.L * np.sign(z2 - (v1 - a))
        wa, wb = oa + P.c1 * z1, ob + P.c2 * z1
        innov = f + wa
        q_hat, qd_hat = z0, z1  # the estimates at t_k go to the controller
        oa, ob = oa + h * (wb - P.c1 * innov), ob - h * P.c2 * innov
        z0, z1, z2 = z0 + h * v0 + 0.5 * h * h * (z2 + a), z1 + h * v1, z2 + h * dz2
        # BLF controller
        xd, xdd, xddd = reference(P, t)
        al, al_dot = alpha_and_dot(P, q_hat, qd_hat, xd, xdd, xddd)
        z = qd_hat - al
        k2 = P.k_a ** 2
        m11, m12, m22, Ca, G0 = terms(P, P.m1, P.m2, P.l1, P.l2, P.g, q_hat, qd_hat, al)
        acc = al_dot - d_hat
        tau = (-k2 * (q_hat - xd) / np.maximum(k2 - q_hat * q_hat, 1e-6 * k2) - P.K * z + Ca + G0
               + np.stack([m11 * acc[:, 0] + m12 * acc[:, 1], m12 * acc[:, 0] + m22 * acc[:, 1]], 1))
        # actuator
        w_model = np.clip(tau, -P.tau_max, P.tau_max)
        u_cmd = deadzone_inverse(P, w_model, u_cmd)
        applied = np.clip(deadzone(P, u_cmd), -P.tau_max, P.tau_max)
        # metrics (true state at t_k)
        if t >= P.steady:
            sum_abs += np.abs(q - xd)
            n_ss += 1
        qs[k] = q
        # plant RK4
        f1 = lambda qq, vv, tt: accel_true(P, qq, vv, applied, tt)
        k1q, k1v = qd, f1(q, qd, t)
        k2q, k2v = qd + 0.5 * h * k1v, f1(q + 0.5 * h * k1q, qd + 0.5 * h * k1v, t + 0.5 * h)
        k3q, k3v = qd + 0.5 * h * k2v, f1(q + 0.5 * h * k2q, qd + 0.5 * h * k2v, t + 0.5 * h)
        k4q, k4v = qd + h * k3v, f1(q + h * k3q, qd + h * k3v, t + h)
        q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        tau_model = w_model
    mae = sum_abs / max(n_ss, 1) * 180 / np.pi
    return qs, mae
