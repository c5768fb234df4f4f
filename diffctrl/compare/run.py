"""The comparison library behind ``diffctrl compare``: the proposed controller against the
baselines on one case (the paper's Table 3 and Figures 7–8 by default).

A compare config is a full config (the base case: plant, disturbance, actuator, reference, the
proposed controller and its observer) plus one ``[compare.<name>]`` table per method, in the
order they are run and tabulated::

    [compare.nn_adaptive]
    label = "NN adaptive (RBF)"          # required
    paper_mae_deg = [0.2144, 2.1308]     # optional: the paper's Table 3 row
    observer = { use_ndo = false }       # optional: keys override the base [observer]
    [compare.nn_adaptive.controller]     # optional: replaces the base [controller]
    kind = "nn_adaptive"
    gamma = 3000.0

``[compare.tune]`` (the tuner shared by all methods) and a method's ``tune_fields`` are read
only by ``diffctrl compare --tuned`` (:mod:`diffctrl.compare.tuned`).

Methods may change only their controller and observer; run, plant, disturbance, noise, actuator,
reference and task are the base case's for every method, so all of them meet the same plant,
actuator nonlinearities, disturbance, trajectory and constraint (task.constraint defaults to the
base controller's k_a).  ``--set compare.<name>.controller.<key>=VALUE`` changes a gain.

Methods whose controller and observer differ only in float values share one compiled loop and run
as one vmapped batch (floats are parameters; ints, bools and strings change the code path).
Each method's rollout is stored in ``OUT/runs/<name>.npz`` with a fingerprint of its config: a
rerun reuses finished methods (a damaged file is recomputed), and refuses a file written by a
different config (``--fresh`` recomputes).  The folder is a :class:`diffctrl.io.RunFolder` whose
identity is the shared case (everything but the methods' controllers and observers).  The tables
are always rebuilt from those files.  :func:`compare` draws nothing: its :class:`Report` carries
the trajectories Figures 7-8 need, and ``diffctrl compare`` draws them
(:func:`diffctrl.jobs.compare.figures`, passed as ``figures=``: drawn while the folder is held).
"""
from __future__ import annotations

import copy
import csv
import importlib.resources
import io as _io
import json
import logging
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import config, core, io, memory, runner
from diffctrl.config import ConfigError
from diffctrl.errors import CheckpointError

_log = logging.getLogger(__name__)

DEFAULT_CONFIG = "compare_two_link.toml"
PAPER_HORIZON, PAPER_STEADY_START = 20.0, 5.0  # s: the run behind the paper's Table 3
SECTION = "compare"
METHOD_KEYS = ("label", "paper_mae_deg", "controller", "observer", "tune_fields")  # tune_fields: --tuned
TUNE_TABLE = "tune"  # [compare.tune]: the tuner shared by every method under --tuned (diffctrl.compare.tuned)
METHOD_SECTIONS = ("controller", "observer")  # what a method may change; the rest is shared
RUNS = "runs"
REMEDY = "use --fresh to recompute"


class CompareMethod(NamedTuple):
    """One method of the comparison: its name, label, the paper's Table 3 values and its built config."""

    name: str
    label: str
    paper_mae_deg: list | None
    sim: config.Sim


def default_config_path() -> Path:
    return Path(str(importlib.resources.files("diffctrl.configs").joinpath(DEFAULT_CONFIG)))


# ----------------------------------------------------------------------------------------------
# Config: the base case and one merged config per method.


def method_raw(base: dict, table: dict, constraint: list) -> dict:
    """The raw config of one method: the base, its controller replaced, its observer overridden."""
    raw = copy.deepcopy(base)
    if "controller" in table:
        raw["controller"] = copy.deepcopy(table["controller"])
    if "observer" in table:
        raw["observer"] = {**raw.get("observer", {}), **table["observer"]}
    raw["task"] = {**raw.get("task", {}), "constraint": constraint}
    return raw


