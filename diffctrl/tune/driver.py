"""The tuning loop: jitted steps, validation every ``val_every`` steps, checkpoints in a
:class:`diffctrl.io.RunFolder`, a tqdm bar, and the selection of the result."""
from __future__ import annotations

import functools
import logging
import math
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import config as config_lib
from diffctrl import io
from diffctrl.tune.checkpoint import CHECKPOINT, History, identity, load_checkpoint, save_checkpoint
from diffctrl.tune.loss import batch_loss, initial_scales
from diffctrl.tune.optim import TuneState, init_state, make_optimizer, train_step
from diffctrl.tune.problem import Problem


class TuneResult(NamedTuple):
    gains: dict  # tuned physical gains {path: list or float} (of the selected step)
    initial_gains: dict
    theta: dict  # θ of the selected step
    selected_step: int  # 0: the initial gains
    history: History
    scales: dict
    state: TuneState  # the state after the last step


def gains_report(problem: Problem, theta: dict) -> dict:
    """Physical gains as plain Python, shaped like the config fields (lists per joint)."""
    out = {}
    for p, g in problem.gains(theta).items():
        v = np.asarray(g, np.float64)
        base = config_lib.get_field(problem.cfg, p)
        out[p] = np.broadcast_to(v, (len(base),)).tolist() if isinstance(base, list) else float(v)
    return out



def open_folder(problem: Problem, out, *, resume: bool = False, fresh: bool = False) -> io.RunFolder:
    """The tuner's run folder (checked, locked; refused if it holds another run)."""
    prov = io.provenance(None, problem.cfg["run"]["seed"])
    prov.pop("config")
    return io.RunFolder.open(out, identity(problem), job="tune", resume=resume, fresh=fresh, extra=prov)


def tune(problem: Problem, *, out: str | Path | io.RunFolder | None = None, resume: bool = False,
         fresh: bool = False, progress: bool = True, callback: Callable[[int, dict], None] | None = None) -> TuneResult:
    """Run the gradient tuner; with ``out`` (a folder, or a :class:`~diffctrl.io.RunFolder`
    already open) it checkpoints to ``out/checkpoint.npz`` every ``checkpoint_every`` steps and
    ``resume=True`` continues from there exactly (a folder holding another run is refused,
    ``fresh=True`` replaces it).

    The validation loss (every ``val_every`` steps and at the end) is evaluated at the final
    smoothing ``eps_end``, so values of different steps compare; with ``select = "best_val"``
    the result is the step with the lowest one.  ``callback(step, row)`` is called after every
    step (after the checkpoint is written).
    """
    if out is None or isinstance(out, io.RunFolder):
        return _tune(problem, out, progress, callback)
    with open_folder(problem, out, resume=resume, fresh=fresh) as folder:
        return _tune(problem, folder, progress, callback)


def _tune(problem: Problem, folder: io.RunFolder | None, progress: bool, callback) -> TuneResult:
    s = problem.settings
    opt = make_optimizer(s)
    theta0 = problem.theta({p: config_lib.get_field(problem.cfg, p) for p in problem.shapes})
    state = init_state(opt, theta0)
    ckpt = folder.path / CHECKPOINT if folder is not None else None
    if folder is not None and folder.resumed and ckpt.exists():
        state, scales, history = load_checkpoint(ckpt, problem, state)
    else:
        scales, history = initial_scales(problem), History(problem)
    scales_j = {k: jnp.asarray(v, problem.dtype) for k, v in scales.items()}

    step_fn = jax.jit(functools.partial(train_step, problem, opt, scales_j))
    val_fn = jax.jit(lambda th, eps: batch_loss(problem, th, eps, scales_j, "val")[0])
    gains_fn = jax.jit(problem.gains)
    bar = None
    # the bar is a message at INFO: off under `diffctrl -q` (the diffctrl logger above INFO)
    if progress and not logging.getLogger("diffctrl").level > logging.INFO:
        from tqdm.auto import tqdm
        bar = tqdm(total=s.steps, initial=int(state.step), desc=f"tune ({problem.grad_mode})", unit="step")
    last_val = history.rows["val_loss"][-1] if history.rows["val_loss"] else math.nan
    for k in range(int(state.step), s.steps):
        t0 = time.perf_counter()
        state, info = step_fn(state)
        info = jax.device_get(info)
        step_time = time.perf_counter() - t0
        val = math.nan
        if s.val_batch and ((k + 1) % s.val_every == 0 or k + 1 == s.steps):
            val = float(val_fn(state.theta, s.eps_end))
            last_val = val
        row = dict(step=k + 1, loss=info.loss, val_loss=val, eps=info.eps, lr=info.lr, grad_norm=info.grad_norm,
                   n_ok=info.n_ok, skipped=state.skipped, backtracked=state.backtracked, step_time=step_time)
        history.append(row, jax.device_get(gains_fn(state.theta)))
        if ckpt is not None and ((k + 1) % s.checkpoint_every == 0 or k + 1 == s.steps):
            save_checkpoint(ckpt, problem, state, scales, history)
        if bar is not None:
            bar.set_postfix(loss=f"{float(info.loss):.4g}", val=f"{last_val:.4g}", step_s=f"{step_time:.2f}",
                            skipped=int(state.skipped), back=int(state.backtracked))
            bar.update(1)
        if callback is not None:
            callback(k + 1, row)
    if bar is not None:
        bar.close()
    val = np.asarray(history.rows["val_loss"], np.float64)
    theta, chosen = state.theta, s.steps
    if s.select == "best_val" and np.isfinite(val).any():
        chosen = int(np.nanargmin(val)) + 1
        theta = problem.theta({p: history.gains[p][chosen - 1] for p in problem.shapes})
    return TuneResult(gains=gains_report(problem, theta), initial_gains=gains_report(problem, theta0),
                      theta=theta, selected_step=chosen, history=history, scales=scales, state=state)

