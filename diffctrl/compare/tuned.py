"""The tuned comparison behind ``diffctrl compare --tuned``: every method, the proposed one
included, tuned by the same tuner with the same settings and rollout budget on the same training
scenarios, then evaluated with its given ("paper") gains and its tuned gains on the same held-out
scenarios, on the same loop.

Config: a compare config (:mod:`diffctrl.compare`) with one more table, ``[compare.tune]``, and
per method the list of its own tuned fields; each fact is declared once::

    [compare.tune]                  # a [tune] table (diffctrl.tune), shared by every method ...
    fields = ["observer.l1", ...]   # ... tuned for every method (the state observer all share)
    methods = ["proposed", ...]     # optional: the methods compared (default: all, config order)
    steps = 20                      # ... and every [tune] key: batch, lr, weights, run, vary, ...
    [compare.tune.loop.run]         # the loop of the tuned comparison: overrides of the base case's
    dt = 2.0e-3                     # sections, for every method, paper and tuned gains alike
    [compare.nn_adaptive]
    tune_fields = ["controller.lam", "controller.gamma"]   # this method's own gains

A method's tuning problem is :func:`diffctrl.tune.make_problem` of its compare config (the base
case with ``loop`` applied, its controller and observer) plus ``tune = [compare.tune]`` with
``fields = [compare.tune] fields + tune_fields``: the scenario sets (train / val / held-out eval) are drawn from the
same spec and seed, so they are the same scenarios for every method.  Fields declared >= 0
(adaptation gains, PD gains) are tuned in log space like the > 0 ones (the tuner's default
scale for a positive value).

Folder ``OUT`` (a :class:`diffctrl.io.RunFolder` of the shared case and tuner settings):
``tune/<method>/`` is that method's tuning run (checkpoint, resumable: a killed run continues
where it stopped) and its ``evaluation.json``; ``table.md``, ``table.csv``, ``table.json`` (with
the tuned gains and provenance) are rebuilt from them on every run.
"""
from __future__ import annotations

import copy
import logging
import re
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from diffctrl import compare, config, io
from diffctrl import tune as tuning
from diffctrl.config import ConfigError
from diffctrl.tune.methods import make_method, method_class

_log = logging.getLogger(__name__)

JOB = "compare_tuned"
DEFAULT_OUT = "results/compare-tuned"
LOOP_SECTIONS = ("run", "plant", "disturbance", "noise", "actuator", "observer", "reference", "task")
TUNE_DIR = "tune"
EVALUATION = "evaluation.json"
WHERE = f"{compare.SECTION}.{compare.TUNE_TABLE}"


class TunedMethod(NamedTuple):
    method: compare.CompareMethod  # evaluated on the tuned comparison's loop
    fields: tuple[str, ...]
    problem: tuning.Problem


class Plan(NamedTuple):
    base: object  # config.Sim of the shared case (loop applied)
    methods: list[TunedMethod]
    tune_table: dict  # the shared [tune] table (without fields / methods / loop)
    loop: dict


# ----------------------------------------------------------------------------------------------
# Config.


def _field_list(value, where: str) -> list:
    """Entries as ``tune.fields`` takes them: names, or tables {field, scale, low, high}."""
    if not (isinstance(value, list) and all((isinstance(x, str) and x) or isinstance(x, dict) for x in value)):
        raise ConfigError(f"{where} must be a list of field names (\"section.key\") or "
                          f"{{field = ..., scale = ..., low = ..., high = ...}} tables, got {value!r}")
    return list(value)


def _renamed(exc: Exception, name: str) -> str:
    """A tuner's message in the compare config's names: tune.fields -> the two field lists,
    tune.<key> -> compare.tune.<key>."""
    text = str(exc).replace("tune.fields", f"{WHERE}.fields + {compare.SECTION}.{name}.tune_fields")
    return re.sub(r"(?<![\w.])tune\.", f"{WHERE}.", text)


def apply_loop(raw: dict, loop: dict) -> dict:
    """The base case with the tuned comparison's loop overrides ``{section: {key: value}}``."""
    raw = copy.deepcopy(raw)
    for sec, keys in loop.items():
        if sec not in LOOP_SECTIONS:
            raise ConfigError(f"{WHERE}.loop.{sec}: not a shared section (known: {', '.join(LOOP_SECTIONS)}; a "
                              f"method's controller is its own)")
        if not isinstance(keys, dict):
            raise ConfigError(f"{WHERE}.loop.{sec} must be a table of {sec} keys, got {keys!r}")
        raw[sec] = {**raw.get(sec, {}), **keys}
    return raw


