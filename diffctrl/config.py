"""TOML configs -> validated, frozen run config + parameter pytrees.

A config is a TOML document with sections ``run``, ``plant``, ``disturbance``, ``noise``,
``actuator``, ``observer``, ``controller``, ``reference`` and ``task`` (see
``configs/two_link_paper.toml``, which is also the packaged default).  Jobs may add their own
top-level sections (``tune``, ``sweep``, ...), validated by the job.

Plants and controllers are chosen by ``kind``; each kind registers its schema and a builder
in :data:`PLANTS` / :data:`CONTROLLERS`, so new kinds plug in without touching the loop.

Every error is a :class:`ConfigError` with a one-line message naming the field and the value.
"""
from __future__ import annotations

import copy
import dataclasses
import importlib
import importlib.resources
import json
import math
import tomllib
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import actuators, core, references
from diffctrl.controllers import blf
from diffctrl.disturbances import DisturbanceParams
from diffctrl.observers import hybrid, levant, ndo
from diffctrl.plants import two_link

DEFAULT_CONFIG = "two_link_paper.toml"


class ConfigError(ValueError):
    """A user mistake in a config: the message is one line naming the field and the value."""


# ----------------------------------------------------------------------------------------------
# A tiny schema language.


@dataclasses.dataclass(frozen=True)
class Field:
    kind: str  # "float" | "int" | "bool" | "str" | "vec" (n floats, scalar broadcast) | "matrix"
    default: Any = None  # None: required
    positive: bool = False
    nonneg: bool = False
    choices: tuple = ()
    doc: str = ""


def _fmt(v) -> str:
    return repr(v) if isinstance(v, str) else str(v)


def _check(path: str, f: Field, v, n: int | None):
    def bad(msg):
        raise ConfigError(f"{path} {msg}, got {_fmt(v)}")

    is_num = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool)
    if f.kind == "float":
        if not is_num(v):
            bad("must be a number")
        v = float(v)
        if not math.isfinite(v):
            bad("must be finite")
    elif f.kind == "int":
        if not isinstance(v, int) or isinstance(v, bool):
            bad("must be an integer")
    elif f.kind == "bool":
        if not isinstance(v, bool):
            bad("must be true or false")
    elif f.kind == "str":
        if not isinstance(v, str):
            bad("must be a string")
        if f.choices and v not in f.choices:
            bad(f"must be one of {', '.join(f.choices)}")
        return v
    elif f.kind in ("vec", "matrix") and v == [] and f.default == []:
        return []  # optional, unset
    elif f.kind == "vec":
        if is_num(v):
            v = [float(v)] * (n or 1)
        if not (isinstance(v, list) and all(is_num(x) for x in v)):
            bad(f"must be a number or a list of {n} numbers")
        if n is not None and len(v) != n:
            bad(f"must have {n} entries (one per joint)")
        v = [float(x) for x in v]
        if not all(math.isfinite(x) for x in v):
            bad("must be finite")
    elif f.kind == "matrix":
        if not (isinstance(v, list) and all(isinstance(r, list) and all(is_num(x) for x in r) for r in v)):
            bad("must be a list of lists of numbers")
        if n is not None and len(v) != n:
            bad(f"must have {n} rows (one per joint)")
        if len({len(r) for r in v}) > 1:
            bad("must have rows of equal length")
        return [[float(x) for x in r] for r in v]
    vals = v if isinstance(v, list) else [v]
    if f.positive and not all(x > 0 for x in vals):
        bad("must be > 0")
    if f.nonneg and not all(x >= 0 for x in vals):
        bad("must be >= 0")
    return v


