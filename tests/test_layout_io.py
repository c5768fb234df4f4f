"""Arrows of the I/O layer: plots take arrays (they import no engine, job or CLI), jobs import
no CLI, the engines import no job, only plots and jobs draw; no module over 400 lines in the
packages part B split."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "diffctrl"
ENGINES = ("diffctrl.sweep", "diffctrl.tune", "diffctrl.compare", "diffctrl.jobs", "diffctrl.cli")
DRAWERS = ("plots", "jobs")  # the packages that may draw: the engines return data, the jobs draw it


def absolute(path: Path, node: ast.ImportFrom) -> str:
    """The module a ``from ... import`` names (a relative one resolved against ``path``'s package)."""
    if not node.level:
        return node.module
    package = list(path.relative_to(PKG.parent).parent.parts)
    return ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            module = absolute(path, node)
            out.add(module)
            out |= {f"{module}.{a.name}" for a in node.names}
    return out


def hits(path: Path, banned) -> list[str]:
    return sorted(m for m in imports(path) if any(m == b or m.startswith(b + ".") for b in banned))


@pytest.mark.parametrize("path", sorted((PKG / "plots").glob("*.py")), ids=lambda p: p.name)
def test_plots_import_no_engine_job_or_cli(path):
    assert hits(path, ENGINES) == []


def test_only_plots_and_jobs_draw():
    """No other module imports diffctrl.plots or matplotlib, at any depth (lazy imports count):
    a library user gets results without matplotlib."""
    bad = {str(p.relative_to(PKG)): found for p in sorted(PKG.rglob("*.py"))
           if p.relative_to(PKG).parts[0] not in DRAWERS and (found := hits(p, ("diffctrl.plots", "matplotlib")))}
    assert not bad, bad


@pytest.mark.parametrize("path", sorted((PKG / "jobs").glob("*.py")), ids=lambda p: p.name)
def test_jobs_import_no_cli(path):
    assert hits(path, ("diffctrl.cli",)) == []


@pytest.mark.parametrize("path", [PKG / "io.py", PKG / "provenance.py", PKG / "errors.py", PKG / "runner.py",
                                  *sorted((PKG / "compare").glob("*.py")),
                                  *sorted((PKG / "tune").glob("*.py")), *sorted((PKG / "sweep").glob("*.py"))],
                         ids=lambda p: str(p.relative_to(PKG)))
def test_library_imports_no_job_or_cli_and_stays_small(path):
    assert hits(path, ("diffctrl.jobs", "diffctrl.cli")) == []
    assert len(path.read_text().splitlines()) <= 400
