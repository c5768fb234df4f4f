"""``diffctrl compare``: the table comes from real rollouts, results resume and are refused when
stale, user mistakes are one-line errors with exit status 2."""
from __future__ import annotations

import copy
import json
import tomllib

import jax
import numpy as np
import pytest

from diffctrl import cli, config
from diffctrl import compare, io, runner
from diffctrl.errors import RunFolderError

SHORT = ["run.horizon=0.5", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"]
# A second PD method: it differs from pd_gravity only in floats, so the two run as one batch.
EXTRA = ['compare.pd_soft.label="PD soft"', 'compare.pd_soft.controller.kind="pd_gravity"',
         "compare.pd_soft.controller.Kp=100.0", "compare.pd_soft.observer.use_ndo=false"]


def cli_main(argv, monkeypatch):
    monkeypatch.setattr(cli, "JOBS", {"compare": "diffctrl.jobs.compare"})
    return cli.main(argv)


def run_compare(out, monkeypatch, sets=()):
    argv = ["compare", "--out", str(out)]
    for s in [*SHORT, *sets]:
        argv += ["--set", s]
    return cli_main(argv, monkeypatch)


@pytest.fixture(scope="module")
def compare_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    mp = pytest.MonkeyPatch()
    try:
        assert run_compare(out, mp, EXTRA) == 0
    finally:
        mp.undo()
    return out


# The comparison runs the paper case on the explicit observer's record (docs/observer.md: its
# proposed_ndo60 method diverges with the implicit one), at the explicit form's dt.
EXPLICIT_RECORD = ["observer.discretization='explicit'", "run.dt=1e-4", "run.save_every=100"]


def test_base_case_is_the_paper_case():
    """The compare config's base sections are exactly the paper config on the explicit record."""
    raw = config.load_raw(compare.default_config_path())
    base = config.validate({k: v for k, v in raw.items() if k != "compare"})
    assert base == config.validate(config.load_raw(None, EXPLICIT_RECORD))
    for name, table in raw["compare"].items():
        if name == compare.TUNE_TABLE:
            continue
        # the same state observer for all; only the disturbance observer is a method's own
        assert set(table.get("observer", {})) <= {"use_ndo", "ndo_c1", "ndo_c2"}, name


def direct_rollout(name, table):
    """The method built by hand from the paper config, without the compare job's merging code."""
    raw = config.load_raw(None, EXPLICIT_RECORD + SHORT)
    if "controller" in table:
        raw["controller"] = copy.deepcopy(table["controller"])
        raw["task"] = {"constraint": 100.0}
    raw["observer"].update(table.get("observer", {}))
    sim = config.build(config.validate(raw))
    return io.metrics_report(runner.run(sim).metrics)


def test_table_values_are_those_of_direct_rollouts(compare_out):
    data = json.loads((compare_out / "table.json").read_text())
    raw = config.apply_overrides(tomllib.loads(compare.default_config_path().read_text()), EXTRA)
    rows = {r["method"]: r for r in data["rows"]}
    methods = {k: v for k, v in raw["compare"].items() if k != compare.TUNE_TABLE}  # [compare.tune]: --tuned's
    assert list(rows) == list(methods)  # config order, the extra method last
    for name, table in methods.items():
        ref = direct_rollout(name, table)
        row = rows[name]
        for key, metric in (("mae", "mae_deg"), ("mae_steady", "mae_steady_deg"), ("rmse", "rmse_deg"),
                            ("tau_peak", "tau_peak"), ("constraint_ratio", "constraint_ratio")):
            np.testing.assert_allclose(row[key], ref[metric], rtol=2e-4, err_msg=f"{name} {key}")
        assert row["status"] == ref["status"] != "non-finite"  # a 0.5 s window: "not tracking" for some
        assert row["paper"] == table.get("paper_mae_deg")
    prop = np.asarray(rows["proposed"]["mae_steady"])
    for r in rows.values():
        np.testing.assert_allclose(r["ratio"], np.asarray(r["mae_steady"]) / prop, rtol=1e-9)
    # the two PD methods of one batch got their own gains: the soft one (Kp = 100) saturates less
    assert rows["pd_soft"]["sat"][0] < 0.5 * rows["pd_gravity"]["sat"][0]


def test_short_run_warning_is_printed_once(compare_out, monkeypatch, capsys):
    """The warning goes to stderr once; the table printed after it does not repeat it."""
    assert run_compare(compare_out, monkeypatch, EXTRA) == 0  # every method reused from its run file
    out, err = capsys.readouterr()
    assert (out + err).count("this run is 0.5 s long") == 1 and "warning: this run is 0.5 s long" in err
    assert "| Method |" in out
    assert "table.md, table.csv, table.json, fig7_trajectories.png, fig8_errors.png" in out  # what the job wrote


def test_outputs_and_provenance(compare_out):
    data = json.loads((compare_out / "table.json").read_text())
    prov = data["provenance"]
    assert prov["seed"] == 0 and prov["versions"]["jax"] == jax.__version__
    assert prov["config"]["run"]["horizon"] == 0.5
    assert prov["methods"]["nn_adaptive"]["controller"]["kind"] == "nn_adaptive"
    assert prov["methods"]["nn_adaptive"]["observer"]["use_ndo"] is False
    md = (compare_out / "table.md").read_text()
    assert "0.0114 / 0.0087" in md and "2.1308" in md  # the paper's Table 3 next to ours
    assert md.startswith("**Warning: this run is 0.5 s long") and data["warning"]  # not the paper's 20 s
    lines = (compare_out / "table.csv").read_text().splitlines()
    assert lines[0].startswith("method,label,kind,mae_q1,mae_q2") and len(lines) == 1 + len(data["rows"])
    for fig in ("fig7_trajectories.png", "fig8_errors.png"):
        assert (compare_out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with np.load(compare_out / "runs" / "proposed.npz", allow_pickle=False) as z:
        assert z["q"].shape == (500, 2)


def test_the_library_draws_nothing_the_job_draws_from_its_report(compare_out, tmp_path):
    """compare.compare() writes the tables, which its report lists; the job draws Figures 7-8
    from the report's trajectories."""
    from diffctrl.jobs import compare as compare_job

    figures = {p.name: p.stat().st_mtime_ns for p in compare_out.glob("*.png")}
    raw = config.load_raw(compare.default_config_path(), [*SHORT, *EXTRA])
    report = compare.compare(raw, compare_out, config_file=compare.default_config_path())  # every method reused
    assert {p.name: p.stat().st_mtime_ns for p in compare_out.glob("*.png")} == figures
    assert report.files == ["table.md", "table.csv", "table.json"] and report.steady_start == 0.1
    assert list(report.labels) == list(report.trajectories) == [m.name for m in compare.load_methods(raw)[1]]
    assert compare_job.figures(report, tmp_path) == sorted(p.name for p in tmp_path.iterdir()) == sorted(figures)

    def draw(rep, folder):  # the job passes its figures so: drawn while the folder is still held
        with pytest.raises(RunFolderError, match="in use by another run"):
            io.RunFolder.open(folder, job="compare")
        assert rep.trajectories.keys() == report.trajectories.keys()
        return ["drawn.png"]

    again = compare.compare(raw, compare_out, config_file=compare.default_config_path(), figures=draw)
    assert again.files == [*report.files, "drawn.png"]


def test_rerun_reuses_results_and_refuses_another_config(compare_out, monkeypatch, capsys):
    before = {p.name: p.read_bytes() for p in (compare_out / "runs").iterdir()}
    assert run_compare(compare_out, monkeypatch, EXTRA) == 0
    assert "reusing" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in (compare_out / "runs").iterdir()} == before
    code = run_compare(compare_out, monkeypatch, EXTRA + ["compare.nn_adaptive.controller.gamma=10.0"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "nn_adaptive.npz was written by a different config" in err


@pytest.mark.parametrize("setting, message", [
    ("compare.nn_adaptive.controller.gammma=1.0", "compare.nn_adaptive: unknown key controller.gammma"),
    ("compare.nn_adaptive.controller.gamma=-1.0", "compare.nn_adaptive: controller.gamma must be >= 0, got -1.0"),
    ("compare.fuzzy_adaptive.controller.kind=fuzzy", "controller.kind must be one of"),
    ("compare.robust_adaptive.plant.delta=0.5", "unknown key compare.robust_adaptive.plant"),
    ("compare.nn_adaptve.controller.gamma=1.0", "compare.nn_adaptve has no label"),
    ("compare.pd_gravity.paper_mae_deg=[1.0]", "compare.pd_gravity.paper_mae_deg must be a list of 2 numbers"),
    ("run.dt=-1.0", "run.dt must be > 0, got -1.0"),
])
def test_bad_settings_are_one_line_errors(setting, message, tmp_path, monkeypatch, capsys):
    assert run_compare(tmp_path, monkeypatch, [setting]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and message in err
    assert not (tmp_path / "runs").exists()
