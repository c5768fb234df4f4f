"""Config validation: every user mistake is one line naming the field and the value, exit 2."""
import subprocess
import sys
from pathlib import Path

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
    assert m["status"] == "ok" and m["config"]["run"]["horizon"] == 0.5 and m["versions"]["jax"]


def test_packaged_default_equals_configs_file():
    assert config.default_config_text() == (ROOT / "configs" / "two_link_paper.toml").read_text()


def test_every_shipped_config_validates():
    for path in sorted((ROOT / "configs").glob("*.toml")):
        raw = config.load_raw(path)
        extra = tuple(k for k in raw if k not in config.SECTIONS)
        config.validate(raw, extra)
