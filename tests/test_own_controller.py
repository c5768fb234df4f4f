"""A controller written outside the package goes through every tool: registered from Python
(``diffctrl.register_controller``), by the CLI's ``--plugin`` (a module name or a .py file) and by
an installed distribution's entry point; then simulated, swept, tuned and compared (tuned)."""
import json
import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

import diffctrl
from diffctrl import cli
from diffctrl.config import kinds
from diffctrl.errors import ConfigError, UserError

ROOT = Path(__file__).resolve().parents[1]

# The user's module: PD + gravity + a disturbance-estimate feed-forward, tau = G0(q) - Kp e - Kd e'
# - w M0(q) d_hat.  It imports only diffctrl's public pieces (Component, Field, ControllerKind).
PLUGIN = textwrap.dedent('''
    """PD + gravity with the observer's disturbance estimate fed forward (w = 0: PD + gravity)."""
    from typing import Any, NamedTuple

    import jax

    import diffctrl
    from diffctrl.spec import ControllerKind, Field


    class Params(NamedTuple):
        Kp: jax.Array
        Kd: jax.Array
        w: jax.Array
        model: Any


    def make(sec, ctx):
        model = ctx.model

        def init(params):
            return ()

        def step(params, state, inputs):
            obs, ref = inputs.obs, inputs.ref
            e, e_dot = obs.q_hat - ref.xd, obs.qd_hat - ref.xd_dot
            tau = -params.Kp * e - params.Kd * e_dot + model.gravity(params.model, obs.q_hat)
            return state, tau - params.w * (model.mass_matrix(params.model, obs.q_hat) @ obs.d_hat)

        return diffctrl.Component(init, step)


    KIND = ControllerKind(
        fields={"Kp": Field("vec", 400.0, gt=0, tunable=True, doc="N.m/rad"),
                "Kd": Field("vec", 40.0, gt=0, tunable=True, doc="N.m.s/rad"),
                "w": Field("float", 1.0, ge=0, doc="weight of the disturbance feed-forward")},
        params_type=Params, derive=lambda v, ctx: {"model": ctx.nominal}, make=make)
    ''')
SELF_REGISTERING = PLUGIN + '\ndiffctrl.register_controller("pd_dob", KIND)\n'
# A short case: the paper's plant, actuator and observer at dt = 2e-3 (sections left out are the
# packaged paper case's), the constraint the BLF's k_a would have been.
CASE = textwrap.dedent('''
    [run]
    horizon = 0.6
    dt = 2.0e-3
    steady_start = 0.3
    save_every = 1
    [controller]
    kind = "pd_dob"
    Kp = 900.0
    Kd = 60.0
    [task]
    constraint = [100.0, 100.0]
    track_tol_deg = 360.0  # a smoke case: its 0.3 s window still holds the start-up (status "not tracking" at 1 deg)
    ''')


@pytest.fixture(scope="module")
def plugin(tmp_path_factory):
    d = tmp_path_factory.mktemp("user_code")
    (d / "my_controller.py").write_text(SELF_REGISTERING)
    (d / "case.toml").write_text(CASE)
    kinds.load_plugin(str(d / "my_controller.py"))
    return d


def test_registration_errors_are_one_line():
    with pytest.raises(UserError, match=r"controller.kind = 'blf' is built in"):
        diffctrl.register_controller("blf", kinds.controller_kind("pd_gravity"))
    with pytest.raises(UserError, match=r"expected a diffctrl.spec.ControllerKind or a module defining KIND, got dict"):
        diffctrl.register_controller("mine", {"Kp": 1.0})
    with pytest.raises(UserError, match=r"expected a diffctrl.spec.PlantKind .* got ControllerKind"):
        diffctrl.register_plant("mine", kinds.controller_kind("pd_gravity"))
    with pytest.raises(UserError, match="must be a Python identifier"):
        diffctrl.register_controller("my kind", kinds.controller_kind("pd_gravity"))
    with pytest.raises(ConfigError, match=r"controller.kind must be one of .*got 'nope' \(a kind of your own"):
        kinds.controller_kind("nope")