def validate_section(name: str, raw: dict, schema: dict[str, Field], n: int | None,
                     allow_sub: tuple = ()) -> dict:
    """Fill defaults, reject unknown keys, check types and signs."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{name} must be a table, got {_fmt(raw)}")
    out = {}
    for key in raw:
        if key not in schema and key not in allow_sub:
            raise ConfigError(f"unknown key {name}.{key} (known: {', '.join(sorted(schema))})")
    for key, f in schema.items():
        if key in raw:
            out[key] = _check(f"{name}.{key}", f, raw[key], n)
        elif f.default is None:
            raise ConfigError(f"missing required key {name}.{key}")
        else:
            out[key] = _check(f"{name}.{key}", f, copy.deepcopy(f.default), n)
    for key in allow_sub:
        if key in raw:
            out[key] = raw[key]
    return out


# ----------------------------------------------------------------------------------------------
# Schemas of the shared sections.

RUN = {
    "horizon": Field("float", 20.0, positive=True, doc="simulated time (s)"),
    "dt": Field("float", 1e-4, positive=True, doc="control period (s)"),
    "substeps": Field("int", 1, positive=True, doc="RK4 steps per control period"),
    "sample_every": Field("int", 1, positive=True, doc="position sampled every N control steps"),
    "steady_start": Field("float", 5.0, nonneg=True, doc="start of the steady-state window (s)"),
    "save_every": Field("int", 100, positive=True, doc="trajectory decimation for plots"),
    "dtype": Field("str", "float32", choices=("float32", "float64")),
    "seed": Field("int", 0, nonneg=True, doc="in [0, 2^32)"),
    "unroll": Field("int", 1, positive=True, doc="lax.scan unroll factor"),
}
DISTURBANCE = {
    "amplitude": Field("vec", [10.0, 10.0], doc="N·m, Eq. (48)"),
    "rise_rate": Field("float", 0.28, nonneg=True, doc="1/s"),
    "omega": Field("vec", [0.5 * math.pi] * 2, doc="rad/s"),
    "phase": Field("vec", [0.0, 0.5 * math.pi], doc="rad"),
}
NOISE = {"position_std": Field("float", 0.0, nonneg=True, doc="rad")}
ACTUATOR = {
    "deadzone": Field("str", "paper", choices=actuators.DEADZONE_FORMS),
    "b_r": Field("vec", 2.5), "b_l": Field("vec", -4.5),
    "m_r": Field("vec", 1.0, positive=True), "m_l": Field("vec", 1.0, positive=True),
    "compensate": Field("bool", True),
    "nominal_b_r": Field("vec", [], doc="compensator's b_r (default: b_r)"),
    "nominal_b_l": Field("vec", [], doc="compensator's b_l (default: b_l)"),
    "saturation": Field("bool", True),
    "tau_max": Field("vec", 50.0, positive=True, doc="N·m"),
    "hysteresis": Field("bool", False),
    "hysteresis_a": Field("vec", 1.0, nonneg=True),
    "hysteresis_c": Field("vec", 1.0, positive=True),
    "hysteresis_b": Field("vec", 0.8, nonneg=True),
}
OBSERVER = {
    "l1": Field("vec", 10.0, positive=True), "l2": Field("vec", 15.0, positive=True),
    "l3": Field("vec", 15.0, positive=True),
    "lipschitz": Field("vec", 100.0, positive=True, doc="L of the Lipschitz scaling"),
    "ndo_c1": Field("vec", 40.0, positive=True), "ndo_c2": Field("vec", 400.0, positive=True),
    "use_ndo": Field("bool", True), "model_input": Field("bool", True),
    "smooth": Field("bool", False),
    "eps": Field("float", 1e-2, positive=True, doc="smoothing time scale (s), smooth = true only"),
    "aligned": Field("bool", True, doc="controller gets the estimate at t_k (false: the prediction for t_k+1)"),
}
REFERENCE = {
    "kind": Field("str", "sum_of_sines", choices=("sum_of_sines",)),
    "preset": Field("str", "paper_51", choices=("paper_51", "paper_54", "custom")),
    "offset": Field("vec", []), "amplitude": Field("matrix", []),
    "omega": Field("matrix", []), "phase": Field("matrix", []),
}
TASK = {"constraint": Field("vec", [], doc="output bound |q_i| < constraint_i (default: k_a)"),
        "track_fail_deg": Field("float", 720.0, positive=True,
                                doc="status 'tracking lost' when some |e_i| exceeds this in the steady window")}


# ----------------------------------------------------------------------------------------------
# Plants and controllers by kind.


class BuildContext(NamedTuple):
    """What a plant/controller builder gets besides its own section."""

    n: int
    dtype: Any
    dt: float
    substeps: int
    sample_every: int
    model: Any  # RigidBodyModel (nominal dynamics); None while the plant itself is built
    nominal: Any  # nominal model params; None while the plant itself is built
    cfg: dict  # the whole validated config (values may be traced arrays in build_params)


class PlantKind(NamedTuple):
    """A plant kind: schema, joint count, and two builders.

    ``make(sec, ctx) -> (component, model)`` is static (called once per config);
    ``params(sec, ctx, disturbance) -> (plant_params, nominal_model_params)`` must be traceable:
    it may only combine the section's values with jnp operations, because sweeps and the tuner
    call it with traced values.
    """

    schema: dict
    n_joints: Callable[[dict], int]
    make: Callable
    params: Callable
    check: Callable[[dict], None] = lambda sec: None  # extra host-side validation


class ControllerKind(NamedTuple):
    """A controller kind: ``make(sec, ctx) -> component`` (static), ``params(sec, ctx)``
    (traceable), and ``k_a(sec)``: the barrier bound the controller enforces, or None."""

    schema: dict
    make: Callable
    params: Callable
    k_a: Callable[[dict], list | None] = lambda sec: None


TWO_LINK = {
    "kind": Field("str", "two_link"),
    "m1": Field("float", 1.950, positive=True), "m2": Field("float", 1.835, positive=True),
    "l1": Field("float", 0.3035, positive=True), "l2": Field("float", 0.208, positive=True),
    "g": Field("float", 9.81, nonneg=True),
    "delta": Field("float", 0.2, doc="true = (1 + delta) nominal, Eq. (47)"),
    "err_m1": Field("float", 0.0, doc="relative error of the true m1 against the nominal"),
    "err_m2": Field("float", 0.0), "err_l1": Field("float", 0.0), "err_l2": Field("float", 0.0),
    "viscous": Field("vec", 0.0, nonneg=True),
    "q0": Field("vec", 0.0), "qd0": Field("vec", 0.0),
}


def _check_two_link(sec: dict):
    for key in ("delta", "err_m1", "err_m2", "err_l1", "err_l2"):
        if sec[key] <= -1.0:
            raise ConfigError(f"plant.{key} must be > -1 (true = (1 + {key}) nominal), got {sec[key]}")


def _two_link_params(sec: dict, ctx: BuildContext, disturbance: DisturbanceParams):
    a = lambda x: jnp.asarray(x, ctx.dtype)
    nominal = two_link.TwoLinkParams(m1=a(sec["m1"]), m2=a(sec["m2"]), l1=a(sec["l1"]),
                                     l2=a(sec["l2"]), g=a(sec["g"]))
    true = two_link.TwoLinkParams(m1=nominal.m1 * (1 + a(sec["err_m1"])), m2=nominal.m2 * (1 + a(sec["err_m2"])),
                                  l1=nominal.l1 * (1 + a(sec["err_l1"])), l2=nominal.l2 * (1 + a(sec["err_l2"])),
                                  g=nominal.g)
    params = two_link.PlantParams(model=true, delta=a(sec["delta"]), viscous=a(sec["viscous"]),
                                  disturbance=disturbance, q0=a(sec["q0"]), qd0=a(sec["qd0"]))
    return params, nominal


PLANTS: dict[str, PlantKind] = {
    "two_link": PlantKind(
        schema=TWO_LINK, n_joints=lambda sec: 2,
        make=lambda sec, ctx: (two_link.make_plant(two_link.PlantConfig(dt=ctx.dt, substeps=ctx.substeps)),
                               two_link.MODEL),
        params=_two_link_params, check=_check_two_link),
}

BLF = {
    "kind": Field("str", "blf"),
    "k_a": Field("vec", 100.0, positive=True, doc="barrier bound, Eq. (27)"),
    "k_1": Field("vec", 100.0, positive=True, doc="virtual-control gain, Eq. (32)"),
    "K": Field("vec", 5.0, positive=True, doc="diag K, Eq. (38)"),
    "compensate_disturbance": Field("bool", True),
}

# Kinds that live in their own module (imported on first use, so e.g. a 2-DOF run never imports
# mujoco): the module defines PLANT_KIND / CONTROLLER_KIND.
PLANT_MODULES: dict[str, str] = {"jaka": "diffctrl.plants.mjx_arm"}
CONTROLLER_MODULES: dict[str, str] = {
    # baselines of the paper's comparison (Table 3) and classical references
    "nn_adaptive": "diffctrl.controllers.nn_adaptive",
    "robust_adaptive": "diffctrl.controllers.robust_adaptive",
    "fuzzy_adaptive": "diffctrl.controllers.fuzzy_adaptive",
    "pd_gravity": "diffctrl.controllers.pd_gravity",
    "computed_torque": "diffctrl.controllers.computed_torque",
}


def plant_kind(name) -> PlantKind:
    if name not in PLANTS and name in PLANT_MODULES:
        PLANTS[name] = importlib.import_module(PLANT_MODULES[name]).PLANT_KIND
    if name not in PLANTS:
        raise ConfigError(f"plant.kind must be one of {', '.join(sorted({*PLANTS, *PLANT_MODULES}))}, got {_fmt(name)}")
    return PLANTS[name]


def controller_kind(name) -> ControllerKind:
    if name not in CONTROLLERS and name in CONTROLLER_MODULES:
        CONTROLLERS[name] = importlib.import_module(CONTROLLER_MODULES[name]).CONTROLLER_KIND
    if name not in CONTROLLERS:
        raise ConfigError(f"controller.kind must be one of "
                          f"{', '.join(sorted({*CONTROLLERS, *CONTROLLER_MODULES}))}, got {_fmt(name)}")
    return CONTROLLERS[name]


CONTROLLERS: dict[str, ControllerKind] = {
    "blf": ControllerKind(
        schema=BLF,
        make=lambda sec, ctx: blf.make_blf_controller(blf.BLFConfig(sec["compensate_disturbance"]), ctx.model),
        params=lambda sec, ctx: blf.BLFParams(k_a=jnp.asarray(sec["k_a"], ctx.dtype),
                                              k_1=jnp.asarray(sec["k_1"], ctx.dtype),
                                              K=jnp.asarray(sec["K"], ctx.dtype), model=ctx.nominal),
        k_a=lambda sec: sec["k_a"]),
}


# ----------------------------------------------------------------------------------------------
# Loading.

SECTIONS = ("run", "plant", "disturbance", "noise", "actuator", "observer", "controller",
            "reference", "task")


def packaged_config(name: str) -> Path:
    """Path of a config shipped inside the package (``diffctrl/configs/NAME``)."""
    return Path(str(importlib.resources.files("diffctrl.configs").joinpath(name)))


def default_config_text() -> str:
    return packaged_config(DEFAULT_CONFIG).read_text()


def parse_value(text: str):
    """A --set value: any TOML value (number, bool, list, quoted string); else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: dict, overrides: list[str] | None) -> dict:
    """Apply ``key.path=value`` overrides (values parsed as TOML) to a raw config dict."""
    raw = copy.deepcopy(raw)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"--set has an empty key part, got {item!r}")
        node = raw
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {key}: {p} is not a table")
        node[parts[-1]] = parse_value(text.strip())
    return raw