def load(raw: dict) -> Plan:
    """Validate a compare config for ``--tuned``; every method's tuning problem is built (and so
    checked) before anything runs.  One-line ConfigError naming the field."""
    tables = raw.get(compare.SECTION)
    if not isinstance(tables, dict):
        raise ConfigError(f"[{compare.SECTION}] must hold one table per method, got {tables!r}")
    shared = tables.get(compare.TUNE_TABLE)
    if not isinstance(shared, dict):
        raise ConfigError(f"--tuned needs a [{WHERE}] table (the tuner settings shared by every method), "
                          f"got {shared!r}")
    shared = copy.deepcopy(shared)
    fields = _field_list(shared.pop("fields", []), f"{WHERE}.fields")
    wanted = shared.pop("methods", None)
    loop = shared.pop("loop", {})
    if not isinstance(loop, dict):
        raise ConfigError(f"{WHERE}.loop must be a table of sections, got {loop!r}")
    if "gains" in shared:
        raise ConfigError(f"{WHERE}.gains: use {WHERE}.fields (every method) and "
                          f"{compare.SECTION}.<method>.tune_fields (its own gains)")
    base_raw = apply_loop({k: v for k, v in raw.items() if k != compare.SECTION}, loop)
    base, methods = compare.load_methods({**base_raw, compare.SECTION: tables})
    names = [m.name for m in methods]
    if wanted is not None:
        for n in _field_list(wanted, f"{WHERE}.methods"):
            if n not in names:
                raise ConfigError(f"{WHERE}.methods: unknown method {n!r} (methods: {', '.join(names)})")
        methods = [m for m in methods if m.name in wanted]
    constraint = base.config["task"]["constraint"]
    out = []
    for m in methods:
        table = tables[m.name]
        own = _field_list(table.get("tune_fields", []), f"{compare.SECTION}.{m.name}.tune_fields")
        gains = fields + own
        if not gains:
            raise ConfigError(f"{compare.SECTION}.{m.name}.tune_fields: no field to tune for {m.name!r} "
                              f"({WHERE}.fields is empty too)")
        mraw = compare.method_raw(base_raw, table, constraint)
        mraw["tune"] = {**shared, "fields": gains}
        try:
            cfg = config.validate(mraw, extra_sections=("tune",))
            problem = tuning.make_problem(cfg)
            s = problem.settings
            if s.total_budget() < method_class(s.method).step_cost(problem):
                make_method(problem, {})  # the budget's one-line error, before anything runs (renamed below)
        except ConfigError as exc:
            raise ConfigError(f"{compare.SECTION}.{m.name}: {_renamed(exc, m.name)}") from None
        out.append(TunedMethod(m, tuple(problem.settings.paths), problem))
    return Plan(base, out, shared, loop)


def enable_float64_if_asked(raw: dict) -> None:
    """Turn on jax_enable_x64 when the shared tuner's rollouts ask for float64 (``[compare.tune.run]
    dtype``) or the loop does, as ``diffctrl tune`` does: before any array is made."""
    tables = raw.get(compare.SECTION)
    shared = tables.get(compare.TUNE_TABLE) if isinstance(tables, dict) else None
    if not isinstance(shared, dict):
        return
    runs = [shared.get("run"), (shared.get("loop") or {}).get("run") if isinstance(shared.get("loop"), dict) else None]
    if any(isinstance(r, dict) and r.get("dtype") == "float64" for r in runs):
        jax.config.update("jax_enable_x64", True)


def identity(plan: Plan) -> dict:
    """What a tuned-compare folder is for: the shared case on its loop and the tuner settings
    (each method's own config is checked by its tuning run's folder)."""
    return {**compare.identity(plan.base), "tune": plan.tune_table}


# ----------------------------------------------------------------------------------------------
# Running (each method resumable in its own folder).


