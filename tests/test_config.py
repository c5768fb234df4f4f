"""Config validation: every user mistake is one line naming the field and the value, exit 2."""
import subprocess
import sys
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config

ROOT = Path(__file__).resolve().parents[1]

BAD = [
    (["controller.kk=1"], "unknown key controller.kk"),
    (["controller.K='abc'"], "controller.K must be a number or a list of 2 numbers, got 'abc'"),
    (["controller.K=[5.0, -1.0]"], "controller.K must be > 0, got [5.0, -1.0]"),
    (["observer.l2=0"], "observer.l2 must be > 0, got [0.0, 0.0]"),
    (["run.dt=0"], "run.dt must be > 0, got 0"),
    (["run.dt=-1e-4"], "run.dt must be > 0, got -0.0001"),
    (["controller.k_a=2.0"], "controller.k_a = [2.0, 2.0] must exceed max |x_d| = [3.0, 2.0]"),
    (["run.dt=1e-4", "run.horizon=1.00005"], "run.horizon = 1.00005 is not a multiple of run.dt = 0.0001"),
    (["observer.smooth=3"], "observer.smooth must be true or false, got 3"),
    (["run.substeps=1.5"], "run.substeps must be an integer, got 1.5"),
    (["actuator.deadzone='cubic'"], "actuator.deadzone must be one of none, paper, linear, got 'cubic'"),
    (["controller.K=[1.0, 2.0, 3.0]"], "controller.K must have 2 entries (one per joint), got [1.0, 2.0, 3.0]"),
    (["bogus.x=1"], "unknown section [bogus]"),
    (["controller.kind='nope'"], "controller.kind must be one of"),
    (["plant.q0=[0.0, 150.0]"], "plant.q0 = [0.0, 150.0] must lie inside controller.k_a"),
    (["plant.delta=-1.5"], "plant.delta must be > -1"),
    (["noise.position_std=-1.0"], "noise.position_std must be >= 0, got -1.0"),
    (["run.steady_start=30.0"], "run.steady_start = 30.0 must be below run.horizon = 20.0"),
    (["controller.K"], "--set expects key=value, got 'controller.K'"),
]


@pytest.mark.parametrize("overrides,message", BAD)
def test_bad_config_message(overrides, message):
    with pytest.raises(config.ConfigError) as exc:
        config.load(overrides=overrides)
    text = str(exc.value)
    assert message in text and "\n" not in text, text


def run_cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "diffctrl.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.mark.parametrize("overrides,message", [BAD[1], BAD[4], BAD[6], BAD[7]])
def test_cli_bad_config_exits_2_with_one_line(overrides, message, tmp_path):
    r = run_cli("simulate", "--out", str(tmp_path), *sum((["--set", o] for o in overrides), []))
    assert r.returncode == 2, r
    lines = [l for l in r.stderr.splitlines() if l.strip() and "warp" not in l.lower()]
    assert lines == [f"error: {message}"] or (len(lines) == 1 and message in lines[0]), r.stderr
    assert "Traceback" not in r.stderr


def test_cli_missing_and_malformed_files(tmp_path):
    r = run_cli("simulate", "--config", str(tmp_path / "none.toml"))
    assert r.returncode == 2 and "config file not found" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nhorizon = 1")
    r = run_cli("simulate", "--config", str(bad))
    assert r.returncode == 2 and "invalid TOML" in r.stderr and "Traceback" not in r.stderr


def test_cli_simulate_writes_metrics(tmp_path):
    import json

    r = run_cli("simulate", "--out", str(tmp_path), "--no-plots", "--set", "run.horizon=0.5",
                "--set", "run.dt=1e-3", "--set", "run.steady_start=0.1", "--set", "run.save_every=1")
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("mae_deg", "mae_steady_deg", "rmse_deg", "max_abs_q", "k_a", "constraint_violated",
                "tau_peak", "status", "config", "seed", "versions"):
        assert key in m, key
    # the window t in [0.1, 0.5] s lies in the start-up transient (28 / 6 deg mean error): not tracking
    assert m["status"] == "not tracking" and m["config"]["run"]["horizon"] == 0.5 and m["versions"]["jax"]


