"""The docs and the code agree: every summary.json key docs/metrics.md names is in a real one; the
API reference builds without warnings; the README's layout names every module of the package and
nothing that is not there; docs/develop.md's layer table holds every module once and the imports
follow it; every file docs/develop.md names exists."""
import json
import re
from pathlib import Path

import numpy as np

from diffctrl import metrics
from diffctrl import sweep as sweeps
from test_architecture import imported_files, repo_files

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "diffctrl"
MODULES = {p.relative_to(PKG).as_posix() for p in PKG.rglob("*.py") if p.name != "__init__.py"}


def test_documented_summary_keys_are_in_a_real_summary(tmp_path):
    raw_sets = ["sweep.n=2", "sweep.batch=2", "sweep.worst=1", "sweep.trajectories=0", "run.horizon=0.2",
                "run.dt=2e-3", "run.steady_start=0.1", "run.save_every=1", "observer.discretization='implicit'",
                'sweep.metrics=["mae_steady_deg"]']
    sw = sweeps.load("sweep_two_link.toml", raw_sets)
    sweeps.sweep(sw, tmp_path / "s", progress=False)
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    with np.load(tmp_path / "s" / "rollouts.npz") as z:
        rollouts = {k: z[k] for k in z.files}
    text = (ROOT / "docs" / "metrics.md").read_text()
    named = re.findall(r'summary\["(\w+)"\]\["([^"]+)"\]', text)
    assert ("metrics", "mae_steady_deg[1]") in named and len(named) >= 2
    for section, key in named:
        if section == "influence":
            continue
        assert key in summary[section], (section, key, sorted(summary[section]))
    # joint 1 is the arrays' column 0
    col0 = rollouts["metric/mae_steady_deg"][:, 0]
    assert summary["metrics"]["mae_steady_deg[1]"]["max"] == float(np.max(col0))
    assert metrics.label("mae_steady_deg[1]") == "mae_steady_deg, joint 1 (deg)"
    assert "mae_steady_deg, joint 1 (deg)" in text


def test_api_reference_builds_without_warnings(tmp_path):
    """sh docs/build_api.sh: pdoc renders every module with no warning (pdoc is the docs extra)."""
    import os
    import subprocess
    import sys

    import pytest

    pytest.importorskip("pdoc")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run(["sh", str(ROOT / "docs" / "build_api.sh"), str(tmp_path / "api")], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "Warn" not in r.stderr + r.stdout, r.stderr[-2000:]
    assert (tmp_path / "api" / "diffctrl" / "optim.html").is_file()
    assert "Callable" in (tmp_path / "api" / "diffctrl" / "core.html").read_text()  # Component's field types


def layout_names(readme: str) -> set[str]:
    """The paths under diffctrl/ that the README's layout block names: a ``diffctrl/...`` path, or
    a bare ``name.py`` in the folder of its row's first path (a row starts at column 0)."""
    block = readme.split("\n## Layout\n", 1)[1].split("```", 2)[1]
    named, folder = set(), None
    for line in block.splitlines():
        for i, tok in enumerate(re.findall(r"diffctrl/[\w/.]*|\b[\w]+\.py\b", line)):
            if tok.startswith("diffctrl/"):
                named.add(tok.removeprefix("diffctrl/"))
                if i == 0 and not line[0].isspace():
                    folder = tok.removeprefix("diffctrl/").rpartition("/")[0]
            elif folder is not None:
                named.add(f"{folder}/{tok}".lstrip("/"))
    return named


def test_the_readme_layout_names_every_module_and_nothing_else():
    named = layout_names((ROOT / "README.md").read_text())
    assert sorted(MODULES - named) == [], "modules the README's layout does not name"
    assert sorted(n for n in named if not (PKG / n).exists()) == [], "named in the README's layout, not there"


def test_layout_names_reads_paths_and_bare_names_in_their_rows_folder():
    text = "x\n## Layout\n\n```\ndiffctrl/core.py   loop;  timebase.py  time\ndiffctrl/tune/  a.py, b.py\n```\n"
    assert layout_names(text) == {"core.py", "timebase.py", "tune/", "tune/a.py", "tune/b.py"}


def layer_table() -> list[tuple[str, set[Path], str]]:
    """docs/develop.md's layer table: (layer, its modules' files, what it may import), in order."""
    text = (ROOT / "docs" / "develop.md").read_text().split("## Layers", 1)[1].split("\n\n", 2)[1]
    rows = []
    for line in text.splitlines()[2:]:
        layer, modules, may = (c.strip() for c in line.strip("|").split("|"))
        toks = [t for t in re.findall(r"`([^`]+)`", modules) if t.endswith((".py", "/"))]
        dirs = [t.removeprefix("diffctrl/") for t in toks if t.endswith("/")]
        files = set()
        for t in (t.removeprefix("diffctrl/") for t in toks):
            if t.endswith("/"):
                files |= set((PKG / t).rglob("*.py"))
            else:
                files |= {next((PKG / d / t for d in ["", *dirs] if (PKG / d / t).is_file()), PKG / t)}
        rows.append((layer, files, may))
    return rows


def test_every_module_is_in_one_layer_and_imports_only_its_own_and_the_layers_above():
    rows, files = layer_table(), repo_files(ROOT)
    assert len(rows) >= 5 and all(f.is_file() for _, fs, _ in rows for f in fs)
    layer_of = {}
    for i, (_, fs, _) in enumerate(rows):
        for f in fs:
            assert f not in layer_of, f"{f.relative_to(PKG)} is in two layers"
            layer_of[f] = i
    assert sorted(p.relative_to(PKG).as_posix() for p in PKG.rglob("*.py") if p not in layer_of) == []
    bad = [f"{p.relative_to(PKG)} ({rows[i][0]}) imports {q.relative_to(PKG)} ({rows[layer_of[q]][0]})"
           for p, i in layer_of.items() for q in imported_files(p, files)
           if q in layer_of and (layer_of[q] > i or rows[i][2] == "nothing from diffctrl")]
    assert bad == []


def missing_names(text: str) -> list[str]:
    """The files and folders a page names (`x.py`, `x.md`, `dir/`, links) that no path of the
    repository ends with."""
    names = set(re.findall(r"`([\w./-]+\.(?:py|md)|[\w./-]+/)`", text)) | set(re.findall(r"\]\(([\w./-]+)\)", text))
    dirs = ["diffctrl", "docs", "tests", "experiments", "examples"]
    known = {*dirs, *(p.relative_to(ROOT).as_posix() for d in dirs for p in (ROOT / d).rglob("*")
                      if "results" not in p.parts and "__pycache__" not in p.parts)}
    return sorted(n for n in names if not any(k == n.strip("/") or k.endswith("/" + n.strip("/")) for k in known))


def test_every_file_develop_md_names_exists():
    text = (ROOT / "docs" / "develop.md").read_text()
    assert len(re.findall(r"`[\w./-]+\.py`", text)) > 20 and missing_names(text) == []
    assert missing_names("`config/validate.py`, `tune/nothing.py`, `plants/`, [a](tuning.md)") == ["tune/nothing.py"]
