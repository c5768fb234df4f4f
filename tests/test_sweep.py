"""Monte-Carlo sweeps (diffctrl.sweep, `diffctrl sweep`): reproducible per index, exact rerun,
resume after SIGKILL, 1 vs 4 devices, one-line errors for malformed specs.

Short horizons (0.5-1 s at dt = 1e-3): the cost is the compile, not the rollouts.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import cli, config, io, metrics as metrics_lib, runner, xla_flags
from diffctrl import sweep as sweeps
from diffctrl.errors import RunFolderError
from diffctrl.jobs import sweep as sweep_job

ROOT = Path(__file__).resolve().parents[1]

SPEC = """
[run]
horizon = {horizon}
dt = 1.0e-3
steady_start = 0.1
save_every = 1
seed = 7
dtype = "{dtype}"

[observer]
discretization = "explicit"

[noise]
enabled = true

[sweep]
n = {n}
batch = {batch}
metrics = ["mae_deg", "mae_steady_deg", "constraint_ratio", "tau_peak"]
worst = 3
levels = [0.05, 1.0]
trajectories = {trajectories}

[sweep.vary]
"plant.delta"           = {{ dist = "uniform", low = 0.0, high = 0.4 }}
"disturbance.amplitude" = {{ dist = "normal", mean = 10.0, std = 3.0 }}
"observer.lipschitz"    = {{ dist = "log_uniform", low = 30.0, high = 300.0 }}
"controller.k_a"        = {{ dist = "uniform", low = 2.3, high = 4.0, per_joint = false }}
"controller.K"          = {{ dist = "grid", values = [3.0, 5.0] }}
"noise.position_std"    = {{ dist = "log_uniform", low = 1e-6, high = 1e-4 }}
"plant.q0"              = {{ dist = "fixed", value = [0.1, 0.0] }}
"""


def write_spec(path: Path, *, n=250, batch=64, horizon=0.5, dtype="float32", trajectories=1) -> Path:
    path.write_text(SPEC.format(n=n, batch=batch, horizon=horizon, dtype=dtype, trajectories=trajectories))
    return path


def run_cli(*args, env_extra=None, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env_extra or {})}
    return subprocess.Popen([sys.executable, "-m", "diffctrl.cli", "sweep", *map(str, args)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def finish(proc, timeout=600):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-2000:]
    return out


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """A float32 sweep of 250 rollouts (4 chunks of 64, the last one padded) on disk."""
    tmp = tmp_path_factory.mktemp("sweep")
    spec = write_spec(tmp / "spec.toml")
    sw = sweeps.load(spec)
    drawn = []

    def draw(res, folder):  # as the job does: the figures are drawn while the folder is still held
        assert not list(folder.glob("*.png"))  # the library draws nothing
        with pytest.raises(RunFolderError, match="in use by another run"):
            io.RunFolder.open(folder, job="sweep")
        sweep_job.figures(sw, res, folder)
        drawn.append(folder)

    res = sweeps.sweep(sw, tmp / "out", progress=False, figures=draw)
    assert drawn == [tmp / "out"]
    return spec, sw, res, tmp / "out"


def test_outputs_count_every_rollout(swept):
    spec, sw, res, out = swept
    data = io.read_npz(out / "rollouts.npz")
    assert np.array_equal(data["index"], np.arange(250))
    for k, v in res.rollouts.items():
        assert np.array_equal(data[k], v, equal_nan=True), k
    s = json.loads((out / "summary.json").read_text())
    assert sum(s["status"].values()) == 250
    status = data["metric/status"]
    assert s["status"]["barrier breached"] == np.sum(status == 2) > 0  # tight k_a: some breach
    ratio = data["metric/constraint_ratio"].max(axis=1)
    assert np.array_equal(status == 2, ratio >= 1.0)  # breached <=> |q| reached the bound
    sat = data["metric/sat_frac"].max(axis=1)
    assert s["saturation"]["rollouts_saturated_over"]["0.01"] == np.sum(sat > 0.01)
    # worst cases: the largest max-over-joints steady MAE, in order; exceedance counts
    rank = data["metric/mae_steady_deg"].max(axis=1)
    assert np.all(np.isfinite(rank))
    assert [w["index"] for w in s["worst"]] == list(np.argsort(-rank, kind="stable")[:3])
    assert s["exceedance"]["rollouts_over"] == {"0.05": int(np.sum(rank > 0.05)), "1": int(np.sum(rank > 1.0))}
    # failure rates with their exact 95 % interval: per failure status, all together, per level
    rates = s["failures"]["rates"]
    assert set(rates) == {n for n in metrics_lib.STATUS_NAMES.values() if n != "ok"} | {"any"}
    assert rates["barrier breached"] == metrics_lib.failure_rate(int(np.sum(status == 2)), 250)
    assert rates["any"]["count"] == int(np.sum(status != 0)) and rates["any"]["n"] == 250
    assert s["exceedance"]["rates_over"]["1"] == metrics_lib.failure_rate(int(np.sum(rank > 1.0)), 250)
    q = s["metrics"]["mae_deg[2]"]  # joint 2 (1-based names), the array's column 1
    assert q["min"] <= q["q05"] <= q["q50"] <= q["q95"] <= q["max"]
    assert q["max"] == pytest.approx(float(data["metric/mae_deg"][q["argmax"], 1]))
    assert "mae_deg[0]" not in s["metrics"] and "mae_deg[1]" in s["metrics"]
    # titles and log lines say the joint the name says (not one more)
    assert metrics_lib.label("mae_deg[1]") == "mae_deg, joint 1 (deg)"
    assert metrics_lib.label("mae_deg[2]") == "mae_deg, joint 2 (deg)"
    # the grid field cycles with the index, the fixed one is fixed
    assert np.all(data["param/controller.K"][:, 0] == np.where(np.arange(250) % 2, 5.0, 3.0))
    assert np.all(data["param/plant.q0"] == np.float32([0.1, 0.0]))
    for name in ("metrics_hist.png", "metrics_cdf.png", "influence.png", "worst_cases.png"):
        assert (out / name).stat().st_size > 10_000
    traj = io.read_npz(out / "trajectories.npz")
    assert traj["index"][0] == s["worst"][0]["index"] and traj["traj/q"].shape == (1, 500, 2)
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["fingerprint"] == sw.fingerprint and manifest["versions"]["jax"] == jax.__version__


def test_draws_follow_fold_in_of_the_index(swept):
    """Documented rule: field f of rollout i is drawn from fold_in(fold_in(k_scenario, i), f)."""
    _, sw, res, _ = swept
    k_scenario, _ = jax.random.split(jax.random.PRNGKey(7))
    for i in (0, 131, 249):
        u = jax.random.uniform(jax.random.fold_in(jax.random.fold_in(k_scenario, i), 0), (), jnp.float32)
        assert res.rollouts["param/plant.delta"][i] == np.float32(0.4) * u


def test_rerun_alone_is_bit_identical(swept, capsys):
    spec, sw, res, out = swept
    i = int(np.argmax(res.rollouts["metric/status"] == 2))  # a breached one; 249 is in the padded chunk
    for index in (i, 249):
        assert cli.main(["sweep", "--config", str(spec), "--out", str(out), "--rerun", str(index)]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["stored_max_abs_diff"] == 0.0
        assert report["metrics"]["status"] == metrics_lib.STATUS_NAMES[int(res.rollouts["metric/status"][index])]
        assert (out / f"rerun_{index}.npz").exists()


def test_resume_refuses_another_config(swept, capsys):
    spec, _, _, out = swept
    rc = cli.main(["sweep", "--config", str(spec), "--out", str(out), "--resume", "--set", "plant.m1=2.0"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "different config (plant.m1: 1.95 there, 2.0 here)" in err
    rc = cli.main(["sweep", "--config", str(spec), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--resume" in err
    other = out.parent / "not_a_sweep"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    rc = cli.main(["sweep", "--config", str(spec), "--out", str(other), "--resume"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "not a sweep folder" in err and (other / "notes.txt").read_text() == "mine"


def test_stopped_sweep_resumes_and_recomputes_a_damaged_chunk(swept, caplog):
    """on_chunk stops after two chunks; one of them is then truncated: the resume names it,
    recomputes it and ends with the uninterrupted sweep's rows, bit for bit."""
    spec, sw, res, out = swept
    cut = out.parent / "cut"
    seen = []
    assert sweeps.sweep(sw, cut, progress=False, on_chunk=lambda done, n: seen.append(done) or done < 128) is None
    assert seen == [64, 128]
    chunks = sorted((cut / "chunks").glob("*.npz"))
    assert len(chunks) == 2
    data = chunks[0].read_bytes()
    chunks[0].write_bytes(data[: len(data) // 3])
    with pytest.raises(RunFolderError, match="already holds this sweep run: pass --resume"):
        sweeps.sweep(sw, cut, progress=False)
    caplog.clear()
    with caplog.at_level("WARNING", logger="diffctrl"):  # the library's warning (the CLI prints it as one line)
        again = sweeps.sweep(sw, cut, resume=True, progress=False)
    err = "\n".join(r.getMessage() for r in caplog.records if r.levelname == "WARNING")
    assert f"{chunks[0]} is damaged" in err and "recomputed" in err
    for k, v in res.rollouts.items():
        assert np.array_equal(again.rollouts[k], v, equal_nan=True), k


def test_damaged_manifest_is_named_before_any_compute(swept, tmp_path, capsys):
    spec, sw, _, out = swept
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "sweep.json").write_text('{"format": 1, "finger')
    rc = cli.main(["sweep", "--config", str(spec), "--out", str(bad), "--resume"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and f"{bad / 'sweep.json'} is damaged" in err and "--fresh" in err


def test_influence_sees_monotone_and_non_monotone_effects():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (3, 5000))
    y = np.exp(x[0]) + 3 * x[1] ** 2 + 0.1 * rng.normal(size=5000)
    y[:50] = np.inf  # failures rank worst and must not break the statistics
    mono, bowl, none = (sweeps.influence(v, y) for v in x)
    assert mono["spearman"] > 0.2 and abs(bowl["spearman"]) < 0.05 and bowl["eta2"] > 0.5
    assert abs(none["spearman"]) < 0.05 and none["eta2"] < 0.01
    assert sweeps.influence(np.ones(5000), y) == {"spearman": None, "eta2": None}


def test_sweep_equals_rollouts_one_by_one(tmp_path):
    """float64 (rounding not amplified): each row = the plain config path with the drawn values."""
    with jax.enable_x64(True):
        spec = write_spec(tmp_path / "spec.toml", n=256, dtype="float64", trajectories=0)
        sw = sweeps.load(spec)
        res = sweeps.sweep(sw, None, progress=False)
        assert len(res.rollouts["index"]) == 256
        _, k_noise = jax.random.split(jax.random.PRNGKey(7))
        raw = config.load_raw(spec)
        raw.pop("sweep")
        for i in (0, 1, 77, 200, 255):
            sim = config.build(config.validate(config.apply_overrides(raw, _stored_row_overrides(res, i))))
            assert sim.config["task"]["constraint"] == sim.config["controller"]["k_a"]
            one = runner.run(sim, key=jax.random.fold_in(k_noise, i)).metrics
            for name in sw.metrics:
                np.testing.assert_allclose(one[name], res.rollouts[f"metric/{name}"][i], rtol=1e-8, atol=1e-12,
                                           err_msg=f"rollout {i}: {name}")


def _stored_row_overrides(res, i):
    """--set overrides that put row i's drawn values into the base config."""
    return [f"{k[6:]}={np.asarray(v[i]).tolist()}" for k, v in res.rollouts.items() if k.startswith("param/")]


KILL_AFTER_3_CHUNKS = """
import os, signal, sys
from diffctrl import sweep
sw = sweep.load(sys.argv[1])
kill = lambda done, n: os.kill(os.getpid(), signal.SIGKILL) if done >= 3 * sw.options["batch"] else True
sweep.sweep(sw, sys.argv[2], progress=False, on_chunk=kill)
"""


def test_kill_then_resume_equals_uninterrupted(tmp_path):
    """A real SIGKILL after the third chunk (from the sweep's own callback, no wall-clock
    polling), then `diffctrl sweep --resume`: the same bits as an uninterrupted run."""
    spec = write_spec(tmp_path / "spec.toml", n=160, batch=16, horizon=1.0, trajectories=0)
    args = ["--config", spec, "--no-plots", "--no-progress"]
    ref = run_cli(*args, "--out", tmp_path / "ref")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    victim = subprocess.run([sys.executable, "-c", KILL_AFTER_3_CHUNKS, str(spec), str(tmp_path / "cut")],
                            cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert victim.returncode == -signal.SIGKILL, victim.stderr[-2000:]
    chunks = tmp_path / "cut" / "chunks"
    done = sorted(chunks.glob("*.npz"))
    assert len(done) == 3 and not (tmp_path / "cut" / "rollouts.npz").exists()
    finish(ref)
    finish(run_cli(*args, "--out", tmp_path / "cut", "--resume"))
    a, b = io.read_npz(tmp_path / "ref" / "rollouts.npz"), io.read_npz(tmp_path / "cut" / "rollouts.npz")
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    sa, sb = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("ref", "cut"))
    assert sb["provenance"]["argv"][-1] == "--resume"
    for s in (sa, sb):  # the command lines differ (--out, --resume); nothing else does
        del s["provenance"]["argv"], s["provenance"]["command"]
    assert sa == sb
    sessions = json.loads((tmp_path / "cut" / "sweep.json").read_text())["sessions"]
    assert len(sessions) == 1 and sessions[0]["rollouts"] == 160 - 48  # the resumed part only


def test_one_and_four_devices_agree(tmp_path):
    spec = write_spec(tmp_path / "spec.toml", n=200, batch=16, dtype="float64", trajectories=0)
    args = ["--config", spec, "--no-plots", "--no-progress"]
    flags = os.environ.get("XLA_FLAGS", xla_flags.default_flags())
    four = run_cli(*args, "--out", tmp_path / "d4", "--devices", "4",
                   env_extra={"XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=4"})
    one = run_cli(*args, "--out", tmp_path / "d1")
    assert "on 4 cpu device(s)" in finish(four)
    assert "on 1 cpu device(s)" in finish(one)
    a, b = io.read_npz(tmp_path / "d1" / "rollouts.npz"), io.read_npz(tmp_path / "d4" / "rollouts.npz")
    assert np.all(a["devices"] == 1) and np.all(b["devices"] == 4)
    for k in a:
        if k.startswith("param/") or k in ("index", "metric/status"):
            assert np.array_equal(a[k], b[k]), k
        elif k.startswith("metric/"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-7, atol=1e-12, err_msg=k)


def test_two_processes_equal_one_process_with_two_devices(tmp_path):
    """Multi-host path (jax.distributed over gloo on CPU): process 0 alone writes, same bits."""
    import socket

    spec = write_spec(tmp_path / "spec.toml", n=96, batch=16, trajectories=0)
    args = ["--config", spec, "--no-plots", "--no-progress"]
    flags = os.environ.get("XLA_FLAGS", xla_flags.default_flags())
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = sock.getsockname()[1]
    procs = [run_cli(*args, "--out", tmp_path / "mh", "--distributed", "--coordinator", f"localhost:{port}",
                     "--num-processes", 2, "--process-id", k, env_extra={"XLA_FLAGS": flags}) for k in (0, 1)]
    outs = [finish(p) for p in procs]
    assert "on 2 cpu device(s)" in outs[0] and "rollouts" not in outs[1]  # only process 0 reports
    finish(run_cli(*args, "--out", tmp_path / "one",
                   env_extra={"XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=2"}))
    a, b = io.read_npz(tmp_path / "mh" / "rollouts.npz"), io.read_npz(tmp_path / "one" / "rollouts.npz")
    assert a.keys() == b.keys() and np.all(a["devices"] == 2)
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k


BAD = [
    ('"plant.delta" = { dist = "gauss", mean = 0.0, std = 1.0 }', "sweep.vary.'plant.delta'.dist must be one of"),
    ('"plant.delta" = { dist = "uniform", low = 0.3, high = 0.1 }', "low must be <= high"),
    ('"plant.mass" = { dist = "uniform", low = 0.3, high = 0.5 }', "unknown config field 'plant.mass'"),
    ('"run.dt" = { dist = "grid", values = [1e-3, 2e-3] }', "run.* fields"),
    ('"observer.lipschitz" = { dist = "normal", mean = 100.0, std = 10.0 }', "observer.lipschitz must be > 0"),
    ('"plant.q0" = { dist = "uniform", low = [0.0, 0.0, 0.0], high = 0.1 }', "must be a number or a list of 2"),
    ('"controller.K" = { dist = "grid", values = [1.0, 2.0, 3.0] }', "sweep.n = 10 must be a multiple of the grid size 3"),
    ('"plant.delta" = { dist = "uniform", low = 0.0 }', "needs 'high'"),
]


@pytest.mark.parametrize("line, message", BAD)
def test_malformed_vary_one_line_error(tmp_path, capsys, line, message):
    assert_one_line_error(tmp_path, capsys, f"n = 10\n[sweep.vary]\n{line}", message)


@pytest.mark.parametrize("sweep_section, message", [
    ("", "missing required key sweep.n"),
    ("n = 0", "sweep.n must be in (0, 2147483648), got 0"),
    ('n = 10\nmetrics = ["mae", "status"]', "unknown metric 'mae'"),
    ('n = 10\nrank_by = "breach"', "sweep.rank_by = 'breach' must be one of the kept metrics"),
    ("n = 10\nchunk = 5", "unknown key sweep.chunk"),
    ("n = [10", "invalid TOML"),
])
def test_malformed_sweep_section_one_line_error(tmp_path, capsys, sweep_section, message):
    assert_one_line_error(tmp_path, capsys, sweep_section, message)


def assert_one_line_error(tmp_path, capsys, sweep_section: str, message: str):
    """`diffctrl sweep` on a short config with this [sweep] section: exit 2, one error line."""
    path = tmp_path / "bad.toml"
    path.write_text(f"[run]\nhorizon = 0.5\nsteady_start = 0.1\n[sweep]\n{sweep_section}\n")
    assert cli.main(["sweep", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and message in err, err


def test_worst_case_trajectories_are_recorded_at_full_resolution():
    """Every control step up to TRAJECTORY_POINTS samples, else the smallest divisor of the steps
    that stays below (the loop needs save_every | n_steps); not run.save_every."""
    from diffctrl.sweep.rollouts import TRAJECTORY_POINTS, trajectory_every

    assert trajectory_every(500) == 1 and trajectory_every(TRAJECTORY_POINTS) == 1
    assert trajectory_every(50_000) == 4  # 3 does not divide 50,000: 12,500 samples
    for n in (20_001, 50_000, 200_000, 7 * 11 * 13 * 17):
        s = trajectory_every(n)
        assert n % s == 0 and n // s <= TRAJECTORY_POINTS and (s == 1 or n // (s - 1) > TRAJECTORY_POINTS or n % (s - 1))
