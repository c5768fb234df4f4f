"""The worked examples under examples/ run (with --tiny) and show what they say they show."""
import importlib.util
from pathlib import Path

import jax
import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    old = jax.config.jax_enable_x64
    try:
        spec.loader.exec_module(module)
        return module.main(["--tiny"])
    finally:
        jax.config.update("jax_enable_x64", old)


def test_sweep_study(capsys):
    res = run_example("sweep_study")
    assert len(res.rollouts["index"]) == 8
    out = capsys.readouterr().out
    assert "8 rollouts" in out and "joint 2: steady MAE" in out and "eta²" in out


def test_tune_gains(capsys):
    res, (before, after) = run_example("tune_gains")
    loss = res.history.rows["loss"]
    assert res.method == "lm" and len(loss) == 2 and np.all(np.isfinite(loss)) and loss[-1] <= loss[0]
    assert set(res.gains) == set(res.initial_gains) and res.rollouts <= 2 * 5 * 2
    assert np.all(np.isfinite(before)) and np.all(np.isfinite(after))
    assert "held-out steady MAE" in capsys.readouterr().out


def test_research_gradient(capsys):
    report = run_example("research_gradient")  # check_grad raises on a mismatch
    assert report.passed and report.names == ["k_d[0]", "k_d[1]"]
    out = capsys.readouterr().out
    assert "central diff" in out and out.count("steady RMS error") >= 2


def test_own_controller(capsys):
    """The example's controller, defined in the example file, goes through simulate, sweep, tune
    and the tuned comparison."""
    m, res, result, report = run_example("own_controller")
    assert int(m["status"]) == 0 and len(res.rollouts["index"]) == 4
    assert {"controller.w", "plant.err_m2"} == set(res.summary["influence"]["by_param"])
    assert set(result.gains) == {"controller.Kp", "controller.Kd"}
    assert "PD + DOB feed-forward" in report.markdown
    out = capsys.readouterr().out
    assert out.startswith("simulate: steady MAE") and "sweep: 4 rollouts" in out and "tune: controller.Kp" in out


@pytest.mark.parametrize("name", ["sweep_study", "tune_gains", "research_gradient", "own_controller"])
def test_example_documents_its_use(name):
    text = (EXAMPLES / f"{name}.py").read_text()
    assert text.startswith('"""') and "--tiny" in text
