"""One line per message: the CLI's messages are printed once, also after a library configured the
root logger (mujoco_mjx calls the module-level logging.info at import, which runs basicConfig)."""
import collections
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = """
import logging, sys
logging.info("a library's module-level message")  # configures the root logger, as mujoco_mjx does
from diffctrl import cli
sys.exit(cli.main(sys.argv[1:]))
"""


def test_each_message_once_after_the_root_logger_is_configured(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    args = ["simulate", "--no-plots", "--out", str(tmp_path / "sim"), "--set", "run.horizon=0.3",
            "--set", "run.steady_start=0.1"]
    t0 = time.time()
    r = subprocess.run([sys.executable, "-c", SCRIPT, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=600)
    outside = time.time() - t0
    assert r.returncode == 0, r.stderr
    lines = [l for l in (r.stdout + r.stderr).splitlines() if l.strip()]
    assert any(l.startswith("wrote ") for l in lines), lines
    assert not [l for l in lines if l.startswith(("INFO:diffctrl", "WARNING:diffctrl"))], lines
    repeated = {l: c for l, c in collections.Counter(lines).items() if c > 1}
    assert not repeated, repeated
    # the last line is the whole wait: at least the rollout's part, at most what the parent saw
    last = r.stdout.strip().splitlines()[-1]
    m = re.fullmatch(r"end to end: ([0-9.]+) s since the process started \(imports, compiles, runs, files and figures\)",
                     last)
    assert m, last
    rollout = float(re.search(r"rollout: ([0-9.]+) s \(compile \+ run", r.stdout).group(1))
    assert rollout <= float(m.group(1)) <= outside + 0.1


def test_importing_the_jaka_plant_prints_nothing():
    """mujoco.mjx prints "Failed to import warp: ..." when its optional Warp backend is absent;
    the JAKA plant's import swallows that notice (and only that)."""
    import pytest

    pytest.importorskip("mujoco.mjx")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", "import diffctrl.plants.mjx_arm"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout == "" and "warp" not in r.stderr.lower(), (r.stdout, r.stderr)
