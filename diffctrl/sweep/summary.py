"""NumPy statistics of a sweep's rows: per-column statistics, influence of the parameters,
ranking, worst cases, and the summary.json payload."""
from __future__ import annotations

import numpy as np

from diffctrl import io, metrics as metrics_lib
from diffctrl.sweep.spec import QUANTILES, SATURATION_LEVELS, Sweep


def columns(data: dict, prefix: str) -> dict[str, np.ndarray]:
    """Split the (n, ...) arrays under ``prefix`` into named 1-D columns: ``name``, or ``name[j]``
    for joint j counted from 1, as in every table and figure of diffctrl (``mae_deg[1]`` is
    joint 1, the array's column 0)."""
    out = {}
    for key, v in data.items():
        if not key.startswith(prefix):
            continue
        name = key[len(prefix):]
        v = np.asarray(v)
        if v.ndim == 1:
            out[name] = v
        else:
            for j in range(v.shape[1]):
                out[f"{name}[{j + 1}]"] = v[:, j]
    return out


def stats(x: np.ndarray) -> dict:
    """mean, std, min/max with their rollout indices, quantiles; non-finite values counted."""
    x = np.asarray(x, np.float64)
    ok = np.isfinite(x)
    out = {"n_finite": int(ok.sum()), "n_nonfinite": int((~ok).sum())}
    if not ok.any():
        return out
    v, idx = x[ok], np.flatnonzero(ok)
    out.update(mean=float(v.mean()), std=float(v.std()), min=float(v.min()), argmin=int(idx[v.argmin()]),
               max=float(v.max()), argmax=int(idx[v.argmax()]))
    out.update({f"q{round(100 * q):02d}": float(y) for q, y in zip(QUANTILES, np.quantile(v, QUANTILES))})
    return out


def influence(x: np.ndarray, y: np.ndarray, bins: int = 10) -> dict:
    """How much parameter column ``x`` drives ``y`` (+inf allowed: a failure ranks worst).

    ``spearman``: rank correlation (monotone effects, with their sign), ``scipy.stats.spearmanr``
    (ties share their mean rank).  ``eta2``: correlation ratio of the ranks of y over the
    ``bins`` quantile bins of x, Var(E[rank y | bin]) / Var(rank y) = SS_between / SS_total of a
    one-way ANOVA of the ranks (``scipy.stats.rankdata``), which also catches non-monotone effects
    (bias ~ (bins - 1) / n); computed from the sums directly, as ``scipy.stats.f_oneway``'s F is
    undefined for bins of one row.  None where undefined (fewer than 3 rows, or a constant column).
    """
    from scipy import stats as sps

    ok = ~np.isnan(x) & ~np.isnan(y)
    if ok.sum() < 3:
        return {"spearman": None, "eta2": None}
    xo, yo = x[ok], y[ok]
    if np.all(xo == xo[0]) or np.all(yo == yo[0]):
        return {"spearman": None, "eta2": None}
    rho = sps.spearmanr(xo, yo).statistic
    rx, ry = sps.rankdata(xo) - 1.0, sps.rankdata(yo) - 1.0  # ranks 0..n-1
    dy = ry - ry.mean()
    b = np.minimum((rx * bins / len(rx)).astype(int), bins - 1)
    counts = np.bincount(b, minlength=bins)
    means = np.bincount(b, weights=dy, minlength=bins) / np.maximum(counts, 1)
    eta2 = np.sum(counts * means ** 2) / np.sum(dy ** 2)
    return {"spearman": float(rho), "eta2": float(eta2)}


def rank_values(data: dict, rank_by: str) -> np.ndarray:
    """The ranking metric per rollout: max over joints; non-finite rollouts rank worst (+inf)."""
    v = np.asarray(data[f"metric/{rank_by}"], np.float64)
    v = v.reshape(len(v), -1).max(axis=1)
    nonfinite = data["metric/status"] == metrics_lib.STATUS_NONFINITE
    return np.where(nonfinite | ~np.isfinite(v), np.inf, v)


