"""Arrows of the I/O layer: plots take arrays (they import no engine, job or CLI), jobs import
no CLI, the engines import no job; no module over 400 lines in the packages part B split."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "diffctrl"
ENGINES = ("diffctrl.sweep", "diffctrl.tune", "diffctrl.compare", "diffctrl.jobs", "diffctrl.cli")


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def hits(path: Path, banned) -> list[str]:
    return sorted(m for m in imports(path) if any(m == b or m.startswith(b + ".") for b in banned))


@pytest.mark.parametrize("path", sorted((PKG / "plots").glob("*.py")), ids=lambda p: p.name)
def test_plots_import_no_engine_job_or_cli(path):
    assert hits(path, ENGINES) == []


@pytest.mark.parametrize("path", sorted((PKG / "jobs").glob("*.py")), ids=lambda p: p.name)
def test_jobs_import_no_cli(path):
    assert hits(path, ("diffctrl.cli",)) == []


@pytest.mark.parametrize("path", [PKG / "io.py", PKG / "provenance.py", PKG / "errors.py", PKG / "runner.py", PKG / "compare.py",
                                  *sorted((PKG / "tune").glob("*.py")), *sorted((PKG / "sweep").glob("*.py"))],
                         ids=lambda p: str(p.relative_to(PKG)))
def test_library_imports_no_job_or_cli_and_stays_small(path):
    assert hits(path, ("diffctrl.jobs", "diffctrl.cli")) == []
    assert len(path.read_text().splitlines()) <= 400
