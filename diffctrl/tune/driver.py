"""The one driver of every tuning method: steps of the method (:mod:`diffctrl.tune.methods`)
until the rollout budget is spent, validation every ``val_every`` steps, atomic checkpoints in
a :class:`diffctrl.io.RunFolder`, a tqdm bar, and the selection of the result by validation."""
from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from diffctrl import io
from diffctrl.tune.checkpoint import (CHECKPOINT, History, identity, load_checkpoint, read_scales,
                                      save_checkpoint)
from diffctrl.tune.evaluate import rows, tuned_params
from diffctrl.tune.loss import forward_batch, initial_scales, set_loss, tracking
from diffctrl.tune.methods import Method, make_method, method_class, take
from diffctrl.tune.problem import Problem, memo_jit


class TuneResult(NamedTuple):
    gains: dict  # tuned physical values {path: list or float} (of the selected step)
    initial_gains: dict
    theta: dict  # θ of the selected step
    selected_step: int  # 0: the initial values
    history: History
    scales: dict
    state: Any  # the method's state after the last step
    method: str
    rollouts: int  # training rollouts spent
    skipped: int  # gradient steps skipped (non-finite) / backtracked (0 for CMA-ES)
    backtracked: int
    method_report: dict  # method-specific counts (Method.report: e.g. the LM's Jacobians and tangent cost)
    # the validation loss of the start and of the selected point on the evaluation's loop ({}: not run,
    # the start was selected); the start is returned unless the selected point is lower
    final_check: dict
    params: Any  # the evaluation config's LoopParams with the tuned values (tuned.toml is written from it)


def gains_report(problem: Problem, theta: dict) -> dict:
    """Physical values as plain Python, shaped like the config fields (lists per joint)."""
    return {p: problem.setters["eval"].plain(p, g) for p, g in problem.gains(theta).items()}


def open_folder(problem: Problem, out, *, resume: bool = False, fresh: bool = False) -> io.RunFolder:
    """The tuner's run folder (checked, locked; refused if it holds another run)."""
    prov = io.provenance(None, problem.cfg["run"]["seed"])
    prov.pop("config")
    return io.RunFolder.open(out, identity(problem), job="tune", resume=resume, fresh=fresh, extra=prov)


def tune(problem: Problem, *, out: str | Path | io.RunFolder | None = None, resume: bool = False,
         fresh: bool = False, progress: bool = True, callback: Callable[[int, dict], None] | None = None) -> TuneResult:
    """Run the tuner of ``tune.method`` until ``tune.budget`` training rollouts are spent.

    With ``out`` (a folder, or a :class:`~diffctrl.io.RunFolder` already open) it checkpoints to
    ``out/checkpoint.npz`` every ``checkpoint_every`` steps and ``resume=True`` continues from
    there exactly (a folder holding another run is refused, ``fresh=True`` replaces it).

    Every ``val_every`` steps and at the end the method's candidates (gradient: θ; population:
    every member; CMA-ES: the mean and the best so far) are evaluated on the validation batch
    (at the final smoothing ``eps_end`` for an explicit observer); with ``select = "best_val"``
    the result is the validated point with the lowest loss, or the starting values (step 0)
    when none beats them on the same validation batch.  ``callback(step, row)`` is called
    after every step (after the checkpoint is written).
    """
    if out is None or isinstance(out, io.RunFolder):
        return _tune(problem, out, progress, callback)
    with open_folder(problem, out, resume=resume, fresh=fresh) as folder:
        return _tune(problem, folder, progress, callback)


def full_validation(problem: Problem, thetas: list[dict], scales: dict) -> list[float]:
    """The batch loss (tracking and other weighted terms, fail penalty; no limit hinge) of each θ on
    the validation scenarios, run on the evaluation's loop (its horizon, steady window and dtype),
    in the evaluation's own pass (:func:`~diffctrl.tune.evaluate.rows`: the report's evaluation of
    the same gains runs nothing again)."""
    sc = {k: jnp.asarray(scales[k], problem.dtype) for k in problem.weights}  # the limits' references are not used
    f = jax.jit(lambda m: set_loss(problem, tracking(problem, m), sc)[0])
    gains = jax.device_get([problem.gains(th) for th in thetas])
    return [float(f(r["val"])) for r in rows(problem, gains)]


def validation_width(problem: Problem, method_cls) -> int:
    """Candidates per validation batch: the method's training width where the validation set has
    the training set's size (the training program serves it: a compile saved for at most one
    generation's rollouts per validation), else the most candidates it validates at once."""
    w, n = method_cls.fitness_width(problem), method_cls.n_candidates(problem)
    same = problem.sets["val"][1].shape[0] == problem.sets["train"][1].shape[0]
    return w if same and w >= n else n


def _validator(problem: Problem, scales: dict, width: int):
    eps = problem.settings.eps_end
    sc = {k: jnp.asarray(v, problem.dtype) for k, v in scales.items()}

    def validate(cands):
        X = jax.vmap(lambda th: ravel_pytree(th)[0])(cands)
        return np.asarray(forward_batch(problem, X, eps, sc, "val", width)[0], np.float64)

    return validate