def load_methods(raw: dict) -> tuple[config.Sim, list[CompareMethod]]:
    """Validate a compare config; returns the base case and the methods in config order."""
    tables = raw.get(SECTION)
    if not isinstance(tables, dict) or not tables:
        raise ConfigError(f"[{SECTION}] must hold one table per method, got {tables!r}")
    base_raw = {k: v for k, v in raw.items() if k != SECTION}
    base = config.build(config.validate(base_raw))
    constraint = base.config["task"]["constraint"]
    methods = []
    for name, table in tables.items():
        if name == TUNE_TABLE:  # not a method: read by diffctrl.compare.tuned
            continue
        where = f"{SECTION}.{name}"
        if not isinstance(table, dict):
            raise ConfigError(f"{where} must be a table (label, controller, observer), got {table!r}")
        for key in table:
            if key not in METHOD_KEYS:
                raise ConfigError(f"unknown key {where}.{key} (known: {', '.join(METHOD_KEYS)}; the plant, "
                                  f"disturbance, actuator, reference and task are shared by all methods)")
        if "label" not in table:
            raise ConfigError(f"{where} has no label (a misspelt method name? methods so far: "
                              f"{', '.join(m.name for m in methods) or 'none'})")
        label = table["label"]
        if not isinstance(label, str) or not label:
            raise ConfigError(f"{where}.label must be a non-empty string, got {label!r}")
        paper = table.get("paper_mae_deg")
        if paper is not None and not (isinstance(paper, list) and len(paper) == len(constraint)
                                      and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in paper)):
            raise ConfigError(f"{where}.paper_mae_deg must be a list of {len(constraint)} numbers, got {paper!r}")
        for sec in ("controller", "observer"):
            if sec in table and not isinstance(table[sec], dict):
                raise ConfigError(f"{where}.{sec} must be a table, got {table[sec]!r}")
        try:
            sim = config.build(config.validate(method_raw(base_raw, table, constraint)))
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        methods.append(CompareMethod(name, label, paper, sim))
    if not methods:
        raise ConfigError(f"[{SECTION}] holds no method table (only [{SECTION}.{TUNE_TABLE}])")
    return base, methods


def fingerprint(cfg: dict) -> str:
    """What fixes a method's numbers: its validated config (seed included)."""
    return io.fingerprint(cfg)


def _static_key(cfg: dict) -> str:
    """Methods with equal keys share one compiled loop: their configs differ only in traceable
    fields (what each field's declaration says, :attr:`diffctrl.spec.Field.static`)."""
    key = {}
    for sec, values in cfg.items():
        fields = config.section_fields(cfg, sec) if isinstance(values, dict) else None
        key[sec] = values if fields is None else {k: v for k, v in values.items() if k not in fields or fields[k].static}
    return json.dumps(key, sort_keys=True)


def identity(base: config.Sim) -> dict:
    """What a compare folder is for: the shared case (a method's own sections are checked per file)."""
    return {"shared": {k: v for k, v in base.config.items() if k not in METHOD_SECTIONS}}


# ----------------------------------------------------------------------------------------------
# Running (with resume).


def open_folder(out, base: config.Sim, *, fresh: bool = False) -> io.RunFolder:
    """The compare folder (checked, locked); finished methods in it are reused."""
    prov = io.provenance(None, base.seed)
    prov.pop("config")
    return io.RunFolder.open(out, identity(base), job="compare", resume=True, fresh=fresh, extra=prov)


def _run_file(out: Path, name: str) -> Path:
    return Path(out) / RUNS / f"{name}.npz"


def _check_existing(out: Path, methods: list[CompareMethod], fresh: bool, log) -> list[CompareMethod]:
    """The methods still to run; refuses a stored run of the same name but another config,
    recomputes a damaged one."""
    todo = []
    for m in methods:
        path = _run_file(out, m.name)
        if fresh or not path.exists():
            todo.append(m)
            continue
        try:
            stored = str(io.read_npz(path).get("fingerprint"))
        except CheckpointError as exc:
            (log or _log.warning)(f"compare: {exc}; recomputing {m.name}")
            todo.append(m)
            continue
        if stored != fingerprint(m.sim.config):
            raise CheckpointError(f"{path} was written by a different config for method {m.name!r}; "
                                  f"{REMEDY} or use another --out")
    return todo