def worst_indices(data: dict, rank_by: str, k: int) -> np.ndarray:
    """The k worst rollouts that finished finite (largest ranking value first, ties by index)."""
    v = rank_values(data, rank_by)
    order = np.lexsort((data["index"], -v))
    return order[np.isfinite(v[order])][:k]


def summarize(sw: Sweep, data: dict) -> dict:
    """summary.json: status and saturation counts, statistics, influence, worst cases.

    ``worst`` are the worst rollouts that stayed finite (the non-finite ones are counted and
    their first indices listed under ``failures``)."""
    opts = sw.options
    n = len(data["index"])
    status = data["metric/status"]
    counts = {name: int(np.sum(status == s)) for s, name in metrics_lib.STATUS_NAMES.items()}
    sat = np.asarray(data["metric/sat_frac"]).reshape(n, -1).max(axis=1)
    rank = rank_values(data, opts["rank_by"])
    params = columns(data, "param/")
    infl = {k: influence(v, rank) for k, v in params.items()}
    order = sorted(infl, key=lambda k: -(infl[k]["eta2"] if infl[k]["eta2"] is not None else -1.0))
    worst = []
    for i in worst_indices(data, opts["rank_by"], opts["worst"]):
        worst.append({"index": int(data["index"][i]), opts["rank_by"] + "_max": float(rank[i]),
                      "status": metrics_lib.STATUS_NAMES[int(status[i])],
                      "params": {k[6:]: data[k][i] for k in data if k.startswith("param/")},
                      "metrics": {k[7:]: data[k][i] for k in data if k.startswith("metric/") and k != "metric/status"}})
    examples = {name: data["index"][status == s][:opts["worst"]] for s, name in metrics_lib.STATUS_NAMES.items()
                if s != metrics_lib.STATUS_OK}
    onset = np.asarray(data.get("metric/first_nonfinite_t", np.full(n, np.nan)), float).reshape(n)
    diverged = {"n": int(np.sum(np.isfinite(onset))), "earliest_t": None, "rollout": None}
    if diverged["n"]:
        i = int(np.nanargmin(onset))
        diverged.update(earliest_t=float(onset[i]), rollout=int(data["index"][i]))
    return {
        "n": n,
        "seed": sw.sim.seed,
        "diverged": diverged,  # rollouts whose state went non-finite, and the earliest onset
        "fingerprint": sw.fingerprint,
        "status": counts,
        "failures": {"non-finite": counts["non-finite"], "barrier breached": counts["barrier breached"],
                     "fraction": (n - counts["ok"]) / n, "first_indices": examples,
                     # per failure status and all together: count, rate, exact 95 % interval
                     "rates": {**{name: metrics_lib.failure_rate(counts[name], n) for name in counts if name != "ok"},
                               "any": metrics_lib.failure_rate(n - counts["ok"], n)}},
        "exceedance": {"on": f"max over joints of {opts['rank_by']} (non-finite rollouts exceed every level)",
                       "rollouts_over": {f"{lvl:g}": int(np.sum(rank > lvl)) for lvl in opts["levels"]},
                       "rates_over": {f"{lvl:g}": metrics_lib.failure_rate(int(np.sum(rank > lvl)), n)
                                      for lvl in opts["levels"]}},
        "saturation": {"rollouts_saturated_over": {f"{lvl:g}": int(np.sum(sat > lvl)) for lvl in SATURATION_LEVELS},
                       "max_joint_sat_frac": stats(sat)},
        "metrics": {k: stats(v) for k, v in columns(data, "metric/").items() if k != "status"},
        "params": {k: stats(v) for k, v in params.items()},
        "influence": {"on": f"max over joints of {opts['rank_by']} (non-finite rollouts rank worst)",
                      "by_param": {k: infl[k] for k in order}},
        "worst": worst,
        "provenance": io.provenance(sw.sim.config, sw.sim.seed),
    }

