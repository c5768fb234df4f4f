"""The tuner's experiment scripts run: experiments/tune_cliff.py in its smoke mode (tiny rollouts:
its slices start at the starting gains' loss, 1.0 by normalisation, and its JSON carries
provenance); every script's --help: tests/test_experiments.py."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*argv):
    return subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=900)


def test_tune_cliff_smoke(tmp_path):
    r = run("experiments/tune_cliff.py", "--smoke", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads((tmp_path / "tune_cliff.json").read_text())
    assert d["lm_slice"]["loss"][0] == pytest.approx(1.0, rel=1e-4)  # normalised at the start (float32 sums)
    assert all(v["loss"][len(v["loss"]) // 2] == pytest.approx(1.0, rel=1e-4) for k, v in d["field_slices"].items()
               if k != "offset")
    assert d["fields_order"] == sorted(d["fields_order"]) and {"git", "versions", "config", "seed"} <= set(d)
    assert (tmp_path / "tune_cliff.png").stat().st_size > 0

