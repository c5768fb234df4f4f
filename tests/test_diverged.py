"""A diverged rollout is a result (issue 14): the metrics say from which step the state went
non-finite, every job reports it (status, metrics, onset), finishes its files and exits 0."""
from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from diffctrl import cli, core, io
from diffctrl.jobs import reproduce, tune as tune_job
from tests.conftest import short_sim

# the paper case with an absurd gain and no saturation: the loop blows up within a few steps
DIVERGE = ["actuator.saturation=false", "controller.K=1e5"]
FAST = ["run.horizon=0.2", "run.dt=1e-2", "run.steady_start=0.1", "run.save_every=1"]


def _metrics(sim):
    return jax.jit(lambda p: core.rollout(sim.loop, p).metrics)(sim.params)


def test_onset_is_the_first_non_finite_step():
    sim = short_sim(*DIVERGE, base=FAST)
    m = _metrics(sim)
    k = int(m["first_nonfinite_step"])
    assert int(m["status"]) == 1 and 0 <= k < sim.loop.config.n_steps
    assert float(m["first_nonfinite_t"]) == pytest.approx(k * sim.loop.config.dt)
    # the recorded trajectory agrees: q is finite before step k and not at step k
    traj = jax.jit(lambda p: core.rollout(sim.loop, p, trajectory=True).trajectory)(sim.params)
    q, tau = np.asarray(traj.q), np.asarray(traj.tau_cmd)
    bad = ~(np.isfinite(q).all(axis=1) & np.isfinite(tau).all(axis=1))
    assert bad[k] and not bad[:k].any()
    rep = io.metrics_report(m)
    assert rep["status"] == "non-finite" and "mae_deg" in rep["nonfinite_metrics"]
    assert f"from step {k}" in io.divergence_note(rep)


def test_a_finite_run_has_no_onset():
    m = _metrics(short_sim(base=FAST))
    assert int(m["first_nonfinite_step"]) == -1 and np.isnan(float(m["first_nonfinite_t"]))
    rep = io.metrics_report(m)
    assert rep["nonfinite_metrics"] == [] and io.divergence_note(rep) is None


def _cli(argv, monkeypatch, job):
    monkeypatch.setattr(cli, "JOBS", {job: f"diffctrl.jobs.{job}"})
    return cli.main(argv)


def test_simulate_reports_a_diverged_run_and_still_writes_figures(tmp_path, monkeypatch, capsys):
    argv = ["simulate", "--out", str(tmp_path)] + [a for s in FAST + DIVERGE for a in ("--set", s)]
    assert _cli(argv, monkeypatch, "simulate") == 0
    out = capsys.readouterr().out
    assert "status: non-finite" in out and "diverged: the state went non-finite from step" in out and "—" in out
    p = json.loads((tmp_path / "metrics.json").read_text())
    assert p["status"] == "non-finite" and p["first_nonfinite_step"] >= 0 and "mae_deg" in p["nonfinite_metrics"]
    assert len([x for x in tmp_path.glob("figure*.png") if x.stat().st_size > 0]) == 5


def test_reproduce_and_tune_printers_take_a_diverged_report(capsys):
    from diffctrl import cli

    cli.setup_logging(0)  # the jobs' printers write through the command's logger (reset after the test)
    p = {"steady_window": [5.0, 20.0], "mae_steady_deg": [None, None], "mae_deg": [None, 0.5]}
    reproduce.print_table3(p)
    reproduce.print_jaka_claim(p)
    nominal = {"mae_steady_deg": [None, None], "tau_peak": [3.0, None], "status": "non-finite",
               "first_nonfinite_step": 7, "first_nonfinite_t": 0.014, "nonfinite_metrics": ["mae_steady_deg"]}
    ok = {"mae_steady_deg": [0.01, 0.02], "tau_peak": [3.0, 2.0], "status": "ok"}
    tune_job.print_report({"before": {"nominal": ok}, "after": {"nominal": nominal}})
    out = capsys.readouterr().out
    assert "—" in out and "diverged" in out
    assert "tuned gains, nominal case: diverged: the state went non-finite from step 7 (t = 0.014 s)" in out