def test_one_copy_of_each_packaged_config():
    """The configs live in diffctrl/configs only (shipped as package data); `--config NAME` and the
    old `--config configs/NAME` resolve to them."""
    assert not (ROOT / "configs").exists()
    names = {p.name for p in config.packaged_configs()}
    assert {"two_link_paper.toml", "compare_two_link.toml", "jaka_paper.toml", "jaka_1khz.toml",
            "sweep_two_link.toml", "tune_two_link.toml"} <= names
    for spelling in ("tune_two_link.toml", "tune_two_link", "configs/tune_two_link.toml"):
        assert config.resolve_config(spelling) == config.packaged_config("tune_two_link.toml")
    with pytest.raises(config.ConfigError, match="config file not found: elsewhere/tune_two_link.toml"):
        config.resolve_config("elsewhere/tune_two_link.toml")


def test_every_shipped_config_validates():
    for path in config.packaged_configs():
        raw = config.load_raw(path)
        extra = tuple(k for k in raw if k not in config.SECTIONS)
        config.validate(raw, extra)


MORE_BAD = [
    (["run.seed=-1"], "run.seed must be in [0, 4294967296), got -1"),
    (["run.seed=4294967296"], "run.seed must be in [0, 4294967296), got 4294967296"),
    (["reference.preset='custom'", "reference.amplitude=[[1.0], [1.0]]", "reference.omega=[[1.0], [1.0]]",
      "reference.phase=[[0.0], [0.0]]"], "reference.offset is required with reference.preset = 'custom'"),
    (["reference.preset='custom'", "reference.offset=[0.0, 0.0]", "reference.amplitude=[[1.0], [nan]]",
      "reference.omega=[[1.0], [1.0]]", "reference.phase=[[0.0], [0.0]]"], "reference.amplitude must be finite"),
    (["reference.preset='custom'", "reference.offset=[0.0, 0.0]", "reference.amplitude=[[1.0], [1.0]]",
      "reference.omega=[[inf], [1.0]]", "reference.phase=[[0.0], [0.0]]"], "reference.omega must be finite"),
    (["noise.position_std=1e-4"], "noise.position_std = 0.0001 needs noise.enabled = true"),
    (["plant.err_l2=-1.0"], "plant.err_l2 must be > -1, got -1.0"),
    (["task.constraint=[3.5, 3.5]", "task.follow_k_a=true"], "task.constraint = [3.5, 3.5] differs from controller.k_a"),
    (["actuator.inverse_span=40.0"], "actuator.inverse_span = 40.0 must be >= max actuator.tau_max = 50.0"),
    # issue 25: more steps than the int32 step counter holds, named by the fields the user set
    (["run.horizon=3e5", "run.dt=1e-4", "run.steady_start=0.2", "run.save_every=1000000"],
     "run.horizon = 300000 s at run.dt = 0.0001 s is 3000000000 control steps: at most 2147483647"),
    (["run.horizon=214748.3648", "run.dt=1e-4", "run.save_every=1"], "is 2147483648 control steps"),
    (['a."b.c=1'], "--set expects key=value, got 'a.\"b.c=1'"),
    (['run."dt=1e-3'], "--set expects key=value"),
    (["run.'dt'x=1e-3"], "--set run.'dt'x: not a dotted key"),
]


@pytest.mark.parametrize("overrides,message", MORE_BAD)
def test_more_bad_config_messages(overrides, message):
    with pytest.raises(config.ConfigError) as exc:
        config.load(overrides=overrides)
    assert message in str(exc.value) and "\n" not in str(exc.value), str(exc.value)


def test_explicit_facts_are_kept():
    """task.follow_k_a and noise.enabled are config fields, not re-derived downstream."""
    cfg = config.load().config
    assert cfg["task"] == {"constraint": [100.0, 100.0], "follow_k_a": True, "track_fail_deg": 720.0,
                           "track_tol_deg": 1.0} and config.constraint_follows_k_a(cfg)
    assert cfg["noise"]["enabled"] is False and cfg["actuator"]["inverse_span"] == 60.0
    fixed = config.load(overrides=["task.constraint=[3.5, 3.5]"]).config
    assert fixed["task"]["follow_k_a"] is False
    # a validated config written back as TOML validates to itself
    back = config.validate(tomllib.loads(config.to_toml(cfg)))
    assert back == cfg