def _tune(problem: Problem, folder: io.RunFolder | None, progress: bool, callback) -> TuneResult:
    s = problem.settings
    theta0 = problem.initial_theta()
    ckpt = folder.path / CHECKPOINT if folder is not None else None
    resumed = folder is not None and folder.resumed and ckpt.exists()
    # the scales live in the checkpoint: read them first (the method is built with them)
    cls = method_class(s.method)
    width = (cls.fitness_width(problem), validation_width(problem, cls))
    scales = read_scales(ckpt) if resumed else initial_scales(problem, width)
    method: Method = make_method(problem, scales)
    state = method.init(theta0)
    if resumed:
        state, scales, history = load_checkpoint(ckpt, problem, method)
    else:
        history = History(problem)
    validate = _validator(problem, scales, width[1])
    gains_fn = memo_jit(problem, ("gains",), lambda: jax.jit(problem.gains))
    # the starting point is a candidate too: a run that only got worse returns it (step 0)
    val0 = float(validate(jax.tree.map(lambda x: jnp.asarray(x)[None], theta0))[0]) if s.val_batch else math.nan
    n = method.n_steps
    done = method.steps_done(state)
    bar = None
    # the bar is a message at INFO: off under `diffctrl -q` (the diffctrl logger above INFO)
    if progress and not logging.getLogger("diffctrl").level > logging.INFO:
        from tqdm.auto import tqdm
        bar = tqdm(total=n, initial=done, desc=f"tune ({method.name})", unit="step")
    last_val = next((v for v in reversed(history.rows["val_loss"]) if not math.isnan(v)), math.nan)
    wall0 = history.rows["wall"][-1] if history.rows["wall"] else 0.0
    val_rollouts = history.rows["val_rollouts"][-1] if history.rows["val_rollouts"] else 0.0
    t_start = time.perf_counter()
    budget = s.total_budget()
    for k in range(done, n):
        if method.finished(state) or method.rollouts_done(state) + method.next_cost(state) > budget:
            break
        t0 = time.perf_counter()
        state, info = method.step(state)
        val, point = math.nan, method.current(state)
        final = k + 1 == n or method.finished(state) or method.rollouts_done(state) + method.next_cost(state) > budget
        if s.val_batch and ((k + 1) % s.val_every == 0 or final):
            cands = method.candidates(state)
            vals = validate(cands)
            val_rollouts += vals.size * s.val_batch
            b = int(np.argmin(np.where(np.isfinite(vals), vals, np.inf)))
            val, point, last_val = float(vals[b]), take(cands, b), float(vals[b])
        step_time = time.perf_counter() - t0
        info = dict(info, rollouts=method.rollouts_done(state))
        row = dict(step=k + 1, val_rollouts=val_rollouts, wall=wall0 + time.perf_counter() - t_start,
                   val_loss=val, step_time=step_time, **info)
        history.append(row, jax.device_get(gains_fn(point)))
        if ckpt is not None and ((k + 1) % s.checkpoint_every == 0 or final):
            save_checkpoint(ckpt, problem, method, state, scales, history)
        if bar is not None:
            bar.set_postfix(loss=f"{info['loss']:.4g}", val=f"{last_val:.4g}", step_s=f"{step_time:.2f}",
                            rollouts=info["rollouts"])
            bar.update(1)
        if callback is not None:
            callback(k + 1, row)
    if bar is not None:
        bar.close()
    val = np.asarray(history.rows["val_loss"], np.float64)
    theta, chosen = method.current(state), len(val)
    if s.select == "best_val" and np.isfinite(val).any():
        chosen = int(np.nanargmin(val)) + 1
        theta = problem.theta({p: history.gains[p][chosen - 1] for p in problem.shapes})
    if s.select == "best_val" and math.isfinite(val0) and not (np.isfinite(val).any() and np.nanmin(val) < val0):
        theta, chosen = theta0, 0  # no validated point beat the start
    final = {}
    if s.select == "best_val" and s.val_batch and chosen != 0:
        # the tuning rollouts are shorter than the evaluation's: check the choice against the start
        # on the validation scenarios with the evaluation's loop, and keep the start unless it is beaten
        v0, v1 = full_validation(problem, [theta0, theta], scales)
        final = {"start": v0, "selected": v1}
        if not v1 < v0:
            theta, chosen = theta0, 0
    last = {k: int(history.rows[k][-1]) if history.rows[k] else 0 for k in ("skipped", "backtracked", "rollouts")}
    gains = gains_report(problem, theta)
    return TuneResult(gains=gains, initial_gains=gains_report(problem, theta0), params=tuned_params(problem, gains),
                      theta=theta, selected_step=chosen, history=history, scales=scales, state=state,
                      method=method.name, rollouts=last["rollouts"], skipped=last["skipped"],
                      backtracked=last["backtracked"], method_report=method.report(state), final_check=final)