def load_raw(path: str | Path | None = None, overrides: list[str] | None = None) -> dict:
    """Read a TOML config (the packaged paper case when ``path`` is None) and apply overrides."""
    if path is None:
        text, where = default_config_text(), f"<default {DEFAULT_CONFIG}>"
    else:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {path}")
        text, where = p.read_text(), str(path)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: invalid TOML: {exc}") from None
    return apply_overrides(raw, overrides)


def validate(raw: dict, extra_sections: tuple[str, ...] = ()) -> dict:
    """Validate a raw config; returns the full config with every default filled in."""
    for name in raw:
        if name not in SECTIONS and name not in extra_sections:
            raise ConfigError(f"unknown section [{name}] (known: {', '.join(SECTIONS + extra_sections)})")
    cfg = {"run": validate_section("run", raw.get("run", {}), RUN, None)}
    run = cfg["run"]
    n_steps = run["horizon"] / run["dt"]
    if abs(n_steps - round(n_steps)) > 1e-6 * max(1.0, n_steps):
        raise ConfigError(f"run.horizon = {run['horizon']} is not a multiple of run.dt = {run['dt']}")
    if run["steady_start"] >= run["horizon"]:
        raise ConfigError(f"run.steady_start = {run['steady_start']} must be below run.horizon = {run['horizon']}")
    steps = int(round(n_steps))
    if math.ceil(run["steady_start"] / run["dt"] - 1e-9) >= steps:  # no step k with k dt >= steady_start
        raise ConfigError(f"run.steady_start = {run['steady_start']} leaves the steady window empty: the last step "
                          f"starts at {(steps - 1) * run['dt']:g} s (run.horizon = {run['horizon']}, run.dt = {run['dt']})")
    if run["seed"] >= 2 ** 32:
        raise ConfigError(f"run.seed must be in [0, 2^32), got {run['seed']}")
    if steps % run["save_every"]:
        raise ConfigError(f"run.save_every = {run['save_every']} must divide the {steps} steps of the horizon")

    plant_raw = raw.get("plant", {})
    pk = plant_kind(plant_raw.get("kind", "two_link"))
    n = pk.n_joints(plant_raw)
    cfg["plant"] = validate_section("plant", plant_raw, pk.schema, n)
    pk.check(cfg["plant"])
    cfg["disturbance"] = validate_section("disturbance", raw.get("disturbance", {}), DISTURBANCE, n)
    cfg["noise"] = validate_section("noise", raw.get("noise", {}), NOISE, n)
    cfg["actuator"] = validate_section("actuator", raw.get("actuator", {}), ACTUATOR, n)
    for side in ("b_r", "b_l"):
        if not cfg["actuator"]["nominal_" + side]:
            cfg["actuator"]["nominal_" + side] = list(cfg["actuator"][side])
    if any(r < l for r, l in zip(cfg["actuator"]["b_r"], cfg["actuator"]["b_l"])):
        raise ConfigError(f"actuator.b_r = {cfg['actuator']['b_r']} must be >= actuator.b_l = {cfg['actuator']['b_l']}")
    cfg["observer"] = validate_section("observer", raw.get("observer", {}), OBSERVER, n)

    ctrl_raw = raw.get("controller", {})
    ckind = ctrl_raw.get("kind", "blf")
    ck = controller_kind(ckind)
    cfg["controller"] = validate_section("controller", ctrl_raw, ck.schema, n)

    ref = validate_section("reference", raw.get("reference", {}), REFERENCE, None)
    if ref["preset"] != "custom":
        ref.update(references.paper_two_link() if ref["preset"] == "paper_51" else references.paper_jaka())
    for key in ("offset", "amplitude", "omega", "phase"):
        f = REFERENCE[key]
        ref[key] = _check(f"reference.{key}", f, ref[key], n)
    if not ref["amplitude"] or not (len(ref["amplitude"][0]) == len(ref["omega"][0]) == len(ref["phase"][0])):
        raise ConfigError(f"reference.amplitude, omega and phase must be {n} rows of equal length, "
                          f"got amplitude={ref['amplitude']}")
    cfg["reference"] = ref

    cfg["task"] = validate_section("task", raw.get("task", {}), TASK, n)
    k_a = ck.k_a(cfg["controller"])
    if not cfg["task"]["constraint"]:
        if k_a is None:
            raise ConfigError(f"task.constraint is required with controller.kind = {ckind!r}")
        cfg["task"]["constraint"] = list(k_a)
    xd_max = references.max_abs(_reference_params(ref, np.float64), run["horizon"])
    bound = np.asarray(k_a if k_a is not None else cfg["task"]["constraint"])
    field = "controller.k_a" if k_a is not None else "task.constraint"
    if np.any(bound <= xd_max):
        raise ConfigError(f"{field} = {list(map(float, bound))} must exceed max |x_d| = "
                          f"{[round(float(x), 4) for x in xd_max]} (BLF infeasible from the start)")
    q0 = np.asarray(cfg["plant"].get("q0", [0.0] * n))
    if np.any(np.abs(q0) >= bound):
        raise ConfigError(f"plant.q0 = {q0.tolist()} must lie inside {field} = {bound.tolist()}")
    for name in extra_sections:
        if name in raw:
            cfg[name] = raw[name]
    return cfg