STATIC = ["run.dt", "run.steady_start", "run.horizon", "noise.enabled", "observer.smooth", "controller.kind",
          "actuator.inverse_span", "run.substeps"]


@pytest.mark.parametrize("path", STATIC)
def test_param_builder_refuses_static_fields(path):
    cfg = config.load().config
    with pytest.raises(config.ConfigError) as exc:
        config.param_builder(cfg, [path])
    assert path in str(exc.value) and "\n" not in str(exc.value)


def test_param_builder_refuses_noise_on_a_noise_free_loop():
    cfg = config.load().config
    with pytest.raises(config.ConfigError, match="noise.position_std cannot be set with noise.enabled = false"):
        config.param_builder(cfg, ["noise.position_std"])
    noisy = config.load(overrides=["noise.enabled=true"])
    assert noisy.loop.config.noise
    p = config.param_builder(noisy.config, ["noise.position_std"])({"noise.position_std": 0.05})
    assert float(p.noise_std) == pytest.approx(0.05)


def test_constraint_follows_a_traced_k_a():
    cfg = config.load().config
    p = config.param_builder(cfg, ["controller.k_a"])({"controller.k_a": jnp.asarray([7.0, 8.0])})
    assert np.asarray(p.constraint).tolist() == [7.0, 8.0]
    fixed = config.load(overrides=["task.constraint=[3.5, 3.5]"]).config
    p = config.param_builder(fixed, ["controller.k_a"])({"controller.k_a": 7.0})
    assert np.asarray(p.constraint).tolist() == [3.5, 3.5]


SCENARIO_BAD = [
    ({"plant.delta": {"dist": "uniform", "low": -1.5, "high": 0.0}},
     "plant.delta must be > -1, but dist = 'uniform' can draw -1.5"),
    ({"observer.lipschitz": {"dist": "normal", "mean": 100.0, "std": 10.0}},
     "observer.lipschitz must be > 0, but dist = 'normal' can draw -inf"),
    ({"noise.position_std": {"dist": "uniform", "low": 0.0, "high": 1e-5}},
     "noise.position_std cannot be set with noise.enabled = false"),
    ({"actuator.inverse_span": {"dist": "uniform", "low": 60.0, "high": 80.0}}, "actuator.inverse_span is static"),
    ({"task.constraint": {"dist": "uniform", "low": 5.0, "high": 6.0}}, "task.constraint follows controller.k_a"),
]


@pytest.mark.parametrize("vary,message", SCENARIO_BAD)
def test_scenarios_refuse_draws_outside_the_declared_fields(vary, message):
    from diffctrl import scenarios

    cfg = config.load().config
    with pytest.raises(config.ConfigError) as exc:
        scenarios.parse(cfg, vary, where="sweep.vary")
    assert message in str(exc.value) and "\n" not in str(exc.value), str(exc.value)


def test_static_config_sizes_the_inverse_not_the_limit():
    """A sweep over tau_max compiles the inverse table for the largest draw; tau_max itself and
    the noise flag stay as configured (no field is pushed to a maximum)."""
    from diffctrl import scenarios

    cfg = config.load(overrides=["noise.enabled=true"]).config
    spec = scenarios.parse(cfg, {"actuator.tau_max": {"dist": "uniform", "low": 40.0, "high": 100.0},
                                 "noise.position_std": {"dist": "uniform", "low": 0.0, "high": 1e-5}})
    c = scenarios.static_config(cfg, spec)
    assert c["actuator"]["inverse_span"] == pytest.approx(120.0) and c["actuator"]["tau_max"] == [50.0, 50.0]
    assert c["noise"] == cfg["noise"]


