"""The three walks of issue 24 as numbers: a field's declarations, tune to tuned.toml, engine shape.

Measured on source trees (this checkout and the commit before the redesign by default):

(a) **declarations**: for a few static fields, the places in ``diffctrl/`` that declare the field
    or its default, found by ``ast``: a ``"key": Field(...)`` entry, a class attribute ``key: T``
    (with or without a default) and a hand mapping (``key=sec["key"]``, ``"key": X["key"]``);
(b) **tune -> tuned.toml**: a tiny ``diffctrl tune`` (``cli.main`` in-process, 2 generations of a
    4-candidate CMA-ES on 2 scenarios, 0.3 s rollouts) under ``sys.setprofile``: the calls into
    ``diffctrl/config/`` from outside it (each attributed to the nearest diffctrl frame above,
    past jax's: distinct call sites and total entries) and the diffctrl files any code ran in;
(c) **engine shape**: tiny ``diffctrl tune`` / ``sweep`` / ``compare`` runs; for every file each
    writes, the module a Python user must call for it: the library function the job called on
    the way to the write, or the job module itself where the job built the file (the write went
    through ``diffctrl.io`` straight from job code).

    python experiments/walks.py [--tree NAME=PATH ...] [--commit NAME=REV ...] [--parts a,b,c]
        [--out experiments/results/walks/<date>.json]

Each tree runs in child processes with ``PYTHONPATH=<tree>`` (a ``--commit`` is unpacked with
``git archive`` into a temporary folder); a part a tree cannot run (a field or a job it lacks) is
recorded as such.  The results carry this process's provenance and each tree's commit.
"""
from __future__ import annotations

import argparse
import ast
import datetime
import json
import os
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# main's last commit before the first issue-24 commit (cf7d0b9, whose branch forked at bd834c4):
# docs/develop.md did not exist, config/sections.py held run.*, compare was three flat files
BEFORE = "a3c4821"
FIELDS = {  # section.key -> the attribute name a config class would give it
    "observer.aligned": "aligned", "observer.discretization": "discretization",
    "observer.ndo_discretization": "ndo_discretization", "observer.smooth": "smooth",
    "controller.compensate_disturbance": "compensate_disturbance", "run.save_every": "save_every",
    "run.unroll": "unroll", "run.checkpoint_segment": "checkpoint_segment", "run.delay": "delay",
    "task.track_tol_deg": "track_tol_deg", "actuator.inverse_span": "inverse_span",
    "tune.val_every": "val_every", "tune.aggregate": "aggregate", "tune.limit_ref": "limit_ref"}