def test_plugin_equals_pd_gravity_without_feedforward(plugin):
    """With w = 0 the user's controller is PD + gravity: the same torques, so the same rollout."""
    mine = diffctrl.load_config(plugin / "case.toml", ["controller.w=0.0"])
    ref = diffctrl.load_config(plugin / "case.toml", ["controller.kind='pd_gravity'", "controller.Kp=900.0",
                                                       "controller.Kd=60.0"])
    a = jax.jit(lambda p: diffctrl.rollout(mine.loop, p).metrics)(mine.params)
    b = jax.jit(lambda p: diffctrl.rollout(ref.loop, p).metrics)(ref.params)
    np.testing.assert_allclose(a["mae_deg"], b["mae_deg"], rtol=1e-5)
    np.testing.assert_allclose(a["tau_peak"], b["tau_peak"], rtol=1e-5)
    assert int(a["status"]) == 0
    # the feed-forward of the disturbance estimate changes the loop (w is a traceable param)
    build = diffctrl.param_builder(mine.config, ["controller.w"])
    c = jax.jit(lambda w: diffctrl.rollout(mine.loop, build({"controller.w": w})).metrics)(1.0)
    assert not np.allclose(c["mae_deg"], a["mae_deg"])


def test_entry_point_is_found_when_the_kind_is_asked_for(tmp_path, monkeypatch):
    """An installed distribution declares the kind as an entry point of diffctrl.controllers."""
    (tmp_path / "ep_controller.py").write_text(PLUGIN)  # registers nothing itself
    info = tmp_path / "my_controller-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-controller\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[diffctrl.controllers]\npd_dob_ep = ep_controller\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    kind = kinds.controller_kind("pd_dob_ep")
    assert set(kind.fields) == {"kind", "Kp", "Kd", "w"} and kind.fields["kind"].default == "pd_dob_ep"
    assert "pd_dob_ep" in kinds.registered("controller")


def run_cli(*args):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "diffctrl.cli", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


def test_cli_plugin_simulate_in_a_subprocess(plugin, tmp_path):
    r = run_cli("--plugin", plugin / "my_controller.py", "simulate", "--config", plugin / "case.toml",
                "--no-plots", "--out", tmp_path / "sim")
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    assert m["status"] == "ok"
    assert m["config"]["controller"] == {"kind": "pd_dob", "Kp": [900.0, 900.0], "Kd": [60.0, 60.0], "w": 1.0}
    sim = diffctrl.load_config(plugin / "case.toml")
    direct = jax.jit(lambda p: diffctrl.rollout(sim.loop, p).metrics)(sim.params)
    np.testing.assert_allclose(m["mae_deg"], np.asarray(direct["mae_deg"]), rtol=1e-5)
    # without the plugin: one line naming the kind and the way to register it
    r = run_cli("simulate", "--config", plugin / "case.toml", "--no-plots", "--out", tmp_path / "sim2")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "got 'pd_dob'" in r.stderr and "--plugin" in r.stderr
    r = run_cli("--plugin", tmp_path / "missing.py", "simulate")
    assert r.returncode == 2 and r.stderr.strip() == f"error: --plugin {tmp_path / 'missing.py'}: no such file"


def cli_main(*argv):
    return cli.main([str(a) for a in argv])


