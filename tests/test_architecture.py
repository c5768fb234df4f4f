"""The package's shape: components import only the loop's types, no import circles, small files,
and each config field declared once (schema, params builder and tuner list agree)."""
import ast
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config

PKG = Path(__file__).resolve().parents[1] / "diffctrl"
COMPONENTS = sorted([*PKG.glob("plants/*.py"), *PKG.glob("observers/*.py"), *PKG.glob("controllers/*.py"),
                     PKG / "actuators.py", PKG / "references.py", PKG / "disturbances.py"])
COMPONENTS = [p for p in COMPONENTS if p.name != "__init__.py"]
# What a component may import from the package: the loop's types and the shared helpers of its own
# family (plants.common, controllers.common; an observer its own stages; a plant the external
# disturbance it carries, a leaf module).
LOOP_TYPES = {"diffctrl.core", "diffctrl.spec", "diffctrl.errors", "diffctrl.metrics", "diffctrl.timebase",
              "diffctrl.plants.common"}
FAMILY = {"plants": {"diffctrl.disturbances"}, "controllers": {"diffctrl.controllers.common"},
          "observers": {"diffctrl.observers.levant", "diffctrl.observers.levant_implicit", "diffctrl.observers.ndo",
                        "diffctrl.observers.kalman"}}


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def diffctrl_imports(path: Path) -> set[str]:
    """Every diffctrl module ``path`` imports (at any depth of the file: lazy imports count)."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("diffctrl")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("diffctrl"):
            for a in node.names:  # "from diffctrl import config" imports the module diffctrl.config
                sub = f"{node.module}.{a.name}"
                out.add(sub if (PKG.parent / (sub.replace(".", "/") + ".py")).exists()
                        or (PKG.parent / sub.replace(".", "/")).is_dir() else node.module)
    return out


@pytest.mark.parametrize("path", COMPONENTS, ids=lambda p: str(p.relative_to(PKG)))
def test_components_import_only_the_loop_types(path):
    family = path.parent.name
    allowed = LOOP_TYPES | FAMILY.get(family, set())
    if family == "plants":
        allowed |= {"diffctrl.disturbances"}
    bad = sorted(m for m in diffctrl_imports(path) if m not in allowed and m != module_name(path))
    assert not bad, f"{path.relative_to(PKG)} imports {bad}"


def test_components_import_with_config_jobs_and_cli_blocked():
    """Import every component in a fresh interpreter where the upper layers cannot be imported."""
    names = [module_name(p) for p in COMPONENTS]
    code = (
        "import sys, importlib.abc\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path, target=None):\n"
        "        for up in ('diffctrl.config', 'diffctrl.jobs', 'diffctrl.cli', 'diffctrl.tune', 'diffctrl.sweep',\n"
        "                   'diffctrl.scenarios', 'diffctrl.plots'):\n"
        "            if name == up or name.startswith(up + '.'):\n"
        "                raise ImportError('blocked: ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "sys.modules.setdefault('diffctrl', type(sys)('diffctrl'))\n"
        f"sys.modules['diffctrl'].__path__ = [{str(PKG)!r}]\n"
        f"for n in {names!r}:\n"
        "    __import__(n)\n"
        "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.splitlines()[-1] == "ok", r.stderr[-2000:]


def test_a_two_link_run_never_imports_mujoco():
    code = ("import sys, diffctrl; from diffctrl import config; config.load(); "
            "print('mujoco' in sys.modules, 'diffctrl.plants.mjx_arm' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.split()[-2:] == ["False", "False"], (r.stdout, r.stderr[-2000:])


def test_only_the_kind_registry_imports_components():
    components = {module_name(p) for p in COMPONENTS}
    for path in sorted((PKG / "config").glob("*.py")):
        if path.name != "kinds.py":
            bad = diffctrl_imports(path) & components
            assert not bad, f"config/{path.name} imports {sorted(bad)} (only config/kinds.py may)"


# ----------------------------------------------------------------------------------------------
# The whole repository: no import circle among diffctrl/, experiments/, examples/, tests/ and
# docs/ (scripts importing each other through sys.path or importlib, lazy imports counted), and
# no private name used outside its module.

REPO = PKG.parent
SCRIPT_DIRS = ("experiments", "examples", "tests", "docs")
LOADERS = ("spec_from_file_location", "run_path", "SourceFileLoader")  # load a file by its path


def repo_files(root: Path) -> dict[str, Path]:
    """Dotted name -> file: diffctrl's modules and packages, and each script folder's files as
    ``folder.name`` (a bare ``import name`` finds them through :func:`_parsed`'s folders)."""
    out = {}
    for p in sorted((root / "diffctrl").rglob("*.py")):
        rel = p.relative_to(root).with_suffix("")
        out[".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)] = p
    for d in SCRIPT_DIRS:
        for p in sorted((root / d).glob("*.py")):
            out[f"{d}.{p.stem}"] = p
    return out


def _parsed(path: Path):
    """(tree, the script folders a bare ``import x`` may find x in: the file's own, and those it
    puts on sys.path)."""
    tree = ast.parse(path.read_text())
    dirs = [path.parent.name] if path.parent.name in SCRIPT_DIRS else []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and ast.unparse(node.func) in ("sys.path.insert", "sys.path.append"):
            dirs += [c.value for c in ast.walk(node) if isinstance(c, ast.Constant) and c.value in SCRIPT_DIRS]
    return tree, dirs


def _resolver(files: dict, dirs: list):
    def resolve(name: str | None) -> Path | None:
        return next((files[c] for c in [name, *(f"{d}.{name}" for d in dirs)] if c in files), None) if name else None
    return resolve


def _from_module(node: ast.ImportFrom, package: tuple) -> str:
    """The module a ``from ... import`` names, a relative one resolved against ``package``."""
    if not node.level:
        return node.module
    return ".".join([*package[:len(package) - node.level + 1], *([node.module] if node.module else [])])


def imported_files(path: Path, files: dict, root: Path = REPO) -> set[Path]:
    """Every repository file ``path`` may import, at any depth: import statements (relative ones
    resolved), importlib.import_module / __import__ of a literal or an f-string prefix (with a
    non-literal argument: every module name among the file's strings), and files loaded by path
    (every script of a folder the file names)."""
    tree, dirs = _parsed(path)
    resolve, out = _resolver(files, dirs), set()
    strings = {c.value for c in ast.walk(tree) if isinstance(c, ast.Constant) and isinstance(c.value, str)}
    package = path.relative_to(root).parent.parts  # a module's package; an __init__'s own
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {resolve(a.name) for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = _from_module(node, package)
            out |= {resolve(f"{base}.{a.name}") or resolve(base) for a in node.names}
        elif isinstance(node, ast.Call) and node.args:
            func, arg = ast.unparse(node.func).rsplit(".", 1)[-1], node.args[0]
            if func in ("import_module", "__import__"):
                if isinstance(arg, ast.Constant):
                    out.add(resolve(arg.value))
                elif isinstance(arg, ast.JoinedStr) and isinstance(arg.values[0], ast.Constant):
                    out |= {resolve(arg.values[0].value + s) for s in strings}
                else:
                    out |= {resolve(s) for s in strings if "." in s}
            elif func in LOADERS:
                out |= {p for name, p in files.items() if name.split(".")[0] in strings & set(SCRIPT_DIRS)}
    return {p for p in out if p is not None and p != path}


def import_circles(root: Path) -> list[list[str]]:
    """Each import circle among the repository's files (one per strongly connected set)."""
    files = repo_files(root)
    graph = {p: sorted(imported_files(p, files, root)) for p in sorted(set(files.values()))}
    index, low, stack, circles = {}, {}, [], []

    def visit(v):  # Tarjan
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = stack[stack.index(v):]
            del stack[stack.index(v):]
            if len(part) > 1:
                circles.append(sorted(p.relative_to(root).as_posix() for p in part))

    for v in graph:
        if v not in index:
            visit(v)
    return circles


def test_no_import_circle_anywhere_in_the_repository():
    assert import_circles(REPO) == []


def write_tree(root: Path, files: dict) -> Path:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


@pytest.mark.parametrize("case", [
    # two scripts, one on the other's sys.path entry (experiments/profile_jaka.py <-> jaka_terms_ab.py was one)
    {"experiments/a.py": "import sys\nsys.path.insert(0, 'x')\nimport b\n",
     "experiments/b.py": "def f():\n    import a\n"},
    # a script reaching the tests' folder through sys.path, a test importing the script back
    {"experiments/a.py": "import sys\nsys.path.insert(0, str(ROOT / 'tests'))\nimport cases\n",
     "tests/cases.py": "import experiments.a\n"},
    # a lazy importlib import in the library, and a relative import back
    {"diffctrl/__init__.py": "", "diffctrl/p/__init__.py": "", "diffctrl/p/x.py": "from . import y\n",
     "diffctrl/p/y.py": "import importlib\ndef f():\n    return importlib.import_module('diffctrl.p.x')\n"},
], ids=["scripts", "tests", "lazy"])
def test_import_circles_are_found(tmp_path, case):
    assert len(import_circles(write_tree(tmp_path, case))) == 1


# A private name (one underscore) belongs to its module: a name another module needs is public,
# with a docstring.  tests/ are held to it too: a test reaching a private name pins a detail that
# the module may change, so what a test needs is public or tested through what is.
def private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(root: Path) -> list[tuple[str, str, int, str]]:
    """(file, private name, line, what) for each private name a repository file takes from another
    one: ``from m import _x``, ``import m._x``, ``m._x`` / ``m.sub._x`` on a name bound to a
    repository module (by import or ``importlib.import_module("...")``), ``getattr(m, "_x")`` and
    the like."""
    files, out = repo_files(root), []
    for path in sorted(set(files.values())):
        tree, dirs = _parsed(path)
        resolve, bound, rel = _resolver(files, dirs), {}, path.relative_to(root).as_posix()
        package = path.relative_to(root).parent.parts
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if resolve(a.name):  # "import a.b" binds a, "import a.b as c" binds c to a.b
                        top = a.name.split(".")[0]
                        bound[a.asname or top] = a.name if a.asname else top
                        out += [(rel, part, node.lineno, a.name) for part in a.name.split(".") if private(part)]
            elif isinstance(node, ast.ImportFrom):
                base = _from_module(node, package)
                for a in node.names:
                    if resolve(f"{base}.{a.name}"):
                        bound[a.asname or a.name] = f"{base}.{a.name}"
                    if private(a.name) and (resolve(base) or resolve(f"{base}.{a.name}")) not in (None, path):
                        out.append((rel, a.name, node.lineno, f"from {base} import {a.name}"))
            elif isinstance(node, ast.Assign) and isinstance(node.value, ast.Call) and node.value.args \
                    and ast.unparse(node.value.func).endswith("import_module") \
                    and isinstance(node.value.args[0], ast.Constant) and resolve(node.value.args[0].value):
                bound.update({t.id: node.value.args[0].value for t in node.targets if isinstance(t, ast.Name)})

        def module_of(expr) -> str | None:  # the module a chain of names denotes, if a repository one
            chain = ast.unparse(expr).split(".")
            if chain[0] not in bound or not all(c.isidentifier() for c in chain):
                return None
            name = ".".join([bound[chain[0]], *chain[1:]])
            return name if resolve(name) not in (None, path) else None

        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and private(node.attr) and module_of(node.value):
                out.append((rel, node.attr, node.lineno, f"{ast.unparse(node.value)}.{node.attr}"))
            elif isinstance(node, ast.Call) and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant) \
                    and isinstance(node.args[1].value, str) and private(node.args[1].value) \
                    and module_of(node.args[0]):
                out.append((rel, node.args[1].value, node.lineno, ast.unparse(node)))
    return sorted(set(out))


def test_no_private_name_used_outside_its_module():
    allowed: dict = {}  # (file, name) -> the public name proposed, while one is being made public
    uses = private_uses(REPO)
    assert [f"{f}:{line}: {what}" for f, name, line, what in uses if (f, name) not in allowed] == []
    assert sorted(set(allowed) - {(f, name) for f, name, *_ in uses}) == [], "fixed: remove from the allow-list"


@pytest.mark.parametrize("text", [
    "from diffctrl.m import _x\n", "from diffctrl import m\nm._x()\n", "import diffctrl.m as mm\nmm._x\n",
    "import diffctrl.m\ndiffctrl.m._x\n", "from diffctrl import p\np.m._x\n", "import diffctrl._m\n",
    "import importlib\nm = importlib.import_module('diffctrl.m')\nm._x\n",
    "from diffctrl import m\ngetattr(m, '_x')\n",
    f"import sys\nsys.path.insert(0, str(ROOT / '{SCRIPT_DIRS[0]}'))\nimport s\ns._x\n"])
def test_private_uses_are_found(tmp_path, text):
    root = write_tree(tmp_path, {"diffctrl/__init__.py": "", "diffctrl/m.py": "def _x(): pass\n_x()\n",
                                 "diffctrl/_m.py": "", "diffctrl/p/__init__.py": "", "diffctrl/p/m.py": "_x = 1\n",
                                 "experiments/s.py": "_x = 1\n", "tests/t.py": text,
                                 "tests/ok.py": "import os\nfrom diffctrl import m\nos._exit\nm.__doc__\n"})
    assert [use[:2] for use in private_uses(root)] == [("tests/t.py", "_m" if "diffctrl._m" in text else "_x")]


def test_no_file_over_400_lines():
    long = {str(p.relative_to(PKG)): n for p in PKG.rglob("*.py") if (n := len(p.read_text().splitlines())) > 400}
    # tuning.py and sweeps.py are split into packages by the engines' own redesign step
    long.pop("tuning.py", None), long.pop("sweeps.py", None)
    assert not long, long


# ----------------------------------------------------------------------------------------------
# Each field declared once: the section schema, the params builder and the tuner list agree.

KIND_CONFIGS = [{}, {"kind": "nn_adaptive", "centers": 2}, {"kind": "robust_adaptive"},
                {"kind": "fuzzy_adaptive", "memberships": 2}, {"kind": "pd_gravity"}, {"kind": "computed_torque"}]
SHORT = ["run.horizon=0.5", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"]


def kind_config(controller: dict, *overrides) -> dict:
    raw = config.load_raw(None, SHORT + list(overrides))
    if controller:
        raw["controller"], raw["task"] = controller, {"constraint": [100.0, 100.0]}
    return config.validate(raw)


def traceable_fields(cfg):
    return [f"{sec}.{key}" for sec in config.SECTIONS for key, f in config.section_fields(cfg, sec).items()
            if not f.static and f.kind != "matrix"
            and not (sec == "task" and cfg["task"]["follow_k_a"]) and not (sec == "noise" and not cfg["noise"]["enabled"])]


def test_tunable_fields_are_the_declared_ones():
    assert config.tunable_fields() == ("observer.l1", "observer.l2", "observer.l3", "observer.ndo_c1",
                                       "observer.ndo_c2", "controller.k_a", "controller.k1", "controller.K")
    for path in config.tunable_fields():
        f = config.field_schema(None, path)
        assert f.positive and not f.static  # tuned in log space


@pytest.mark.parametrize("controller", KIND_CONFIGS, ids=lambda c: c.get("kind", "blf"))
@pytest.mark.parametrize("noise", [False, True])
def test_every_traceable_field_reaches_the_params(controller, noise):
    """Changing any declared traceable field changes the built params (no field is dropped), and
    every leaf the builder fills comes from the config (none forgotten: the build succeeds)."""
    cfg = kind_config(controller, f"noise.enabled={str(noise).lower()}")
    fields = traceable_fields(cfg)
    build = config.param_builder(cfg, fields, partial=True)
    base = jax.tree.leaves(build({}))
    for path in fields:
        v = np.asarray(config.get_field(cfg, path), np.float64)
        changed = jax.tree.leaves(build({path: v * 1.1 + 0.05}))
        assert any(not np.array_equal(a, b) for a, b in zip(base, changed)), f"{path} does not reach the params"


@pytest.mark.parametrize("path", config.tunable_fields())
def test_gradient_through_the_builder_of_a_tunable_field(path):
    cfg = config.load(overrides=SHORT).config
    build = config.param_builder(cfg, [path])
    x0 = jnp.asarray(config.get_field(cfg, path), jnp.float32)
    g = jax.grad(lambda x: sum(jnp.sum(leaf) for leaf in jax.tree.leaves(build({path: x}))))(x0)
    assert np.all(np.asarray(g) != 0)


def test_schema_and_component_defaults_agree():
    """The params built from the defaults equal the component's own parameter values (Table 1)."""
    from diffctrl.plants import two_link

    p = config.load(overrides=SHORT).params
    table1 = two_link.default_params(jnp.float32)
    # the true model is the nominal one (no err_*): its masses and lengths are Table 1's
    for name in table1._fields:
        assert float(getattr(p.plant.model, name)) == pytest.approx(float(getattr(table1, name)))
    assert np.asarray(p.controller.k1).tolist() == [100.0, 100.0]
    assert np.asarray(p.observer.ndo.c2).tolist() == [400.0, 400.0]