def test_set_reaches_a_quoted_dotted_key_inside_a_table():
    """Issue 25, defect 2: a part of a --set key in quotes is one key, dots and all (TOML's rule)."""
    raw = {"sweep": {"vary": {"plant.delta": {"dist": "uniform", "low": 0.0, "high": 0.1}}}}
    out = config.apply_overrides(raw, ['tune.init."controller.k1"=70.0', "sweep.vary.'plant.delta'.high=0.5",
                                       'tune.init."observer.l1"=[1.0, 2.0]', 'x."a=b".c = 1'])
    assert out["tune"]["init"] == {"controller.k1": 70.0, "observer.l1": [1.0, 2.0]}
    assert out["sweep"]["vary"]["plant.delta"] == {"dist": "uniform", "low": 0.0, "high": 0.5}
    assert out["x"] == {"a=b": {"c": 1}} and raw["sweep"]["vary"]["plant.delta"]["high"] == 0.1
    assert config.apply_overrides({}, ["run.dt=1e-3"]) == {"run": {"dt": 1e-3}}  # unquoted: as before


def test_unquoted_dotted_key_says_how_to_quote_it():
    from diffctrl import scenarios
    from diffctrl.tune.settings import parse_settings

    raw = config.apply_overrides({}, ["tune.init.controller.k1=70.0", "sweep.vary.plant.delta.high=0.5"])
    with pytest.raises(config.ConfigError) as exc:
        parse_settings({"fields": ["controller.k1"], **raw["tune"]})
    assert str(exc.value).startswith("tune.init.controller.k1: a field name in [tune.init] is one key with a dot")
    assert """--set 'tune.init."controller.k1"=...'""" in str(exc.value)
    with pytest.raises(config.ConfigError) as exc:
        scenarios.parse(config.validate({}), raw["sweep"]["vary"], where="sweep.vary")
    assert """--set 'sweep.vary."plant.delta".high=...'""" in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("raw,message", [
    ({"cmaes": {"popsize": 1}}, "tune.cmaes.popsize = 1: CMA-ES needs at least 2 candidates"),
    ({"budget": 2 ** 63}, "tune.budget must be in [0, 2147483648), got 9223372036854775808"),
    ({"steps": 2 ** 40}, "tune.steps must be in (0, 2147483648)"),
])
def test_tune_sizes_are_bounded(raw, message):
    from diffctrl.tune.settings import parse_settings

    with pytest.raises(config.ConfigError, match=None) as exc:
        parse_settings(raw)
    assert message in str(exc.value), str(exc.value)


def test_sweep_size_is_bounded():
    from diffctrl import sweep as sweeps

    raw = {"sweep": {"n": 2 ** 63, "vary": {"plant.delta": {"dist": "uniform", "low": 0.0, "high": 0.1}}}}
    with pytest.raises(config.ConfigError, match=r"sweep.n must be in \(0, 2147483648\), got 9223372036854775808"):
        sweeps.from_raw(raw)


def test_paths_the_file_system_refuses_are_one_line(tmp_path):
    from diffctrl import errors, io

    with pytest.raises(config.ConfigError, match="cannot read config file .*File name too long"):
        config.load(tmp_path / ("a" * 300 + ".toml"))
    with pytest.raises(errors.RunFolderError, match="cannot write to output folder .*File name too long"):
        io.prepare_folder(tmp_path / ("a" * 300))