SHORT = ["run.horizon=0.3", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"]
JOBS = {  # job -> (its flags, its --set values); {root}: the tree measured
    "tune": (["--config", "{root}/diffctrl/configs/tune_two_link.toml", "--no-progress"],
             [*SHORT, "tune.run.horizon=0.3", "tune.run.dt=1e-3", "tune.run.steady_start=0.1", 'tune.method="cmaes"',
              "tune.cmaes.popsize=4", "tune.batch=2", "tune.budget=16", "tune.val_batch=2", "tune.val_every=1",
              "tune.eval_batch=2", 'tune.fields=["controller.k1", "controller.K"]']),
    "sweep": (["--config", "{root}/diffctrl/configs/sweep_two_link.toml"],
              [*SHORT, "sweep.n=2", "sweep.batch=2", "sweep.worst=1", "sweep.trajectories=1",
               'sweep.metrics=["mae_steady_deg"]']),
    "compare": ([], SHORT),  # the packaged comparison's six methods
}
WRITERS = ("diffctrl/io.py", "diffctrl/provenance.py")  # generic writing: the caller built the file


def declarations(root: Path) -> dict:
    """Walk (a) over the tree at ``root``: per field, its places (file:line, what)."""
    trees = {f.relative_to(root).as_posix(): ast.parse(f.read_text()) for f in sorted((root / "diffctrl").rglob("*.py"))}

    def names(node, key):  # a subscript ...["key"] anywhere in node
        return any(isinstance(n, ast.Subscript) and isinstance(n.slice, ast.Constant) and n.slice.value == key
                   for n in ast.walk(node))

    out = {}
    for path, attr in FIELDS.items():
        key, places = path.split(".")[1], []
        for rel, tree in trees.items():
            for n in ast.walk(tree):
                if isinstance(n, ast.Dict):
                    for k, v in zip(n.keys, n.values):
                        if isinstance(k, ast.Constant) and k.value == key:
                            if isinstance(v, ast.Call) and ast.unparse(v.func).split(".")[-1] == "Field":
                                places.append((f"{rel}:{k.lineno}", "Field"))
                            elif names(v, key):
                                places.append((f"{rel}:{k.lineno}", "mapping"))
                elif isinstance(n, ast.ClassDef):
                    places += [(f"{rel}:{s.lineno}", f"attribute of {n.name}" + (" with a default" if s.value else ""))
                               for s in n.body if isinstance(s, ast.AnnAssign) and getattr(s.target, "id", None) == attr]
                elif isinstance(n, ast.keyword) and n.arg == attr and names(n.value, key):
                    places.append((f"{rel}:{n.value.lineno}", "mapping"))
        fields = sum(what == "Field" for _, what in places)
        out[path] = {"places": len(places), "defaults": fields + sum(w.endswith("default") for _, w in places),
                     "where": [f"{p} {w}" for p, w in sorted(places)]} if fields else None  # None: not in this tree
    return out


def child(job: str, root: Path, work: Path) -> dict:
    """Run one job in-process under the instruments (walks (b) and (c)); returns the counts."""
    import builtins
    import functools
    import threading
    import traceback

    sys.argv = [sys.argv[0]]
    from diffctrl import xla_flags

    xla_flags.apply_defaults()
    import diffctrl
    from diffctrl import cli

    assert Path(diffctrl.__file__).resolve().is_relative_to(root.resolve()), (diffctrl.__file__, root)
    pkg, out = str(root.resolve() / "diffctrl") + os.sep, work / job
    cfg_dir = pkg + "config" + os.sep
    rel = functools.lru_cache(maxsize=None)(lambda f: Path(f).resolve().relative_to(root.resolve()).as_posix())
    visited, entries, writes = set(), Counter(), {}

    def profile(frame, event, arg):
        if event != "call" or not frame.f_code.co_filename.startswith(pkg):
            return
        fn = frame.f_code.co_filename
        visited.add(fn)
        if fn.startswith(cfg_dir) and frame.f_code.co_name != "<module>":  # imports are not calls
            up = frame.f_back
            while up is not None and not up.f_code.co_filename.startswith(pkg):  # past jax, numpy, stdlib
                up = up.f_back
            if up is not None and not up.f_code.co_filename.startswith(cfg_dir):
                entries[(f"{rel(up.f_code.co_filename)}:{up.f_lineno}", f"{rel(fn)}:{frame.f_code.co_name}")] += 1

    def record(path):
        p = Path(path).resolve()
        if p.is_relative_to(out.resolve()) and not p.name.startswith("."):
            stack = [(rel(f.filename), f.name) for f in traceback.extract_stack() if f.filename.startswith(pkg)]
            jobs = [i for i, (f, _) in enumerate(stack) if f.startswith("diffctrl/jobs/") or f == "diffctrl/cli.py"]
            below = stack[jobs[-1] + 1] if jobs and jobs[-1] + 1 < len(stack) else None
            module = stack[jobs[-1]][0] if below is None or below[0] in WRITERS else below[0]
            writes.setdefault(p.relative_to(out.resolve()).as_posix(), {"module": module, "via": below})

    replace, rename, opener = os.replace, os.rename, builtins.open
    os.replace = lambda a, b, *k, **kw: (record(b), replace(a, b, *k, **kw))[1]
    os.rename = lambda a, b, *k, **kw: (record(b), rename(a, b, *k, **kw))[1]
    builtins.open = lambda f, mode="r", *a, **kw: (
        record(f) if isinstance(f, (str, os.PathLike)) and any(c in mode for c in "wax") else None,
        opener(f, mode, *a, **kw))[1]
    flags, sets = JOBS[job]
    argv = [job, "--out", str(out), *(f.format(root=root) for f in flags), *(x for s in sets for x in ("--set", s))]
    if job == "tune":
        sys.setprofile(profile), threading.setprofile(profile)
    try:
        rc = cli.main(argv)
    finally:
        sys.setprofile(None), threading.setprofile(None)
        os.replace, os.rename, builtins.open = replace, rename, opener
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and not p.name.startswith("."))
    res = {"rc": rc, "argv": [a.replace(str(out), "OUT").replace(str(root), "TREE") for a in argv],
           "files": {f: writes.get(f, {"module": None, "via": None}) for f in files}}
    res["modules"] = sorted({w["module"] for w in res["files"].values() if w["module"]})
    if job == "tune":
        callers, callees = Counter(), Counter()
        for (site, callee), n in entries.items():
            callers[site.rsplit(":", 1)[0]] += n
            callees[callee] += n
        res["config_entries"] = {
            "call_sites": len({site for site, _ in entries}), "entries": sum(entries.values()),
            "caller_files": dict(sorted(callers.items())), "functions": dict(sorted(callees.items())),
            "sites": [f"{site} -> {callee} x{n}" for (site, callee), n in sorted(entries.items())]}
        res["files_visited"] = sorted(rel(f) for f in visited)
    return res


