"""The loss of the tuner (forward only, or with its gradient by forward or reverse mode).

ℓ of one rollout = Σ_m w_m · metric_m / scale_m over the metrics of :mod:`diffctrl.metrics`
(and rmse_steady = sqrt(mse_steady)).  The batch loss (:func:`aggregate`, ``tune.aggregate``):

* ``mean``: the mean of ℓ over ok rollouts plus ``fail_penalty`` times the failed fraction;
* ``cvar``: the conditional value at risk of the ok rollouts, the mean of their worst
  ``cvar_alpha`` fraction (the boundary rollout weighed by the fractional part, as in
  Rockafellar-Uryasev), plus ``fail_penalty`` times the failed fraction (:func:`cvar`).  A tuner
  on it improves the bad scenarios, not the mean of the good ones.

Failed rollouts carry no gradient either way: the gradient is Σ_i (∂loss/∂ℓ_i) ∇ℓ_i over the ok
rollouts, with the weights ∂loss/∂ℓ_i of :func:`aggregate` (1/n_ok for the mean; 1/m, the
fractional weight or 0 by rank for the CVaR).

Limits (``[tune.limits]``, metric = ratio): each rollout's ℓ gets the hinge
``limit_penalty`` · Σ_metric Σ_joint max(0, metric / (ratio · reference) − 1) (:func:`limit_hinge`),
zero while the metric is at or below ratio × its reference.  The reference is taken at the
starting values on the same scenario set (training for the tuner, validation for the selection):
the set's max over its ok rollouts (``tune.limit_ref = "batch"``; then the hinge is zero for every
rollout iff the set's max is within the limit, the statistic the report gives for
``tau_cmd_peak_steady``) or each rollout's own value (``"rollout"``).  The references live with
the loss scales under :func:`limit_key` (arrays (B, joints)), computed by :func:`initial_scales`.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from diffctrl import core, stability
from diffctrl.metrics import RAD2DEG
from diffctrl.numerics import global_norm
from diffctrl.tune.problem import Problem, memo_jit
from diffctrl.tune.settings import EPS_FLOOR, LOSS_METRICS, REPORTED


def smoothing(problem: Problem, theta: dict, eps):
    """The observer time scale used: eps, floored at EPS_FLOOR·dt·max(l_i) for stability."""
    g, cfg = problem.gains(theta), problem.cfg_train
    ls = [jnp.max(jnp.asarray(g.get(f"observer.{k}", cfg["observer"][k]))) for k in ("l1", "l2", "l3")]
    run = cfg["run"]
    return jnp.maximum(eps, EPS_FLOOR * run["dt"] * run["sample_every"] * jnp.max(jnp.stack(ls)))


def _values(problem: Problem, theta: dict, eps) -> dict:
    """The config fields one tuning rollout sets: tuned gains and observer.eps (the output
    constraint follows a tuned k_a through the config's task.follow_k_a)."""
    return dict(problem.gains(theta), **{"observer.eps": smoothing(problem, theta, eps)})


def limit_key(metric: str, which: str) -> str:
    """The key, among the loss scales, of a limit's reference on a scenario set (train / val)."""
    return f"limit/{metric}/{which}"


def limit_hinge(value, ref, ratio: float):
    """Σ over joints of max(0, value / (ratio · ref) − 1): zero at or below the limit, the
    relative excess above it.  A reference that is not finite and > 0 sets no limit."""
    good = jnp.isfinite(ref) & (ref > 0)
    bound = ratio * jnp.where(good, ref, 1.0)
    return jnp.sum(jnp.where(good, jnp.maximum(value / bound - 1.0, 0.0), 0.0))


SLOW_RATE_FLOOR = 1e-3  # 1/s: slow_time_steady's ceiling (1000 s) where the loop is neutral or unstable


def slow_time_steady(loop: core.Loop, params: core.LoopParams, key):
    """1 / max(−λ, SLOW_RATE_FLOOR) (s), λ the largest finite-time Lyapunov exponent of the
    steady window (:func:`diffctrl.stability.lyapunov_exponent`): the slowest mode's time
    constant along the trajectory.  NaN when the run diverges."""
    start = loop.config.steady_step
    lam = stability.lyapunov_exponent(loop, params, start, loop.config.n_steps - start, key=key)
    return 1.0 / jnp.maximum(-lam, SLOW_RATE_FLOOR)


def _wants(problem: Problem, metric: str) -> bool:
    return metric in problem.weights or metric in dict(problem.settings.limits)


def tracking(problem: Problem, metrics: dict) -> dict:
    """The rollout's metrics with the tracking terms of the loss: ``rmse_steady`` = sqrt(mse_steady)
    (rad; pooled over the joints), or with ``tune.normalize = "joint"`` ``mse_steady`` and
    ``rmse_steady`` per joint, (n,), so that each joint is scaled by its own start value."""
    if problem.settings.normalize == "joint":
        mse = (metrics["rmse_steady_deg"] / RAD2DEG) ** 2
        return dict(metrics, mse_steady=mse, rmse_steady=jnp.sqrt(mse))
    return dict(metrics, rmse_steady=jnp.sqrt(metrics["mse_steady"]))


def _term(weight: float, value, scale):
    """One weighted, scaled loss term: a per-joint metric's mean over joints over a scalar scale,
    or (``tune.normalize = "joint"``) the joints' mean of value / scale with a per-joint scale."""
    if jnp.ndim(scale) == 0:
        return weight * jnp.mean(value) / scale
    return weight * jnp.mean(value / scale)


def run_scenario(problem: Problem, loop: core.Loop, theta: dict, eps, scenario: dict, key, trajectory: bool = False):
    """One tuning rollout at θ on one scenario: its metrics (with the loss's tracking terms and,
    when the loss reads it, slow_time_steady) and its trajectory (None unless ``trajectory``)."""
    params = problem.setters["train"].params({**scenario, **_values(problem, theta, eps)})
    res = core.rollout(loop, params, key, trajectory=trajectory)
    m = tracking(problem, res.metrics)
    # the margin costs a second scan: only when the loss reads it (else NaN, never read)
    m["slow_time_steady"] = (slow_time_steady(loop, params, key) if _wants(problem, "slow_time_steady")
                             else jnp.full((), jnp.nan, m["mse_steady"].dtype))
    return m, res.trajectory


def loss_terms(problem: Problem, m: dict, scales: dict, refs: dict | None) -> dict:
    """The rollout's loss terms {metric: w·metric/scale (per-joint metrics: their mean over joints)}
    and, with ``refs``, {"limit/<metric>": limit_penalty·hinge}; ℓ is their sum."""
    out = {name: _term(w, m[name], scales[name]) for name, w in problem.weights.items()}
    if refs is not None:
        s = problem.settings
        out.update({f"limit/{name}": s.limit_penalty * limit_hinge(m[name], refs[name], r) for name, r in s.limits})
    return out


def rollout_loss(problem: Problem, loop: core.Loop, theta: dict, eps, scenario: dict, key, scales: dict,
                 refs: dict | None = None):
    """ℓ of one tuning rollout; returns (ℓ, (ℓ, ok, metrics)) (the aux form suits jacfwd too).

    ``refs``: {metric: this rollout's reference (joints,)} of ``tune.limits`` (None: no hinge,
    as for the initial scales)."""
    m, _ = run_scenario(problem, loop, theta, eps, scenario, key)
    loss, ok = rollout_value(problem, m, scales, refs)
    return loss, (loss, ok, {k: m[k] for k in LOSS_METRICS + REPORTED})


def rollout_value(problem: Problem, m: dict, scales: dict, refs: dict | None = None):
    """(ℓ, ok) of one rollout's loss metrics: ℓ the sum of :func:`loss_terms`, ok its status ok
    and ℓ finite."""
    loss = sum(loss_terms(problem, m, scales, refs).values())
    return loss, (m["status"] == 0) & jnp.isfinite(loss)


# The tracking terms that are sums of squared errors over the steady window (the residual
# vector of tune.method = "lm", diffctrl.tune.lm); every other term enters as one residual per
# rollout, its square root.
TRACKING = ("rmse_steady", "mse_steady")


def rollout_residuals(problem: Problem, loop: core.Loop, theta: dict, eps, scenario: dict, key, scales: dict,
                      refs: dict | None = None):
    """The pieces of one rollout's least-squares form (:mod:`diffctrl.tune.lm`), all functions of θ:
    ``e``, the tracking errors q − x_d of the steady window every ``loop.config.save_every``
    steps (flat, rad), and ``terms``, the loss terms of :func:`loss_terms` other than the tracking
    ones (a vector in a fixed order).  Returns ((e, terms), (ℓ, ok, rmse_steady))."""
    m, traj = run_scenario(problem, loop, theta, eps, scenario, key, trajectory=True)
    parts = loss_terms(problem, m, scales, refs)
    cfg = loop.config
    first = -(-cfg.steady_step // cfg.save_every)  # the first record at or after the window's start
    e = (traj.q - traj.xd)[first:].reshape(-1)
    others = [v for k, v in parts.items() if k not in TRACKING]
    terms = jnp.stack(others) if others else jnp.zeros((0,), e.dtype)
    loss = sum(parts.values())
    ok = (m["status"] == 0) & jnp.isfinite(loss)
    return (e, terms), (loss, ok, m["rmse_steady"])


def combine(problem: Problem, losses, ok):
    """The batch loss of per-rollout losses (failed ones carry no value): ``tune.aggregate``."""
    s = problem.settings
    if s.aggregate == "cvar":
        return cvar(losses, ok, s.cvar_alpha, s.fail_penalty)
    n_ok = jnp.sum(ok)
    mean_ok = jnp.sum(jnp.where(ok, losses, 0.0)) / jnp.maximum(n_ok, 1)
    return mean_ok + s.fail_penalty * (1.0 - n_ok / ok.shape[0])


def cvar(losses, ok, alpha: float, fail_penalty: float):
    """Mean of the worst ``alpha`` fraction of the ok rollouts plus ``fail_penalty`` x the failed
    fraction (a failed rollout's own loss, maybe NaN, is never read).  With m = alpha n_ok and
    the ok losses sorted worst first, the tail mean is Σ_j min(1, max(0, m - j)) ℓ_(j) / m (j from
    0; the boundary rollout weighed by the fractional part of m, so the value is continuous in
    alpha); alpha = 1 is the ``mean`` aggregate.

    The failures are a separate term, not members of the tail: a tail made of failures alone (as
    many failed rollouts as alpha B) carries no gradient, and the tuner stalls (measured on the
    sweep envelope: 10 of 32 failed with the paper's gains, alpha = 0.25, 60 steps without a move).
    """
    n = ok.shape[0]
    n_ok = jnp.sum(ok)
    order = jnp.argsort(-jnp.where(ok, losses, -jnp.inf))  # worst ok first, failures last
    v = jnp.where(ok, losses, 0.0)[order]
    m = alpha * n_ok.astype(v.dtype)
    w = jnp.clip(m - jnp.arange(n, dtype=v.dtype), 0.0, 1.0)
    tail = jnp.where(m > 0, jnp.sum(w * v) / jnp.maximum(m, 1e-30), 0.0)
    return tail + fail_penalty * (1.0 - n_ok / n)


def aggregate(problem: Problem, losses, ok):
    """(batch loss, weights ∂loss/∂ℓ_i): 0 for failed rollouts, so their gradients are never read."""
    value, w = jax.value_and_grad(lambda l: combine(problem, l, ok))(losses)
    return value, jnp.where(ok, w, 0.0)


def limit_refs(problem: Problem, scales: dict, which: str):
    """{metric: reference (B, joints)} of ``tune.limits`` on a set, or None (no limits, or the
    scales of :func:`initial_scales`' own pass, which has none yet)."""
    names = [name for name, _ in problem.settings.limits]
    if not names or limit_key(names[0], which) not in scales:
        return None
    return {name: scales[limit_key(name, which)] for name in names}


def batch_loss(problem: Problem, theta: dict, eps, scales: dict, which: str = "train"):
    """Batch loss of a scenario set (forward only); returns (loss, (ok, metrics))."""
    vals, keys = problem.sets[which]
    refs = limit_refs(problem, scales, which)
    f = lambda v, k, r: rollout_loss(problem, problem.loop_forward, theta, eps, v, k, scales, r)[1]
    losses, ok, m = jax.vmap(f)(vals, keys, refs)
    return combine(problem, losses, ok), (ok, m)


def set_loss(problem: Problem, m: dict, scales: dict, refs=None):
    """(batch loss, ok (B,)) of one candidate's loss metrics on a set ({metric: (B, ...)}), as
    :func:`batch_loss` forms them from the same metrics."""
    losses, ok = jax.vmap(lambda mr, r: rollout_value(problem, mr, scales, r))(m, refs)
    return combine(problem, losses, ok), ok


def set_loss_program(problem: Problem):
    """Jitted (metrics {metric: (C, B, ...)}, scales, refs) -> (batch loss (C,), ok (C, B)):
    :func:`set_loss` of C candidates (cheap: no scan); one per problem object."""
    return memo_jit(problem, ("set_loss",),
                    lambda: jax.jit(jax.vmap(functools.partial(set_loss, problem), in_axes=(0, None, None))))


def metrics_program(problem: Problem):
    """The tuner's one forward program: jitted (X (C, dim) flat θ, eps, vals, keys) -> the loss
    metrics {metric: (C, B, ...)} of C candidates on a scenario set (B scenario values and rollout
    keys), on the tuning rollouts' loop.  The set and eps are arguments and the loss scales do not
    enter, so the loss scales' pass, every CMA-ES generation or LM trial batch and the validation
    run through the same compiled program wherever their shapes agree (:func:`forward_batch`).
    One per problem object (:func:`~diffctrl.tune.problem.memo`)."""
    def make():
        _, unravel = ravel_pytree(problem.initial_theta())
        names = LOSS_METRICS + REPORTED

        def one(x, eps, vals, keys):
            def f(v, k):
                m, _ = run_scenario(problem, problem.loop_forward, unravel(x), eps, v, k)
                return {n: m[n] for n in names}
            return jax.vmap(f)(vals, keys)

        return jax.jit(jax.vmap(one, in_axes=(0, None, None, None)))

    return memo_jit(problem, ("metrics",), make)


def forward_batch(problem: Problem, X, eps, scales: dict, which: str, width: int = 0):
    """C candidates X (C, dim, flat θ) on scenario set ``which``, forward only, as one batch of
    :func:`metrics_program`, padded with copies of X[0] to ``width`` rows (a program of that width
    compiled before serves it; padding costs rollouts, not a compile).  Returns NumPy
    (batch loss (C,), n_ok (C,), ok (C, B), metrics {metric: (C, B, ...)}) of the C rows."""
    vals, keys = problem.sets[which]
    X = jnp.asarray(X, problem.dtype)
    n = X.shape[0]
    if width > n:
        X = jnp.concatenate([X, jnp.broadcast_to(X[:1], (width - n,) + X.shape[1:])])
    m = metrics_program(problem)(X, jnp.asarray(eps, problem.dtype), vals, keys)
    loss, ok = set_loss_program(problem)(m, scales, limit_refs(problem, scales, which))
    loss, ok, m = jax.device_get((loss, ok, m))
    ok = np.asarray(ok)[:n]
    return np.asarray(loss)[:n], ok.sum(axis=1), ok, {k: np.asarray(v)[:n] for k, v in m.items()}


def value_and_grad(problem: Problem, theta: dict, eps, scales: dict, mode: str | None = None):
    """Training-batch loss and its gradient in θ, by forward or reverse mode.

    Per-rollout gradients of failed rollouts are dropped by value (``where`` on the gradient,
    not inside the differentiated function), so NaNs in them never reach the average.  A rollout
    whose loss is finite but whose gradient is not (it is about to diverge) counts as failed.
    Returns (loss, grad, (ok, metrics)).
    """
    mode = mode or problem.grad_mode
    vals, keys = problem.sets["train"]
    refs = limit_refs(problem, scales, "train")
    if mode == "reverse":
        def one(v, k, r):
            f = lambda th: rollout_loss(problem, problem.loop_reverse, th, eps, v, k, scales, r)
            (_, aux), g = jax.value_and_grad(f, has_aux=True)(theta)
            return g, aux
    elif mode == "forward":
        def one(v, k, r):
            f = lambda th: rollout_loss(problem, problem.loop_forward, th, eps, v, k, scales, r)
            return jax.jacfwd(f, has_aux=True)(theta)
    else:
        raise ValueError(f"grad mode must be forward or reverse, got {mode!r}")
    grads, (losses, ok, m) = jax.vmap(one)(vals, keys, refs)
    finite_g = [jnp.all(jnp.isfinite(g.reshape(g.shape[0], -1)), axis=1) for g in jax.tree.leaves(grads)]
    ok = ok & jnp.all(jnp.stack(finite_g), axis=0)  # a rollout with a non-finite gradient failed too
    value, w = aggregate(problem, losses, ok)
    col = lambda x, g: x.reshape((-1,) + (1,) * (g.ndim - 1))
    grads = jax.tree.map(lambda g: jnp.where(col(ok, g), g, 0.0), grads)  # mask first: 0 * NaN is NaN
    c = problem.settings.rollout_clip
    if c > 0:  # each rollout's gradient to global norm <= c (a rollout near divergence has ~1e27)
        norm = global_norm(grads, axis0=True)  # scaled first: sum(g^2) is inf in float32 above ~1e19
        grads = jax.tree.map(lambda g: g * col(jnp.minimum(1.0, c / jnp.maximum(norm, 1e-30)), g), grads)
    grad = jax.tree.map(lambda g: jnp.sum(col(w, g) * g, axis=0), grads)
    return value, grad, (ok, m)


def initial_scales(problem: Problem, widths: tuple[int, int] = (1, 1)) -> dict:
    """Per-metric normalisation: batch mean over ok rollouts at the initial gains and eps_start
    (1 where that mean is zero or undefined, e.g. no saturation at the start; with
    ``tune.normalize = "joint"`` a per-joint metric's mean per joint, an array (n,)); with
    ``tune.limits``, each limit's references on the training and validation sets
    (:func:`limit_references`, arrays under :func:`limit_key`).  ``widths``: the rows of the
    forward batches on the training and validation sets (:func:`forward_batch`; the method's, so
    that this pass compiles nothing the run does not compile anyway)."""
    s = problem.settings
    x0 = ravel_pytree(problem.initial_theta())[0][None]
    ones = {k: jnp.ones((), problem.dtype) for k in problem.weights}

    def start(which, eps, width):  # (ok (B,), metrics) of the starting values on a set
        _, _, ok, m = forward_batch(problem, x0, eps, ones, which, width)
        return ok[0], {k: v[0] for k, v in m.items()}

    ok, m = start("train", s.eps_start, widths[0])
    out = {}
    for k in problem.weights:
        v = np.asarray(m[k], np.float64)[ok]
        if s.normalize == "joint" and v.ndim == 2:  # a per-joint metric: each joint's own mean
            mean = v.mean(axis=0) if v.shape[0] else np.zeros(v.shape[1])
            out[k] = np.where(np.isfinite(mean) & (mean > 0), mean, 1.0)
            continue
        mean = float(v.mean()) if v.size else 0.0
        out[k] = mean if (math.isfinite(mean) and mean > 0) else 1.0
    for which, width in (("train", widths[0]), ("val", widths[1])):
        if not s.limits or not problem.sets[which][1].shape[0]:
            continue
        if which != "train":  # the references are taken where the loss is used: the validation at eps_end
            ok, m = start(which, s.eps_end, width)
        for name, _ in s.limits:
            out[limit_key(name, which)] = limit_references(np.asarray(m[name]), np.asarray(ok), s.limit_ref)
    return out


def limit_references(values, ok, how: str) -> np.ndarray:
    """References (B, joints) of a limit from a set's values (B,) or (B, joints) at the starting
    values: ``batch``, the max over the ok rollouts for every rollout; ``rollout``, each ok
    rollout's own value (a failed rollout: the batch max).  No ok rollout: inf (no limit)."""
    v = np.asarray(values, np.float64)
    v = v.reshape(v.shape[0], -1)
    ok = np.asarray(ok, bool)
    top = v[ok].max(axis=0) if ok.any() else np.full(v.shape[1], np.inf)
    if how == "batch":
        return np.broadcast_to(top, v.shape).copy()
    return np.where(ok[:, None] & np.isfinite(v), v, top)
