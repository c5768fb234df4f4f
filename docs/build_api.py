"""Build the API reference (docs/api/index.html) with pdoc; run by docs/build_api.sh.

One step before pdoc: a ``typing.NamedTuple``'s generated ``__new__`` carries its fields'
annotations as strings (``from __future__ import annotations``) but lives in a namespace of its
own, where pdoc cannot evaluate them ("Error parsing type annotation ... Import of Any failed").
``typing.get_type_hints`` evaluates them in the class's module; the resolved types are given to
``__new__`` so that the pages show the fields' real types and pdoc has nothing to warn about.
"""
from __future__ import annotations

import importlib
import inspect
import pkgutil
import sys
import typing
import warnings
from pathlib import Path

import pdoc
import pdoc.render

ROOT = Path(__file__).resolve().parents[1]
OPTIONAL = {"diffctrl.plants.mjx_arm"}  # the jaka extra; documented when it imports


def modules(package: str = "diffctrl"):
    pkg = importlib.import_module(package)
    yield pkg
    for info in pkgutil.walk_packages(pkg.__path__, package + "."):
        try:
            yield importlib.import_module(info.name)
        except ModuleNotFoundError as exc:
            if info.name not in OPTIONAL:
                raise
            print(f"skipping {info.name} (needs {exc.name}: pip install -e '.[jaka]')", file=sys.stderr)


def resolve_namedtuple_annotations(module) -> None:
    for _, cls in inspect.getmembers(module, inspect.isclass):
        if cls.__module__ == module.__name__ and issubclass(cls, tuple) and hasattr(cls, "_fields"):
            try:
                hints = typing.get_type_hints(cls)
            except Exception:  # noqa: BLE001  (leave it to pdoc, which names it)
                continue
            new = cls.__new__
            new.__annotations__ = {k: hints.get(k, v) for k, v in new.__annotations__.items()}


def main(argv=None) -> int:
    out = Path(argv[0] if argv else ROOT / "docs" / "api")
    for module in modules():
        resolve_namedtuple_annotations(module)
    pdoc.render.configure(docformat="numpy", show_source=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pdoc.pdoc("diffctrl", output_directory=out)
    for w in caught:
        print(f"Warn: {w.message}", file=sys.stderr)
    print(out / "index.html")
    return 1 if caught else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