def measure(name: str, root: Path, parts: set, work: Path) -> dict:
    """Every part for one tree (jobs in child processes with PYTHONPATH=root)."""
    git = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    res = {"root": str(root), "commit": git.stdout.strip() or None}
    if "a" in parts:
        res["a_declarations"] = declarations(root)
    for job in [j for j in JOBS if "c" in parts or (j == "tune" and "b" in parts)]:
        print(f"{name}: {job} ...", flush=True)
        r = subprocess.run([sys.executable, __file__, "--child", job, "--root", str(root), "--work", str(work / name)],
                           env={**os.environ, "PYTHONPATH": str(root)}, cwd=work, capture_output=True, text=True)
        lines = r.stdout.strip().splitlines()
        res[job] = json.loads(lines[-1]) if r.returncode == 0 and lines else {"error": r.stderr[-1500:]}
    return res


def summary(res: dict) -> dict:
    """The three walks' numbers of one tree."""
    out = {}
    if "a_declarations" in res:
        present = {k: v for k, v in res["a_declarations"].items() if v}
        out["a_places"] = {k: v["places"] for k, v in present.items()}
        out["a_defaults"] = {k: v["defaults"] for k, v in present.items()}
        out["a_total_places"] = sum(out["a_places"].values())
    if "config_entries" in res.get("tune", {}):
        t = res["tune"]
        out["b_config_call_sites"], out["b_config_entries"] = t["config_entries"]["call_sites"], t["config_entries"]["entries"]
        out["b_files_calling_config"] = len(t["config_entries"]["caller_files"])
        out["b_config_functions_entered"] = len(t["config_entries"]["functions"])
        # param_builder's params function up to 49c8430: a config copy and build_params per call
        out["b_param_builder_traces"] = t["config_entries"]["functions"].get("diffctrl/config/build.py:make", 0)
        out["b_diffctrl_files_visited"] = len(t["files_visited"])
    runs = {j: res[j] for j in JOBS if "modules" in res.get(j, {})}
    pick = lambda r, figures: sorted({w["module"] for f, w in r["files"].items() if w["module"] and f.endswith(".png") == figures})
    out["c_modules"] = {j: len(r["modules"]) for j, r in runs.items()}
    out["c_data_file_modules"] = {j: pick(r, False) for j, r in runs.items()}  # what a Python user calls for them
    out["c_figure_modules"] = {j: pick(r, True) for j, r in runs.items()}
    out["c_job_modules_needed"] = sorted({m for r in runs.values() for m in r["modules"] if m.startswith("diffctrl/jobs/")})
    return out


def side_by_side(results: dict) -> dict:
    """Each number of the walks, tree beside tree; walk (a) summed over the fields every tree has."""
    sums = {n: r["summary"] for n, r in results.items()}
    common = set.intersection(*(set(s.get("a_places", {})) for s in sums.values()))
    out = {f"a_{what}_of_common_fields": {n: sum(s[f"a_{what}"][f] for f in common) for n, s in sums.items() if "a_places" in s}
           for what in ("places", "defaults")}
    out["a_common_fields"] = sorted(common)
    for key in sorted({k for s in sums.values() for k in s if k.startswith(("b_", "c_"))}):
        out[key] = {n: s.get(key) for n, s in sums.items()}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", action="append", default=[], metavar="NAME=PATH", help="a checkout to measure")
    ap.add_argument("--commit", action="append", default=[], metavar="NAME=REV",
                    help=f"a commit of this repository to measure (with neither option: now=. and before={BEFORE})")
    ap.add_argument("--parts", default="a,b,c", help="which walks (default a,b,c)")
    ap.add_argument("--out", default=str(ROOT / f"experiments/results/walks/{datetime.date.today()}.json"))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--root", help=argparse.SUPPRESS)
    ap.add_argument("--work", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, Path(args.root), Path(args.work))))
        return
    trees, commits = [t.split("=", 1) for t in args.tree], [c.split("=", 1) for c in args.commit]
    if not trees and not commits:
        trees, commits = [["now", str(ROOT)]], [["before", BEFORE]]
    parts, results = set(args.parts.split(",")), {}
    with tempfile.TemporaryDirectory(prefix="diffctrl-walks-") as tmp:
        for name, rev in commits:
            dest = Path(tmp) / f"src-{name}"
            dest.mkdir()
            tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev], capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
            sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", rev], capture_output=True, text=True).stdout.strip()
            trees.append([name, str(dest), sha])
        for name, path, *sha in trees:
            results[name] = measure(name, Path(path).resolve(), parts, Path(tmp))
            if sha:
                results[name].update(root=f"git archive {sha[0]}", commit=sha[0])
            results[name]["summary"] = summary(results[name])
            print(name, json.dumps(results[name]["summary"], indent=1), flush=True)
    from diffctrl import io

    io.write_json(args.out, {"walks": side_by_side(results), "trees": results, **io.provenance(None, None)})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