def _reference_params(ref: dict, dtype) -> references.SumOfSinesParams:
    a = lambda x: jnp.asarray(x, dtype) if dtype is not np.float64 else np.asarray(x, np.float64)
    return references.SumOfSinesParams(offset=a(ref["offset"]), amplitude=a(ref["amplitude"]),
                                       omega=a(ref["omega"]), phase=a(ref["phase"]))


# ----------------------------------------------------------------------------------------------
# Building the loop.


class Sim(NamedTuple):
    """Everything one config describes: the wired loop, its params, the validated config."""

    loop: core.Loop
    params: core.LoopParams
    config: dict
    seed: int


def _dtype(cfg: dict):
    if cfg["run"]["dtype"] == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError('run.dtype = "float64" needs jax_enable_x64: call '
                          'jax.config.update("jax_enable_x64", True) first (the CLI does this)')
    return jnp.float64 if cfg["run"]["dtype"] == "float64" else jnp.float32


def _context(cfg: dict) -> BuildContext:
    run = cfg["run"]
    return BuildContext(n=plant_kind(cfg["plant"]["kind"]).n_joints(cfg["plant"]), dtype=_dtype(cfg),
                        dt=run["dt"], substeps=run["substeps"], sample_every=run["sample_every"],
                        model=None, nominal=None, cfg=cfg)


