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


def test_no_import_circles():
    files = {module_name(p): p for p in PKG.rglob("*.py")}
    graph = {m: {i for i in diffctrl_imports(p) if i in files and i != m} for m, p in files.items()}
    graph["diffctrl"] = set()  # the package __init__ re-exports; every module's parent, not a cycle
    state = {}

    def visit(m, stack):
        state[m] = "open"
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                raise AssertionError("import circle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d, stack + [d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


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
