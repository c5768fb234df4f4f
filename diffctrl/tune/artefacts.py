"""A tuning run with its artefacts, the same for ``diffctrl tune`` and a Python user:
:func:`run` opens the run folder, tunes (:func:`~diffctrl.tune.driver.tune`, checkpointed and
resumable), evaluates the start and the result on the evaluation config
(:func:`~diffctrl.tune.evaluate.evaluate`) and writes, through the folder:

* ``history.json``: per step (:data:`~diffctrl.tune.checkpoint.HISTORY_KEYS`) and the values of
  each step's recorded point, with provenance;
* ``result.json``: method, rollouts, initial and tuned values, the before / after report
  (:func:`~diffctrl.tune.evaluate.report`), provenance;
* ``tuned.toml``: the evaluation config with the tuned values (``diffctrl simulate --config``),
  unless validation would refuse it (then :attr:`TuneRun.refused` says why);
* the figures, when ``figures`` is given (the engine imports no plots: the CLI passes
  :mod:`diffctrl.plots.tune`'s).
"""
from __future__ import annotations

import dataclasses
import logging
import tomllib
from pathlib import Path
from typing import Callable, NamedTuple

from diffctrl import config as config_lib
from diffctrl import io
from diffctrl.tune.checkpoint import CHECKPOINT
from diffctrl.tune.driver import TuneResult, open_folder, tune
from diffctrl.tune.evaluate import evaluate, gains_from_params, report, tuned_config
from diffctrl.tune.problem import Problem

log = logging.getLogger(__name__)


class TuneRun(NamedTuple):
    """What :func:`run` returns: the tuner's result, the report written to ``result.json``, its
    folder, and why ``tuned.toml`` was not written (None when it was)."""

    result: TuneResult
    report: dict
    out: Path
    refused: str | None


def run(problem: Problem, out: str | Path, *, config: dict | None = None, resume: bool = False, fresh: bool = False,
        progress: bool = True, figures: Callable | None = None, callback: Callable | None = None) -> TuneRun:
    """Tune ``problem`` into the folder ``out`` and write its artefacts (module doc).

    ``config``: the validated config the problem was made from, recorded in the files (default:
    the evaluation config with the settings as its ``tune`` table); ``resume`` / ``fresh`` as
    for :func:`~diffctrl.tune.driver.tune` (a folder holding another run is refused unless
    ``fresh``); ``figures(out, problem, result, before, after)`` draws into the folder
    (``before`` / ``after``: :func:`~diffctrl.tune.evaluate.evaluate`'s results with
    trajectories); ``callback`` is the driver's per-step callback."""
    with open_folder(problem, out, resume=resume, fresh=fresh) as folder:
        path = folder.path
        if resume and not (folder.resumed and (path / CHECKPOINT).exists()):
            log.warning("nothing to resume in %s (no %s of this run): starting from step 0", path, CHECKPOINT)
        result = tune(problem, out=folder, progress=progress, callback=callback)
        if result.selected_step == 0:
            log.warning("no point the tuner reached beat the starting values on the validation scenarios%s: "
                        "the result is the starting values", " with the evaluation's loop" if result.final_check else "")
        log.info("evaluating initial and tuned gains on the evaluation config (exact observer) ...")
        before, after = evaluate(problem, [result.initial_gains, result.gains], trajectory=True)
        cfg = config if config is not None else {**problem.cfg, "tune": dataclasses.asdict(problem.settings)}
        prov = io.provenance(cfg, problem.cfg["run"]["seed"])
        rep = {**prov, "method": result.method, "grad_mode": problem.grad_mode, "n_params": problem.n_params,
               "scales": result.scales, "rollouts": result.rollouts, "skipped_steps": result.skipped,
               "backtracked_steps": result.backtracked, "selected_step": result.selected_step,
               "method_report": result.method_report, "final_check": result.final_check,
               "initial_gains": result.initial_gains, "tuned_gains": result.gains,
               "before": report(problem, before), "after": report(problem, after)}
        io.write_json(path / "history.json", {**prov, "rows": result.history.rows, "gains": result.history.gains,
                                              "scales": result.scales})
        io.write_json(path / "result.json", rep)
        header = (f"Tuned by `{prov['command']}` ({result.method}, {len(result.history.rows['step'])} steps, "
                  f"{result.rollouts} training rollouts); run it with `diffctrl simulate --config tuned.toml`.")
        text = config_lib.to_toml(tuned_config(problem, gains_from_params(problem, result.params, result.gains)), header)
        refused = refusal(text)
        if refused is None:  # a tuner never writes a tuned.toml that the project refuses
            io.write_text(path / "tuned.toml", text)
        if figures is not None:
            figures(path, problem, result, before, after)
    return TuneRun(result=result, report=rep, out=path, refused=refused)


def refusal(text: str) -> str | None:
    """Why ``diffctrl simulate --config`` would refuse this tuned config (None: it would not)."""
    try:
        config_lib.validate(tomllib.loads(text))
    except config_lib.ConfigError as exc:
        return str(exc)
    return None