def build_loop(cfg: dict) -> core.Loop:
    """The static part: components and run config (no numbers that can be swept or tuned)."""
    run = cfg["run"]
    ctx = _context(cfg)
    plant, model = plant_kind(cfg["plant"]["kind"]).make(cfg["plant"], ctx)
    ctx = ctx._replace(model=model)
    act = cfg["actuator"]
    acfg = actuators.ActuatorConfig(deadzone=act["deadzone"], compensate=act["compensate"],
                                    hysteresis=act["hysteresis"], saturation=act["saturation"],
                                    inverse_humps=_inverse_humps(act))
    ob = cfg["observer"]
    ocfg = hybrid.HybridConfig(dt=ctx.dt, smooth=ob["smooth"], use_ndo=ob["use_ndo"],
                               model_input=ob["model_input"], sample_every=run["sample_every"],
                               aligned=ob["aligned"])
    controller = controller_kind(cfg["controller"]["kind"]).make(cfg["controller"], ctx)
    loop_cfg = core.LoopConfig(n_joints=ctx.n, dt=ctx.dt, n_steps=int(round(run["horizon"] / ctx.dt)),
                               sample_every=run["sample_every"], steady_start=run["steady_start"],
                               save_every=run["save_every"], noise=cfg["noise"]["position_std"] > 0,
                               unroll=run["unroll"], track_fail_deg=cfg["task"]["track_fail_deg"])
    return core.make_loop(loop_cfg, plant=plant, actuator=actuators.make_actuator(acfg),
                          observer=hybrid.make_hybrid_observer(ocfg, model), controller=controller,
                          reference=references.sum_of_sines)


