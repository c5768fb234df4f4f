"""Each config field is declared once, as a Field of its component's section: the schema's default,
the static config dataclass the component is built from, the params and the TOML writer all
derive from that one declaration (issue 24), and no field can be declared a second time."""
import ast
import dataclasses
import importlib
import importlib.util
import tomllib
import typing
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config, core, spec
from diffctrl.config import kinds
from diffctrl.config.build import context as build_context

PKG = Path(__file__).resolve().parents[1] / "diffctrl"
HAS_MUJOCO = importlib.util.find_spec("mujoco") is not None
# static fields that no component is built from: the section's ``finish`` consumes them
VALIDATION_ONLY: set = set()  # static fields only validation reads (reference.preset is in ReferenceConfig with blend_time)


def raw_for(section: str, name: str) -> dict:
    """The smallest raw config that selects kind ``name`` of ``section`` (else the defaults)."""
    if section == "plant" and name == "jaka":  # six joints: the packaged JAKA case
        return config.load_raw(config.packaged_config("jaka_paper.toml"), ["run.horizon=0.5", "run.steady_start=0.1"])
    raw = {"run": {"horizon": 0.5, "dt": 1e-3, "steady_start": 0.1, "save_every": 1}}
    if section == "controller":
        raw["controller"] = {"kind": name}
        if kinds.controller_kind(name).bound is None:
            raw["task"] = {"constraint": 100.0}
    return raw


def every_kind():
    """(section, kind name, Kind) for every registered kind (jaka only where mujoco is)."""
    out = [(s, s, k) for s, k in kinds.FIXED_KINDS.items()]
    out += [("plant", n, None) for n in kinds.PLANT_MODULES if n != "jaka" or HAS_MUJOCO]
    out += [("controller", n, None) for n in kinds.CONTROLLER_MODULES]
    return out


def resolve(section, name, kind):
    if kind is not None:
        return kind
    return (kinds.plant_kind if section == "plant" else kinds.controller_kind)(name)


@pytest.mark.parametrize("section,name,kind", every_kind(), ids=lambda x: x if isinstance(x, str) else "")
def test_schema_config_class_params_and_toml_derive_from_one_field(section, name, kind):
    kind = resolve(section, name, kind)
    cfg = config.validate(raw_for(section, name))
    sec = cfg[section]
    n = len(cfg["reference"]["offset"])

    # the schema: a key the raw config leaves out takes its Field's default (before ``finish``)
    given = raw_for(section, name).get(section, {})
    schema = config.validate_section(section, given, kind.fields, n)
    for key, f in kind.fields.items():
        if key not in given and not (isinstance(f.default, str) and f.default == spec.AUTO):
            assert schema[key] == config.check_value(f"{section}.{key}", f, f.default, n), f"{section}.{key}"

    # the static config: every static scalar field (kind and AUTO ones aside) is an attribute of
    # the component's config class, whose default *is* the Field's (the same Field object)
    statics = {k for k, f in kind.fields.items() if spec.in_config_class(k, f) and (section, k) not in VALIDATION_ONLY}
    if kind.config is None:
        assert not statics, f"{section} kind {name!r} has static fields {sorted(statics)} but no config class"
    else:
        declared = spec.config_fields(kind.config)
        assert set(declared) == statics
        for key, f in declared.items():
            assert f is kind.fields[key], f"{kind.config.__name__}.{key} is not the section's Field"
        defaults = {a.name: a.default for a in dataclasses.fields(kind.config)}
        assert {k: defaults[k] for k in declared} == {k: kind.fields[k].default for k in declared}
        ctx = build_context(cfg)
        built = kind.config.from_section(sec, ctx, **({"inverse_humps": 4} if section == "actuator" else {}))
        assert {k: getattr(built, k) for k in declared} == {k: sec[k] for k in declared}
        own = [a.name for a in dataclasses.fields(kind.config) if a.name not in declared]
        assert not set(own) & set(kind.fields), f"{kind.config.__name__} re-declares {set(own) & set(kind.fields)}"

    # the params: a traceable field with a path of its own fills that leaf with its value
    if section != "plant":
        loop_params = config.build_params(cfg)
        params = loop_params.plant.disturbance if section == "disturbance" else getattr(loop_params, section)
        for key, f in kind.fields.items():
            for path in f.paths(key):
                leaf = params
                for part in path.split("."):
                    leaf = getattr(leaf, part)
                np.testing.assert_array_equal(np.asarray(leaf), np.asarray(sec[key], np.float32), err_msg=path)

    # the TOML writer: what it writes is read back as the same section
    text = config.to_toml({s: cfg[s] for s in config.SECTIONS})
    assert config.validate(tomllib.loads(text))[section] == sec


