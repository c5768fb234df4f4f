"""``diffctrl analyze`` and experiments/analysis_cost.py --smoke, in subprocesses (they enable
float64 at their entry point); the analyze job's refusals of bad input in process."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
COARSE = ["--set", "run.dt=5e-3", "--set", "run.steady_start=2.0"]  # N = 2513 steps per period


def cli(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "diffctrl.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_analyze_writes_the_multipliers_margins_and_plots(tmp_path):
    out = tmp_path / "an"
    r = cli("analyze", "--out", str(out), *COARSE)
    assert r.returncode == 0, r.stderr[-3000:]
    for name in ("analysis.json", "lti.npz", "eigenvalues.png", "bode.png"):
        assert (out / name).stat().st_size > 0, name
    rep = json.loads((out / "analysis.json").read_text())
    per, eq = rep["periodic"], rep["equilibrium"]
    assert per["state_dim"] == len(per["states"]) == 22 and per["steps"] == 2513
    assert abs(per["period_s"] - 4 * np.pi) < 1e-12  # the period of Eq. (51)
    # the margins are what the multipliers say, and the paper loop is stable at both points
    assert per["margin_step"] == -np.expm1(per["log_abs_multipliers"][0] / per["steps"])
    assert 0 < per["margin_step"] < 1 and 0 < eq["margin"] < 1 and eq["residual"] < 1e-10
    lam = np.abs(np.array(eq["eigenvalues_re"]) + 1j * np.array(eq["eigenvalues_im"]))
    assert eq["margin"] == 1 - lam.max()
    lti = np.load(out / "lti.npz")
    assert lti["A"].shape == (22, 22) and lti["B"].shape == (22, 2) and lti["C"].shape == (2, 22)
    assert np.max(np.abs(np.linalg.eigvals(lti["A"]))) == lam.max()
    assert rep["command"].startswith("diffctrl analyze") and rep["config"]["run"]["dt"] == 5e-3


@pytest.mark.parametrize("args, message", [
    (["--q-star", "0.1"], "error: analyze: --q-star has 1 values, the arm has 2 joints"),
    (["--slices", "controller.foo"], "error: unknown field 'controller.foo'"),
    (["--slices", "controller.K", "--factors", "1", "0"], "error: analyze: --factors must be positive numbers, got [1.0, 0.0]"),
], ids=["q-star", "field", "factor"])
def test_analyze_refuses_bad_input_in_one_line_before_computing(tmp_path, capsys, args, message):
    """In process (cli.main: the same exit code and stderr, without a child's jax import); the
    job's end-to-end subprocess run is the test above."""
    from diffctrl import cli as cli_lib

    rc = cli_lib.main(["analyze", "--out", str(tmp_path / "x"), *args])
    err = capsys.readouterr().err
    assert rc == 2 and err.strip() == message, err[-2000:]


def test_analysis_cost_smoke():
    r = subprocess.run([sys.executable, "experiments/analysis_cost.py", "--smoke"], capture_output=True,
                       text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    row = r.stdout.splitlines()[1].split()
    assert row[-5:-3] == ["2513", "22"], r.stdout  # steps, state dimension
    assert float(row[-1]) > 0, r.stdout  # the coarse loop's margin per step