def build_params(cfg: dict) -> core.LoopParams:
    """The numbers: a LoopParams pytree.  Traceable: ``cfg`` values may be jax arrays."""
    ctx = _context(cfg)
    a = lambda x: jnp.asarray(x, ctx.dtype)
    d = cfg["disturbance"]
    dist = DisturbanceParams(amplitude=a(d["amplitude"]), rise_rate=a(d["rise_rate"]),
                             omega=a(d["omega"]), phase=a(d["phase"]))
    plant_params, nominal = plant_kind(cfg["plant"]["kind"]).params(cfg["plant"], ctx, dist)
    ctx = ctx._replace(model=None, nominal=nominal)
    act = cfg["actuator"]
    dz = lambda br, bl: actuators.DeadzoneParams(b_r=a(br), b_l=a(bl), m_r=a(act["m_r"]), m_l=a(act["m_l"]))
    aparams = actuators.ActuatorParams(
        deadzone=dz(act["b_r"], act["b_l"]), deadzone_nominal=dz(act["nominal_b_r"], act["nominal_b_l"]),
        hysteresis=actuators.HysteresisParams(a=a(act["hysteresis_a"]), c=a(act["hysteresis_c"]),
                                              b=a(act["hysteresis_b"])),
        tau_max=a(act["tau_max"]))
    ob = cfg["observer"]
    oparams = hybrid.HybridParams(
        levant=levant.LevantParams(l1=a(ob["l1"]), l2=a(ob["l2"]), l3=a(ob["l3"]),
                                   lipschitz=a(ob["lipschitz"]), eps=a(ob["eps"])),
        ndo=ndo.NDOParams(c1=a(ob["ndo_c1"]), c2=a(ob["ndo_c2"])), model=nominal)
    cparams = controller_kind(cfg["controller"]["kind"]).params(cfg["controller"], ctx)
    return core.LoopParams(plant=plant_params, actuator=aparams, observer=oparams, controller=cparams,
                           reference=_reference_params(cfg["reference"], ctx.dtype),
                           constraint=a(cfg["task"]["constraint"]),
                           noise_std=a(cfg["noise"]["position_std"]))