@pytest.mark.parametrize("value,message", [
    (jnp.ones(3), "got shape (3,)"), (jnp.ones((2, 2)), "got shape (2, 2)"), (1 + 2j, "dtype complex"),
    ({}, "got {}"), (None, "got None"), ("100", "got '100'"), (True, "got True"),
    (1e300, "controller.k1 = 1e+300 is not finite in the run's dtype (float32)"), (float("nan"), "is not finite"),
])
def test_param_builder_refuses_a_value_of_the_wrong_type_or_shape(value, message):
    """Issue 25, defect 6: one line at the builder, not 5-15 frames deep in JAX."""
    sim = config.load(None, ["run.horizon=0.2", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"])
    build = config.param_builder(sim.config, ["controller.k1"])
    with pytest.raises(config.ConfigError) as exc:
        build({"controller.k1": value})
    assert str(exc.value).startswith("param_builder: controller.k1") and message in str(exc.value), str(exc.value)
    assert "\n" not in str(exc.value)


def test_param_builder_wants_every_declared_field_unless_partial():
    sim = config.load(None, ["run.horizon=0.2", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"])
    build = config.param_builder(sim.config, ["controller.k1", "controller.K"])
    with pytest.raises(config.ConfigError, match="controller.K was declared but not given"):
        build({"controller.k1": 50.0})
    p = config.param_builder(sim.config, ["controller.k1", "controller.K"], partial=True)({"controller.k1": 50.0})
    np.testing.assert_array_equal(p.controller.K, sim.params.controller.K)
    np.testing.assert_array_equal(p.controller.k1, [50.0, 50.0])
    with pytest.raises(config.ConfigError, match="cfg must be a validated config"):
        config.param_builder({"run": {}}, ["controller.k1"])
    with pytest.raises(config.ConfigError, match="fields must be a list"):
        config.param_builder(sim.config, "controller.k1")
    with pytest.raises(config.ConfigError, match="overrides must be a list"):
        config.load(None, "controller.k1=50")
    with pytest.raises(config.ConfigError, match="config path must be a file name"):
        config.load(123)


def test_rollout_refuses_params_that_do_not_fit_the_loop():
    from diffctrl import core

    sim = config.load(None, ["run.horizon=0.2", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"])
    p = sim.params
    k1 = lambda v: p._replace(controller=p.controller._replace(k1=v))
    for bad, message in ((None, "params must be a LoopParams"), (k1(jnp.ones(3)), "do not fit this loop"),
                         (k1(jnp.ones((2, 2))), "do not fit this loop"),
                         (p._replace(constraint=jnp.ones(3)), "do not fit this loop")):
        with pytest.raises(config.ConfigError, match=message):
            core.rollout(sim.loop, bad)
    with pytest.raises(config.ConfigError, match="loop must be a Loop"):
        core.rollout(None, p)


def test_values_beyond_the_run_dtype_are_refused_and_no_tuned_config_is_written_that_would_be():
    """Issue 25, defect 3: 1e300 is a float64 but overflows float32: refused at validation in
    float32, accepted in float64; the tuner checks the tuned.toml it would write the same way."""
    from diffctrl.tune.artefacts import refusal

    with pytest.raises(config.ConfigError, match=r"controller.k1 = \[1e\+300, 1e\+300\] is not finite in run.dtype = "
                                                 r"'float32'"):
        config.validate(config.load_raw(None, ["controller.k1=1e300"]))
    config.validate(config.load_raw(None, ["controller.k1=1e300", "run.dtype='float64'"]))  # finite there
    base = config.validate(config.load_raw(None, []))
    assert refusal(config.to_toml(base)) is None
    bad = {**base, "controller": {**base["controller"], "k1": [float("inf"), 1.0]}}
    assert "controller.k1" in refusal(config.to_toml(bad))
    bad["controller"]["k1"] = [1e39, 1.0]
    assert "not finite in run.dtype" in refusal(config.to_toml(bad))


# ----------------------------------------------------------------------------------------------
# Switching a kind with --set; sections a file leaves out are the paper case's.


def test_set_controller_kind_switches_the_section(caplog, monkeypatch):
    import logging

    monkeypatch.setattr(logging.getLogger("diffctrl"), "propagate", True)  # the CLI, run in-process, turns it off
    caplog.set_level("INFO", logger="diffctrl")
    cfg = config.load(overrides=["controller.Kp=900.0", "controller.kind='pd_gravity'"]).config  # any order
    assert cfg["controller"] == {"kind": "pd_gravity", "Kp": [900.0, 900.0], "Kd": [40.0, 40.0]}
    # the constraint the BLF's k_a gave the task stays the task's
    assert cfg["task"]["constraint"] == [100.0, 100.0] and cfg["task"]["follow_k_a"] is False
    notes = [r.getMessage() for r in caplog.records if r.name == "diffctrl.config.load"]
    assert len(notes) == 1 and "dropped controller.k_a, controller.k1, controller.K" in notes[0], notes
    # the rest of the case is the paper's
    paper = config.load().config
    assert all(cfg[s] == paper[s] for s in config.SECTIONS if s not in ("controller", "task"))


def test_simulate_table_names_the_constraint_of_a_controller_without_k_a(caplog, monkeypatch):
    """metrics.json's "k_a" holds the task's constraint for a controller without a barrier bound;
    the printed table says so instead of calling it k_a."""
    import logging

    from diffctrl.jobs import simulate

    monkeypatch.setattr(logging.getLogger("diffctrl"), "propagate", True)
    caplog.set_level("INFO", logger="diffctrl")
    row = dict(mae_deg=[1.0, 2.0], mae_steady_deg=[0.1, 0.2], rmse_deg=[1.0, 2.0], max_abs_q=[2.0, 1.9],
               k_a=[100.0, 100.0], tau_peak=[50.0, 50.0], status="ok", constraint_violated=False, wall_time_s=1.0)
    for controller, label in (({"kind": "pd_gravity", "Kp": [1.0], "Kd": [1.0]}, "constraint |q| < (rad)"),
                              ({"kind": "blf", "k_a": [100.0], "k1": [1.0], "K": [1.0]}, "bound k_a (rad)")):
        caplog.clear()
        simulate.print_metrics({**row, "config": {"controller": controller}})
        lines = [r.getMessage() for r in caplog.records]
        assert [l for l in lines if l.startswith(label)], lines
        assert not [l for l in lines if "k_a" in l and controller["kind"] != "blf"], lines


def test_switch_names_every_required_key_of_the_new_kind_in_one_line():
    import diffctrl
    from diffctrl.spec import ControllerKind, Field

    base = config.controller_kind("pd_gravity")
    diffctrl.register_controller("needs_two", ControllerKind(
        fields={"Kp": Field("vec", None, gt=0), "Kd": Field("vec", None, gt=0)}, make=base.make,
        params_type=base.params_type, derive=base.derive))
    with pytest.raises(config.ConfigError) as exc:
        config.load(overrides=["controller.kind='needs_two'"])
    assert str(exc.value) == "missing required keys controller.Kp, controller.Kd (for controller.kind = 'needs_two')"
    cfg = config.load(overrides=["controller.kind='needs_two'", "controller.Kp=1.0", "controller.Kd=2.0"]).config
    assert cfg["controller"]["Kd"] == [2.0, 2.0]


def test_missing_sections_are_the_paper_case(tmp_path):
    """A file that leaves [observer] out runs the packaged paper case's observer (implicit), not the
    schema's defaults (explicit); a section it gives is its own."""
    (tmp_path / "c.toml").write_text('[run]\nhorizon = 1.0\nsteady_start = 0.5\n[controller]\nkind = "pd_gravity"\n'
                                     '[task]\nconstraint = 100.0\n')
    cfg = config.load(tmp_path / "c.toml").config
    paper = config.load().config
    assert cfg["observer"] == paper["observer"] and cfg["observer"]["discretization"] == "implicit"
    assert cfg["plant"] == paper["plant"] and cfg["actuator"] == paper["actuator"]
    assert cfg["run"]["dt"] == config.RUN["dt"].default != paper["run"]["dt"]  # [run] given: its own
    (tmp_path / "d.toml").write_text('[controller]\nkind = "pd_gravity"\n')
    with pytest.raises(config.ConfigError) as exc:
        config.load(tmp_path / "d.toml")
    assert str(exc.value).startswith("task.constraint is required with controller.kind = 'pd_gravity' (it has no "
                                     "barrier bound to follow): ") and "task.constraint = [100.0, 100.0]" in str(exc.value)


def test_packaged_configs_do_not_rely_on_which_default_fills_a_section():
    """Each packaged config resolves the same whether the sections it leaves out are the paper
    case's or the schema's defaults: it states what it relies on (the sweep's explicit observer)."""
    for path in config.packaged_configs():
        own = tomllib.loads(path.read_text())
        extra = tuple(k for k in own if k not in config.SECTIONS)
        assert config.validate(config.load_raw(path), extra) == config.validate(own, extra), path.name