def run_methods(out: Path, methods: list[CompareMethod], fresh: bool = False, log=None) -> None:
    """Roll out every method not yet stored in ``out/runs`` (grouped into vmapped batches);
    ``log(message)`` reports what is reused and run (default: this module's logger, INFO)."""
    todo = _check_existing(out, methods, fresh, log)
    log = log or _log.info
    todo_names = {m.name for m in todo}
    done = [m.name for m in methods if m.name not in todo_names]
    if done:
        log(f"compare: reusing {', '.join(done)} from {Path(out) / RUNS}")
    groups: dict[str, list[CompareMethod]] = {}
    for m in todo:
        groups.setdefault(_static_key(m.sim.config), []).append(m)
    for group in groups.values():
        log(f"compare: running {', '.join(m.name for m in group)}")
        loop = group[0].sim.loop
        memory.check_rollout_memory(loop.config, group[0].sim.params.constraint.dtype, batch=len(group))
        keys = jnp.stack([jax.random.PRNGKey(m.sim.seed) for m in group])
        params = jax.tree.map(lambda *xs: jnp.stack(xs), *[m.sim.params for m in group])
        res = jax.block_until_ready(runner.jitted_batch(loop, True)(params, keys))
        for i, m in enumerate(group):
            traj = {f: np.asarray(v[i]) for f, v in res.trajectory._asdict().items()}
            mets = {f"metric_{k}": np.asarray(v[i]) for k, v in res.metrics.items()}
            io.write_npz(_run_file(out, m.name), fingerprint=np.asarray(fingerprint(m.sim.config)), **traj, **mets)


def load_run(out: Path, name: str) -> tuple[dict, dict]:
    """(metrics, trajectory) of one stored method."""
    path = _run_file(out, name)
    z = io.read_npz(path, remedy=REMEDY)
    metrics = {k[len("metric_"):]: v for k, v in z.items() if k.startswith("metric_")}
    needed = {k for _, _, k, _ in COLUMNS if k} | {"chatter_steady", "constraint_violated", "status"}
    missing = sorted(needed - set(metrics))
    if missing:
        raise CheckpointError(f"{path} lacks metric {missing[0]!r} (written by an older diffctrl); {REMEDY}")
    traj = {k: v for k, v in z.items() if k in core.StepRecord._fields}
    return metrics, traj


# ----------------------------------------------------------------------------------------------
# Tables.

COLUMNS = (  # (key, header, metric, digits)
    ("mae", "MAE (deg)", "mae_deg", 4),
    ("mae_steady", "steady MAE (deg)", "mae_steady_deg", 4),
    ("paper", "paper Table 3 (deg)", None, 4),
    ("ratio", "steady MAE / proposed", None, 2),
    ("rmse", "RMSE (deg)", "rmse_deg", 4),
    ("rmse_steady", "steady RMSE (deg)", "rmse_steady_deg", 4),
    ("tau_peak", "peak torque (N.m)", "tau_peak", 2),
    ("sat", "at limit (% steps)", "sat_frac", 2),
    ("constraint_ratio", "max abs q / bound", "constraint_ratio", 4),
)


def table_rows(methods: list[CompareMethod], reports: dict[str, dict]) -> list[dict]:
    """One row per method: per-joint values per column, plus the scalars."""
    ref = np.asarray(reports[methods[0].name]["mae_steady_deg"], float)
    rows = []
    for m in methods:
        r = reports[m.name]
        row = {"method": m.name, "label": m.label, "kind": m.sim.config["controller"]["kind"]}
        for key, _, metric, _ in COLUMNS:
            if key == "paper":
                row[key] = m.paper_mae_deg
            elif key == "ratio":
                with np.errstate(invalid="ignore", divide="ignore"):
                    ratio = np.asarray(r["mae_steady_deg"], float) / ref
                row[key] = [float(x) if np.isfinite(x) else None for x in ratio]
            elif key == "sat":
                row[key] = [None if x is None else 100.0 * x for x in r[metric]]
            else:
                row[key] = r[metric]
        row["chatter_steady"] = r["chatter_steady"]
        row["violated"] = r["constraint_violated"]
        row["status"] = r["status"]
        row["diverged"] = io.divergence_note(r)  # None unless the rollout went non-finite
        row["first_nonfinite_t"] = r.get("first_nonfinite_t")
        rows.append(row)
    return rows


def short_run_warning(horizon: float, steady_start: float) -> str | None:
    """The warning a table carries when its run is not the paper's 20 s (steady window 5–20 s)
    its Table 3 column was measured over; None for a run of the paper's length."""
    if horizon >= PAPER_HORIZON and steady_start == PAPER_STEADY_START:
        return None
    return (f"this run is {horizon:g} s long with the steady window t >= {steady_start:g} s; the "
            f"paper's Table 3 (the \"paper Table 3\" column) is over {PAPER_HORIZON:g} s with t >= {PAPER_STEADY_START:g} s: "
            f"the two are not comparable.")