def get_field(cfg: dict, path: str):
    """The value at ``section.key`` (e.g. ``"controller.k_1"``) of a validated config."""
    sec, _, key = path.partition(".")
    if sec not in cfg or not isinstance(cfg[sec], dict) or key not in cfg[sec]:
        raise ConfigError(f"unknown field {path!r}")
    return cfg[sec][key]


def field_schema(cfg: dict, path: str) -> Field | None:
    """The schema Field of ``section.key`` in a validated config (the plant's and controller's
    kind decide theirs), or None for a field without one."""
    sec, _, key = path.partition(".")
    schemas = {"run": RUN, "disturbance": DISTURBANCE, "noise": NOISE, "actuator": ACTUATOR,
               "observer": OBSERVER, "reference": REFERENCE, "task": TASK,
               "plant": plant_kind(cfg["plant"]["kind"]).schema,
               "controller": controller_kind(cfg["controller"]["kind"]).schema}
    return schemas.get(sec, {}).get(key)


def param_builder(cfg: dict, fields: list[str] | tuple[str, ...]) -> Callable[[dict], core.LoopParams]:
    """A traceable map {"section.key": value} -> LoopParams with those fields replaced.

    The values may be traced (under jit / vmap / grad), so sweeps and the tuner can draw or
    optimise any numeric field.  Per-joint fields take shape (n,) (or a scalar, broadcast).
    Fields that change the code path (kinds, flags, rates) cannot be set this way.
    """
    for path in fields:
        v = get_field(cfg, path)
        if isinstance(v, (bool, str)) or (isinstance(v, list) and v and isinstance(v[0], list)):
            raise ConfigError(f"{path} is not a numeric per-joint or scalar field")
    ctx = _context(cfg)

    def make(values: dict) -> core.LoopParams:
        c = copy.copy(cfg)
        for path, v in values.items():
            if path not in fields:
                raise ConfigError(f"param_builder: {path!r} was not declared")
            sec, _, key = path.partition(".")
            c[sec] = dict(c[sec])
            base = cfg[sec][key]
            v = jnp.asarray(v, ctx.dtype)
            if isinstance(base, list) and v.ndim == 0:
                v = jnp.broadcast_to(v, (len(base),))
            c[sec][key] = v
        return build_params(c)

    return make


def build(cfg: dict) -> Sim:
    """Build the loop and its parameter pytree from a *validated* config."""
    return Sim(loop=build_loop(cfg), params=build_params(cfg), config=cfg, seed=cfg["run"]["seed"])


def _inverse_humps(act: dict) -> int:
    """Paper deadzone: humps of D_r needed to reach 1.2 tau_max (hump k peaks near
    4 (3π/2 + 2πk − b_r))."""
    need = 1.2 * max(act["tau_max"])
    b_r = min(act["nominal_b_r"])
    k = 0
    while 4.0 * (math.pi / 2 + 2 * math.pi * (k + math.ceil((b_r - 1.5 * math.pi) / (2 * math.pi)))
                 - b_r) < need:
        k += 1
    return k + 2


def load(path: str | Path | None = None, overrides: list[str] | None = None,
         extra_sections: tuple[str, ...] = ()) -> Sim:
    """Read, validate and build a config in one call (the packaged paper case by default)."""
    return build(validate(load_raw(path, overrides), extra_sections))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(cfg: dict, header: str = "") -> str:
    """A config dict (sections of scalars/lists) as TOML text that :func:`load` reads back."""
    lines = [f"# {line}" for line in header.splitlines()]
    for name, sec in cfg.items():
        lines += ["", f"[{name}]"]
        lines += [f"{key} = {_toml_value(v)}" for key, v in sec.items()]
    return "\n".join(lines).lstrip("\n") + "\n"