def test_a_field_cannot_be_declared_twice_in_a_config_class():
    fields = {"aligned": spec.Field("bool", True), "gain": spec.Field("vec", 1.0, gt=0)}
    with pytest.raises(TypeError, match="aligned declared twice"):
        @spec.config_class(fields)
        class Twice:  # noqa: F841
            dt: float
            aligned: bool = True

    @spec.config_class(fields)
    class Once:
        dt: float

    assert Once(dt=0.1).aligned is True and not hasattr(Once(dt=0.1), "gain")  # traceable: params only
    assert Once.from_section({"aligned": False}, build_context(config.load(overrides=[
        "run.horizon=0.5", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"]).config)).dt == 1e-3


def test_a_loop_rate_cannot_have_a_default_in_a_config_class():
    with pytest.raises(TypeError, match="sample_every has a default of its own"):
        @spec.config_class({})
        class Rated:  # noqa: F841
            dt: float
            sample_every: int = 1


def config_classes():
    """(class, its section's Fields) for every component config class: each registered kind's,
    every dataclass of diffctrl.observers (the hybrid observer's stages: section [observer]) and
    LoopConfig."""
    import pkgutil

    from diffctrl import loopconfig, observers
    from diffctrl.observers import hybrid

    out = [(resolve(s, n, k).config, resolve(s, n, k).fields) for s, n, k in every_kind() if resolve(s, n, k).config]
    modules = [importlib.import_module(f"diffctrl.observers.{m.name}") for m in pkgutil.iter_modules(observers.__path__)]
    stages = {c for m in modules for c in vars(m).values() if isinstance(c, type) and dataclasses.is_dataclass(c)}
    out += [(c, hybrid.FIELDS) for c in sorted(stages - {c for c, _ in out}, key=lambda c: c.__qualname__)]
    out.append((core.LoopConfig, loopconfig.LOOP_FIELDS))
    return [pytest.param(c, f, id=f"{c.__module__.removeprefix('diffctrl.')}.{c.__qualname__}") for c, f in out]


@pytest.mark.parametrize("cls,fields", config_classes())
def test_no_config_class_gives_a_static_field_or_a_loop_rate_a_second_default(cls, fields):
    """A config class attribute named like a Field of its section is that Field (its default the
    Field's); one named like a loop rate (a BuildContext entry, a [run] field) has no default: the
    context or the caller gives it (before: HybridConfig / LevantConfig / ImplicitConfig
    sample_every = 1, LevantConfig.smooth = False, PlantConfig.substeps = 1, LoopConfig.save_every = 1)."""
    declared = spec.config_fields(cls)
    rates = set(spec.BuildContext._fields) | set(config.RUN)
    for a in dataclasses.fields(cls):
        if a.name in declared:
            assert declared[a.name] is fields.get(a.name), f"{cls.__qualname__}.{a.name} is not its section's Field"
        elif a.name in fields or a.name in rates:
            assert a.default is dataclasses.MISSING and a.default_factory is dataclasses.MISSING, \
                f"{cls.__qualname__}.{a.name} has a default of its own ({a.default!r})"


def test_a_config_class_checks_choices_and_bounds_of_its_fields():
    from diffctrl.observers import hybrid

    with pytest.raises(ValueError, match="HybridConfig.discretization must be one of explicit, implicit, kalman, got 'x'"):
        hybrid.HybridConfig(dt=1e-3, sample_every=1, discretization="x")
    fields = {"rows": spec.Field("int", 4, gt=0)}
    Rows = spec.config_class(fields)(type("Rows", (), {}))
    with pytest.raises(ValueError, match="Rows.rows must be > 0, got 0"):
        Rows(rows=0)


def _declaration_dicts(path: Path):
    """The dict literals assigned to FIELDS / RUN / NOISE / TASK in ``path``."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Dict):
            names = {t.id for t in node.targets if isinstance(t, ast.Name)}
            if names & {"FIELDS", "RUN", "NOISE", "TASK"}:
                yield sorted(names)[0], node.value


@pytest.mark.parametrize("path", sorted([*PKG.glob("**/*.py")]), ids=lambda p: str(p.relative_to(PKG)))
def test_no_key_declared_twice_in_one_section(path):
    """A dict literal keeps the last of two equal keys silently: refuse that in the declarations."""
    for name, d in _declaration_dicts(path):
        keys = [k.value for k in d.keys if isinstance(k, ast.Constant)]
        twice = sorted({k for k in keys if keys.count(k) > 1})
        assert not twice, f"{path.relative_to(PKG)}: {name} declares {twice} twice"


def test_the_loop_builds_from_the_declared_config_class():
    """The built observer follows observer.aligned through HybridConfig alone (no hand mapping)."""
    short = ["run.horizon=0.5", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"]
    a = config.load(overrides=short)
    b = config.load(overrides=short + ["observer.aligned=false"])

    def q_hat(sim):
        p, obs = sim.params, sim.loop.observer
        z = jnp.zeros_like(p.plant.q0)
        inputs = core.ObserverInput(y=z + 0.2, tau=z + 1.0, fresh=jnp.ones((), z.dtype))
        return np.asarray(obs.step(p.observer, obs.init(p.observer, z + 0.1), inputs)[1].q_hat)

    assert not np.array_equal(q_hat(a), q_hat(b))  # t_k's estimate vs the prediction for t_k+1


def test_the_loop_config_is_declared_by_the_run_noise_and_task_fields():
    """core.LoopConfig's rates and flags are the [run] / noise.enabled / [task] Fields themselves;
    the other static [run] fields shape only the build (horizon -> n_steps, ...)."""
    from diffctrl import loopconfig

    declared = spec.config_fields(core.LoopConfig)
    assert all(f is loopconfig.LOOP_FIELDS[k] for k, f in declared.items())
    assert declared["noise"] is config.NOISE["enabled"] and declared["delay"] is config.RUN["delay"]
    statics = {k for k, f in config.RUN.items() if spec.in_config_class(k, f)}
    assert statics - set(declared) == set(loopconfig.BUILD_ONLY)
    defaults = {a.name: a.default for a in dataclasses.fields(core.LoopConfig)}
    assert {k: defaults[k] for k in declared} == {k: f.default for k, f in declared.items()}
    sim = config.load(overrides=["run.horizon=0.5", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=5",
                                 "run.delay=1", "run.unroll=2", "noise.enabled=true", "task.track_tol_deg=3.0"])
    section = {"noise": lambda c: c["noise"]["enabled"]}
    for key in declared:
        want = section.get(key, lambda c: c["task" if key.startswith("track_") else "run"][key])(sim.config)
        assert getattr(sim.loop.config, key) == want, key
    assert sim.loop.config.save_every == 5 and sim.loop.config.n_steps == 500


def _params_types(t, seen=None):
    """``t`` and every NamedTuple nested in its annotations."""
    seen = set() if seen is None else seen
    if not (isinstance(t, type) and issubclass(t, tuple) and hasattr(t, "_fields")) or t in seen:
        return seen
    seen.add(t)
    for h in typing.get_type_hints(t).values():
        _params_types(h, seen)
    return seen


@pytest.mark.parametrize("section,name,kind", every_kind(), ids=lambda x: x if isinstance(x, str) else "")
def test_no_params_leaf_of_a_field_has_a_second_default(section, name, kind):
    """A traceable field's default is its Field's: the params NamedTuple leaf it fills has none
    (KalmanParams.coulomb / coulomb_vel repeated kf_coulomb's 0 and kf_coulomb_vel's 0.01)."""
    kind = kind or (kinds.plant_kind(name) if section == "plant" else kinds.controller_kind(name))
    if getattr(kind, "params_type", None) is None:
        pytest.skip("no params NamedTuple of its own (the plant's params come from its params function)")
    types = _params_types(kind.params_type)
    by_name = {t.__name__: t for t in types}
    twice = []
    for key, f in kind.fields.items():
        for path in f.paths(key):
            t, *heads, leaf = [kind.params_type, *path.split(".")]
            for h in heads:
                t = typing.get_type_hints(t)[h]
            if leaf in getattr(t, "_field_defaults", {}):
                twice.append(f"{t.__name__}.{leaf} (field {section}.{key})")
    assert not twice and by_name, f"params leaves with a default of their own: {twice}"


def test_the_tune_table_is_declared_once_by_its_schema():
    """Every [tune] key is an attribute of Settings typed and defaulted by its SCHEMA Field (the
    class repeated seven defaults: aggregate, cvar_alpha, rollout_clip, limit_penalty, limit_ref,
    allow_plant, normalize), and a key declared in the class body too is refused."""
    from diffctrl.tune import settings

    attrs = {f.name: f for f in dataclasses.fields(settings.Settings)}
    for key, f in settings.SCHEMA.items():
        assert attrs[key].metadata.get("field") is f and attrs[key].default == f.default, key
    assert not [k for k in attrs if k not in settings.SCHEMA and "field" in attrs[k].metadata]
    parsed = settings.parse_settings({})
    assert all(getattr(parsed, k) == f.default for k, f in settings.SCHEMA.items())
    with pytest.raises(TypeError, match="lr declared twice"):
        settings.schema_fields(type("Twice", (), {"__annotations__": {"lr": float}, "lr": 0.1}))