def markdown(rows: list[dict], steady_start: float, reference: str, horizon: float | None = None) -> str:
    """The table, one cell per column holding the joints' values as "q1 / q2 / ..."; headed by
    :func:`short_run_warning` when ``horizon`` is given and shorter than the paper's."""
    warn = None if horizon is None else short_run_warning(horizon, steady_start)
    head = ["Method"] + [h for _, h, _, _ in COLUMNS] + ["steady chatter", "violated", "status"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["label"]]
        cells += ["—" if r[key] is None else " / ".join(io.fmt(v, f".{digits}f") for v in r[key])
                  for key, _, _, digits in COLUMNS]
        status = r["status"]
        if r.get("diverged"):
            t = r.get("first_nonfinite_t")
            status = "diverged" + ("" if t is None else f" at t = {t:.4g} s")
        cells += [io.fmt(r["chatter_steady"], ".2e"), "yes" if r["violated"] else "no", status]
        lines.append("| " + " | ".join(cells) + " |")
    for r in rows:
        if r.get("diverged"):
            lines.append(f"\n{r['label']}: {r['diverged']}")
    note = (f"\nPer-joint values are q1 / q2 / .... Steady MAE is over t >= {steady_start} s and is what the "
            f"paper's Table 3 is compared with (its columns \"Joint 3 (q3)\" / \"Joint 4 (q4)\" are joints q1 / q2). "
            f"Ratios are relative to {reference}. Peak torque is the applied torque (after saturation). Steady "
            f"chatter: mean squared per-step change of the commanded torque over the steady window, (N.m)^2.\n")
    top = "" if warn is None else f"**Warning: {warn}**\n\n"
    return top + "\n".join(lines) + "\n" + note


def csv_text(rows: list[dict], n: int) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "label", "kind"] + [f"{k}_q{j + 1}" for k, _, _, _ in COLUMNS for j in range(n)]
               + ["chatter_steady", "violated", "status"])
    for r in rows:
        vals = []
        for key, _, _, _ in COLUMNS:
            vals += ["" if v is None else v for v in r[key]] if r[key] is not None else [""] * n
        chat = "" if r["chatter_steady"] is None else r["chatter_steady"]
        w.writerow([r["method"], r["label"], r["kind"]] + vals + [chat, r["violated"], r["status"]])
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# The whole comparison.


class Report(NamedTuple):
    markdown: str  # the table as written to table.md (headed by the warning, if any)
    files: list  # names compare() wrote in the folder
    warning: str | None  # short_run_warning (logged once by compare(); the table's heading)
    labels: dict  # method name -> label, in config order
    trajectories: dict  # method name -> its stored trajectory (core.StepRecord field -> array)
    steady_start: float  # s: the start of the steady window

    @property
    def table(self) -> str:
        """The table without its warning heading (what the CLI prints after logging the warning)."""
        return self.markdown.removeprefix(f"**Warning: {self.warning}**\n\n") if self.warning else self.markdown


def compare(raw: dict, out, *, fresh: bool = False, config_file=None, log=None, figures=None) -> Report:
    """Validate a raw compare config, run (or reuse) every method in ``out``, and write
    table.md, table.csv and table.json (with provenance) there.  ``figures(report, folder) -> [names]``
    is called while the folder is still held, to draw into it; the report's ``files`` then lists
    those names too (``diffctrl compare`` passes :func:`diffctrl.jobs.compare.figures`)."""
    base, methods = load_methods(raw)
    with open_folder(out, base, fresh=fresh) as folder:
        out = folder.path
        run_methods(out, methods, fresh=fresh, log=log)
        reports, trajs = {}, {}
        for m in methods:
            metrics, trajs[m.name] = load_run(out, m.name)
            reports[m.name] = io.metrics_report(metrics)
        rows = table_rows(methods, reports)
        n = len(base.config["task"]["constraint"])
        steady = base.config["run"]["steady_start"]
        horizon = base.config["run"]["horizon"]
        md = markdown(rows, steady, methods[0].label, horizon)
        if (warn := short_run_warning(horizon, steady)) is not None:
            _log.warning("%s", warn)
        io.write_text(out / "table.md", md)
        io.write_text(out / "table.csv", csv_text(rows, n))
        io.write_json(out / "table.json", {
            "rows": rows, "steady_start": steady, "horizon": horizon,
            "warning": short_run_warning(horizon, steady), "reference_method": methods[0].name, "metrics": reports,
            "provenance": io.provenance(base.config, base.seed, config_file=None if config_file is None else str(config_file),
                                        methods={m.name: m.sim.config for m in methods}),
        })
        report = Report(md, ["table.md", "table.csv", "table.json"], warn, {m.name: m.label for m in methods}, trajs,
                        steady)
        if figures is not None:
            report = report._replace(files=report.files + list(figures(report, out)))
    return report