def test_tune_report_keeps_the_two_gain_sets_apart_for_six_joints(capsys):
    """A 6-joint report's per-joint lists are longer than the 2-joint column: each row must still
    read as six initial and six tuned numbers (they ran together, 2026-12-21 on the GPU)."""
    from diffctrl import cli

    cli.setup_logging(0)
    side = lambda e: {"nominal": {"mae_steady_deg": [e * 1e-4] * 6, "tau_peak": [36.0, 77.3, 21.2, 0.366, 0.0563, 0.0017],
                                  "status": "ok"},
                      "held_out": {"mae_steady_deg_mean": [e * 1.1e-4] * 6, "n_ok": 16, "n": 16,
                                   "tau_cmd_peak_steady_max": [10.1, 74.1, 19.2, 0.396, 0.0463, 0.000814]}}
    tune_job.print_report({"before": side(8.65), "after": side(0.888)})
    lines = capsys.readouterr().out.splitlines()
    for name in ("nominal mae_steady", "nominal tau_peak", "held-out mean mae_steady", "held-out max steady"):
        row = next(line for line in lines if line.startswith(name))
        assert len([float(x) for x in row[28:].split()]) == 12, row


def test_compare_with_one_diverged_method_writes_table_and_figures(tmp_path, monkeypatch, capsys):
    sets = ["run.horizon=0.2", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=10",
            "actuator.saturation=false", "compare.pd_gravity.controller.Kp=1e12", "compare.pd_gravity.controller.Kd=1e8"]
    argv = ["compare", "--out", str(tmp_path)] + [a for s in sets for a in ("--set", s)]
    assert _cli(argv, monkeypatch, "compare") == 0
    out = capsys.readouterr().out
    table = (tmp_path / "table.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| PD + gravity"))
    assert "diverged at t = " in row and "— / —" in row
    warning = json.loads((tmp_path / "table.json").read_text())["warning"]
    printed = table.removeprefix(f"**Warning: {warning}**\n\n")  # the warning itself goes to stderr, once
    assert "PD + gravity compensation: diverged: the state went non-finite from step" in table and printed in out
    assert warning and printed != table and warning not in out
    assert (tmp_path / "fig7_trajectories.png").stat().st_size > 0 and (tmp_path / "fig8_errors.png").stat().st_size > 0
    rows = json.loads((tmp_path / "table.json").read_text())["rows"]
    assert {r["method"]: r["status"] for r in rows}["pd_gravity"] == "non-finite"
    assert "pd_gravity" in (tmp_path / "table.csv").read_text()


def test_a_huge_recording_is_a_one_line_error_before_compiling(tmp_path, monkeypatch, capsys):
    """run.horizon = 1e6 s with save_every = 1: ~100 GB of trajectory, refused at trace time."""
    argv = ["simulate", "--no-plots", "--out", str(tmp_path / "o"), "--set", "run.horizon=1e6", "--set", "run.save_every=1"]
    assert _cli(argv, monkeypatch, "simulate") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: run.horizon = 1e+06 s") and "raise run.save_every" in err[0]
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_sweep_counts_diverged_rollouts_and_says_from_when(tmp_path, monkeypatch, capsys):
    from diffctrl import config

    sets = ["sweep.n=4", "sweep.batch=4", "run.save_every=1", *FAST, *DIVERGE]
    argv = ["sweep", "--no-progress", "--config", str(config.packaged_config("sweep_two_link.toml")),
            "--out", str(tmp_path)] + [a for s in sets for a in ("--set", s)]
    assert _cli(argv, monkeypatch, "sweep") == 0
    out = capsys.readouterr().out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["status"]["non-finite"] == 4 and s["diverged"]["n"] == 4 and 0 < s["diverged"]["earliest_t"] < 0.2
    assert "diverged (state non-finite): 4 rollouts, the earliest from t = " in out
    assert (tmp_path / "metrics_cdf.png").stat().st_size > 0