def test_sweep_tune_and_compare_tuned(plugin, tmp_path):
    p = str(plugin / "my_controller.py")
    sweep_cfg = tmp_path / "sweep.toml"
    sweep_cfg.write_text(CASE + textwrap.dedent('''
        [sweep]
        n = 4
        batch = 2
        metrics = ["mae_steady_deg"]
        worst = 1
        trajectories = 0
        [sweep.vary]
        "controller.Kp" = { dist = "log_uniform", low = 400.0, high = 1600.0 }
        "controller.w" = { dist = "uniform", low = 0.0, high = 1.0 }
        '''))
    assert cli_main("--plugin", p, "sweep", "--config", sweep_cfg, "--no-progress", "--no-plots",
                    "--out", tmp_path / "sweep") == 0
    summary = json.loads((tmp_path / "sweep" / "summary.json").read_text())
    assert summary["provenance"]["config"]["controller"]["kind"] == "pd_dob"
    assert summary["n"] == 4 and sum(summary["status"].values()) == 4
    assert set(summary["influence"]["by_param"]) == {"controller.Kp[1]", "controller.Kp[2]", "controller.w"}

    tune_cfg = tmp_path / "tune.toml"
    tune_cfg.write_text(CASE + textwrap.dedent('''
        [tune]
        method = "gradient"
        fields = ["controller.Kp", "controller.Kd"]
        steps = 2
        batch = 2
        val_batch = 2
        val_every = 1
        eval_batch = 2
        [tune.run]
        horizon = 0.4
        steady_start = 0.2
        [tune.vary]
        "plant.err_m2" = { dist = "uniform", low = -0.1, high = 0.1 }
        '''))
    assert cli_main("--plugin", p, "tune", "--config", tune_cfg, "--no-progress", "--out", tmp_path / "tune") == 0
    tuned = tomllib.loads((tmp_path / "tune" / "tuned.toml").read_text())
    assert tuned["controller"]["kind"] == "pd_dob" and tuned["controller"]["w"] == 1.0
    hist = json.loads((tmp_path / "tune" / "history.json").read_text())
    assert np.all(np.isfinite(hist["rows"]["loss"] if "rows" in hist else hist["loss"]))

    sets = ["run.horizon=0.6", "run.steady_start=0.2", "compare.mine.label='PD + DOB feed-forward'",
            "compare.mine.controller.kind='pd_dob'", "compare.mine.controller.Kp=900.0",
            'compare.mine.tune_fields=["controller.Kp", "controller.Kd"]',
            "compare.mine.observer.use_ndo=true",
            'compare.tune.methods=["mine"]', "compare.tune.steps=2", "compare.tune.batch=2",
            "compare.tune.val_batch=2", "compare.tune.val_every=1", "compare.tune.eval_batch=2",
            "compare.tune.run.horizon=0.4", "compare.tune.run.steady_start=0.2", 'compare.tune.run.dtype="float32"']
    argv = ["--plugin", p, "compare", "--tuned", "--no-progress", "--out", tmp_path / "cmp"]
    for s in sets:
        argv += ["--set", s]
    assert cli_main(*argv) == 0
    rows = {r["method"]: r for r in json.loads((tmp_path / "cmp" / "table.json").read_text())["rows"]}
    assert set(rows["mine"]["tuned_gains"]) == set(rows["mine"]["fields"])
    assert "controller.Kp" in rows["mine"]["fields"]


def with_damping(controller):
    """examples/research_gradient.py's idea: the BLF's torque minus k_d (q̂̇ − ẋ_d)."""
    def step(params, state, inputs):
        state, tau = controller.step(params.inner, state, inputs)
        return state, tau - params.k_d * (inputs.obs.qd_hat - inputs.ref.xd_dot)
    return diffctrl.Component(lambda params: controller.init(params.inner), step)


def test_a_wrapped_component_becomes_a_kind_every_tool_takes():
    """diffctrl.extend_controller turns research_gradient's hand-wired loop into a kind: k_d = 0
    is the BLF exactly, k_d is a traceable (sweepable, tunable) field, k_a stays the bound."""
    from diffctrl.spec import Field

    kind = diffctrl.extend_controller("blf_damped", "blf", {"k_d": Field("vec", 0.0, ge=0, unit="N·m·s/rad")},
                                      with_damping)
    assert kind.bound == "k_a" and set(kind.fields) == {"kind", "k_a", "k1", "K", "compensate_disturbance", "k_d"}
    short = ["run.horizon=0.4", "run.steady_start=0.2", "run.save_every=1"]
    damped = diffctrl.load_config(None, short + ["controller.kind='blf_damped'"])
    plain = diffctrl.load_config(None, short)
    assert damped.config["task"] == plain.config["task"]  # the task still follows k_a
    build = diffctrl.param_builder(damped.config, ["controller.k_d", "controller.k1"])
    f = jax.jit(lambda k_d: diffctrl.rollout(damped.loop, build({"controller.k_d": k_d, "controller.k1": 100.0})).metrics)
    a = jax.jit(lambda p: diffctrl.rollout(plain.loop, p).metrics)(plain.params)
    np.testing.assert_allclose(np.asarray(f(0.0)["mae_deg"]), np.asarray(a["mae_deg"]), rtol=1e-5)  # another program
    assert not np.allclose(np.asarray(f(5.0)["mae_deg"]), np.asarray(a["mae_deg"]))
    with pytest.raises(UserError, match="field 'k1' is already one of 'blf''s"):
        diffctrl.extend_controller("blf_bad", "blf", {"k1": Field("vec", 1.0)}, with_damping)
