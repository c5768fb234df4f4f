"""A module's constant without importing the module, for help texts: ``diffctrl --help`` lists
every job's ``HELP`` and ``diffctrl JOB --help`` quotes library defaults (``compare.run.DEFAULT_CONFIG``,
``analysis.GAINS``) while importing no jax.  The value stays declared once, in its module.  The
module's file is found without importing its parent packages either: a package's ``__init__``
may import jax (``diffctrl.compare`` re-exports its engine)."""
from __future__ import annotations

import ast
import importlib
import importlib.machinery
import importlib.util
import sys
from pathlib import Path


def _spec(module: str):
    """The module's spec, like ``importlib.util.find_spec`` but running no parent's ``__init__``."""
    top, *parts = module.split(".")
    spec = sys.modules[top].__spec__ if top in sys.modules else importlib.util.find_spec(top)
    for part in parts:
        if spec is None or spec.submodule_search_locations is None:
            return None
        spec = importlib.machinery.PathFinder.find_spec(f"{spec.name}.{part}", list(spec.submodule_search_locations))
    return spec


def literal(module: str, name: str):
    """``module.name``, read from the module's source when it is a literal (a string, number,
    tuple, ...) assigned at the module's top level and the module is not imported yet; otherwise
    (computed, or already imported) from the imported module."""
    if module not in sys.modules:
        spec = _spec(module)
        if spec is not None and spec.origin and spec.origin.endswith(".py"):
            node = None
            for stmt in ast.parse(Path(spec.origin).read_text(encoding="utf-8")).body:
                targets = stmt.targets if isinstance(stmt, ast.Assign) else [stmt.target] \
                    if isinstance(stmt, ast.AnnAssign) and stmt.value is not None else []
                if any(isinstance(t, ast.Name) and t.id == name for t in targets):
                    node = stmt.value  # the last top-level assignment is the value after import
            if node is not None:
                try:
                    return ast.literal_eval(node)
                except (ValueError, TypeError, SyntaxError):  # computed: import it
                    pass
    return getattr(importlib.import_module(module), name)