def summarize(problem: tuning.Problem, res: dict) -> dict:
    """:func:`diffctrl.tune.report` of one evaluation plus the steady chatter over the held-out
    scenarios that finished ok (mean and max)."""
    rep = tuning.report(problem, res)
    if "held_out" in res:
        h = {k: np.asarray(v) for k, v in res["held_out"].items()}
        ok = h["status"] == 0
        ch = h["chatter_steady"][ok]
        rep["held_out"]["chatter_steady_mean"] = float(ch.mean()) if ch.size else None
        rep["held_out"]["chatter_steady_max"] = float(ch.max()) if ch.size else None
    return io.to_jsonable(rep)


def run_method(folder_path: Path, tm: TunedMethod, *, progress: bool, log, callback=None) -> dict:
    """Tune one method in ``folder_path`` (continuing a checkpoint there), evaluate its initial
    and tuned gains on the held-out scenarios (reused when already stored for these gains)."""
    problem = tm.problem
    with tuning.open_folder(problem, folder_path, resume=True) as folder:
        if folder.resumed:
            log(f"compare --tuned: {tm.method.name}: continuing the tuning run in {folder.path}")
        cb = None if callback is None else (lambda step, row: callback(tm.method.name, step, row))
        result = tuning.tune(problem, out=folder, progress=progress, callback=cb)
        # the "paper" column runs the config's own values (not exp(log(g)) rounded in the tuner's dtype)
        initial = {p: config.get_field(problem.cfg, p) for p in problem.shapes}
        fp = io.fingerprint({"tune": tuning.fingerprint(problem), "initial": initial, "tuned": result.gains})
        path = folder.path / EVALUATION
        if path.exists():
            stored = io.read_json(path, remedy="it is recomputed if removed")
            if isinstance(stored, dict) and stored.get("fingerprint") == fp:
                return stored
        log(f"compare --tuned: {tm.method.name}: evaluating the initial and tuned gains on "
            f"{problem.settings.eval_batch} held-out scenarios")
        before, after = tuning.evaluate(problem, [initial, result.gains], trajectory=True)
        rows = result.history.rows
        s = problem.settings
        n_val = len([v for v in rows["val_loss"] if np.isfinite(v)])
        ev = {"fingerprint": fp, "fields": list(tm.fields), "initial_gains": initial,
              "tuned_gains": result.gains, "selected_step": result.selected_step,
              "budget": {"steps": s.steps, "train_rollouts": s.steps * s.batch,
                         "val_rollouts": n_val * s.val_batch, "tune_wall_s": float(np.nansum(rows["step_time"]))},
              "skipped_steps": int(result.skipped), "backtracked_steps": int(result.backtracked),
              "paper": summarize(problem, before), "tuned": summarize(problem, after)}
        io.write_json(path, ev)
        return io.to_jsonable(ev)


class Report(NamedTuple):
    markdown: str
    files: list


def compare_tuned(raw: dict, out, *, fresh: bool = False, config_file=None, progress: bool = True,
                  log=None, callback: Callable[[str, int, dict], None] | None = None) -> Report:
    """Validate, tune every method (resuming what ``out`` holds), evaluate, and write table.md,
    table.csv and table.json.  ``callback(method, step, row)`` after every tuning step."""
    from diffctrl.compare import table as tables

    log = log or _log.info
    plan = load(raw)
    prov = io.provenance(None, plan.base.seed)
    prov.pop("config")
    with io.RunFolder.open(out, identity(plan), job=JOB, resume=True, fresh=fresh, extra=prov) as folder:
        evals = {}
        for tm in plan.methods:
            log(f"compare --tuned: {tm.method.name}: tuning {', '.join(tm.fields)}")
            evals[tm.method.name] = run_method(folder.path / TUNE_DIR / tm.method.name, tm, progress=progress,
                                               log=log, callback=callback)
        rows = tables.rows(plan, evals)
        md = tables.markdown(plan, rows)
        io.write_text(folder.path / "table.md", md)
        io.write_text(folder.path / "table.csv", tables.csv_text(rows, len(plan.base.config["task"]["constraint"])))
        io.write_json(folder.path / "table.json", {
            "rows": rows, "reference_method": plan.methods[0].method.name, "loop": plan.loop,
            "tune": plan.tune_table, "evaluations": evals,
            "provenance": io.provenance(plan.base.config, plan.base.seed,
                                        config_file=None if config_file is None else str(config_file),
                                        methods={tm.method.name: tm.problem.cfg for tm in plan.methods}),
        })
    return Report(md, ["table.md", "table.csv", "table.json"])
