"""The docs and the code agree: every summary.json key docs/metrics.md names is in a real one; the
API reference builds without warnings."""
import json
import re
from pathlib import Path

import numpy as np

from diffctrl import metrics
from diffctrl import sweep as sweeps

ROOT = Path(__file__).resolve().parents[1]


def test_documented_summary_keys_are_in_a_real_summary(tmp_path):
    raw_sets = ["sweep.n=2", "sweep.batch=2", "sweep.worst=1", "sweep.trajectories=0", "run.horizon=0.2",
                "run.dt=2e-3", "run.steady_start=0.1", "run.save_every=1", "observer.discretization='implicit'",
                'sweep.metrics=["mae_steady_deg"]']
    sw = sweeps.load("sweep_two_link.toml", raw_sets)
    sweeps.sweep(sw, tmp_path / "s", progress=False)
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    with np.load(tmp_path / "s" / "rollouts.npz") as z:
        rollouts = {k: z[k] for k in z.files}
    text = (ROOT / "docs" / "metrics.md").read_text()
    named = re.findall(r'summary\["(\w+)"\]\["([^"]+)"\]', text)
    assert ("metrics", "mae_steady_deg[1]") in named and len(named) >= 2
    for section, key in named:
        if section == "influence":
            continue
        assert key in summary[section], (section, key, sorted(summary[section]))
    # joint 1 is the arrays' column 0
    col0 = rollouts["metric/mae_steady_deg"][:, 0]
    assert summary["metrics"]["mae_steady_deg[1]"]["max"] == float(np.max(col0))
    assert metrics.label("mae_steady_deg[1]") == "mae_steady_deg, joint 1 (deg)"
    assert "mae_steady_deg, joint 1 (deg)" in text


def test_api_reference_builds_without_warnings(tmp_path):
    """sh docs/build_api.sh: pdoc renders every module with no warning (pdoc is the docs extra)."""
    import os
    import subprocess
    import sys

    import pytest

    pytest.importorskip("pdoc")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run(["sh", str(ROOT / "docs" / "build_api.sh"), str(tmp_path / "api")], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "Warn" not in r.stderr + r.stdout, r.stderr[-2000:]
    assert (tmp_path / "api" / "diffctrl" / "optim.html").is_file()
    assert "Callable" in (tmp_path / "api" / "diffctrl" / "core.html").read_text()  # Component's field types
