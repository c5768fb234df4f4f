"""A module's constant without importing the module, for help texts: ``diffctrl --help`` lists
every job's ``HELP`` and ``diffctrl JOB --help`` quotes library defaults (``compare.DEFAULT_CONFIG``,
``analysis.GAINS``) while importing no jax.  The value stays declared once, in its module."""
from __future__ import annotations

import ast
import importlib
import importlib.util
import sys
from pathlib import Path


def literal(module: str, name: str):
    """``module.name``, read from the module's source when it is a literal (a string, number,
    tuple, ...) assigned at the module's top level and the module is not imported yet; otherwise
    (computed, or already imported) from the imported module."""
    if module not in sys.modules:
        spec = importlib.util.find_spec(module)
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
