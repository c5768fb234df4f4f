"""``diffctrl compare --tuned``: every method tuned by the same tuner at the same budget on the
same scenarios, evaluated on the same held-out scenarios and loop; the table has every column, a
killed run resumes to the uninterrupted result, user mistakes are one-line errors (exit 2)."""
from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from diffctrl import cli, compare, config, runner
from diffctrl.compare import table as table_lib
from diffctrl.compare import tuned as compare_tuned

# Two methods, a tiny budget on a short horizon (the default loop: implicit observer, dt = 2e-3).
TINY = ["run.horizon=0.6", "run.steady_start=0.2",
        'compare.tune.methods=["proposed", "pd_gravity"]',
        "compare.tune.steps=3", "compare.tune.batch=2", "compare.tune.val_batch=2", "compare.tune.val_every=1",
        "compare.tune.eval_batch=3", "compare.tune.run.horizon=0.4", "compare.tune.run.steady_start=0.2",
        'compare.tune.run.dtype="float32"',
        "task.track_tol_deg=360"]  # the 0.2-0.6 s window lies in the start-up transient: a smoke test's threshold
METHODS = ("proposed", "pd_gravity")


def cli_main(argv, monkeypatch):
    monkeypatch.setattr(cli, "JOBS", {"compare": "diffctrl.jobs.compare"})
    return cli.main(argv)


def run_tuned(out, monkeypatch, sets=()):
    argv = ["compare", "--tuned", "--no-progress", "--out", str(out)]
    for s in [*TINY, *sets]:
        argv += ["--set", s]
    return cli_main(argv, monkeypatch)


def tiny_raw(*sets):
    return config.load_raw(compare.default_config_path(), [*TINY, *sets])


@pytest.fixture(scope="module")
def tuned_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare_tuned")
    mp = pytest.MonkeyPatch()
    try:
        assert run_tuned(out, mp) == 0
    finally:
        mp.undo()
    return out


def test_table_has_every_column_and_the_tuned_gains(tuned_out):
    data = json.loads((tuned_out / "table.json").read_text())
    rows = {r["method"]: r for r in data["rows"]}
    assert tuple(rows) == METHODS
    md = (tuned_out / "table.md").read_text()
    header = md.splitlines()[0]
    for _, head, _ in table_lib.COLUMNS:
        assert head in header
    assert "0.0114 / 0.0087" in md  # the paper's Table 3 row beside ours
    assert "Tuner: 3 gradient steps x 2 training scenarios = 6 training rollouts per method" in md
    csv_head = (tuned_out / "table.csv").read_text().splitlines()[0].split(",")
    for key in table_lib.PER_JOINT:
        assert f"{key}_q1" in csv_head and f"{key}_q2" in csv_head
    assert set(table_lib.SCALARS) <= set(csv_head)
    for name, r in rows.items():
        for key, _, _ in table_lib.COLUMNS:
            assert key in r
        assert set(r["tuned_gains"]) == set(r["fields"])
        assert r["budget"]["train_rollouts"] == 3 * 2  # equal budget: steps x batch for every method
        ev = data["evaluations"][name]
        assert r["tuned_gains"] == ev["tuned_gains"] and r["initial_gains"] == ev["initial_gains"]
        np.testing.assert_allclose(r["gain"], np.asarray(r["paper_mae"]) / np.asarray(r["tuned_mae"]), rtol=1e-9)
    assert rows["proposed"]["vs_proposed"] == [1.0, 1.0]
    assert rows["proposed"]["initial_gains"]["observer.ndo_c1"] == [40.0, 40.0]  # the paper's Eq. (53) gains
    assert rows["pd_gravity"]["initial_gains"]["controller.Kp"] == [6400.0, 6400.0]
    assert "controller.k1" in rows["proposed"]["fields"] and "controller.Kp" in rows["pd_gravity"]["fields"]
    assert data["provenance"]["methods"]["pd_gravity"]["observer"]["discretization"] == "implicit"


def test_paper_gains_column_is_the_plain_rollout_on_the_same_loop(tuned_out):
    """The nominal paper-gains evaluation equals a direct rollout of the method on the tuned
    comparison's loop (built by compare's merging code, run by the runner); every method meets
    the same held-out scenarios."""
    data = json.loads((tuned_out / "table.json").read_text())
    plan = compare_tuned.load(tiny_raw())
    sets = [tm.problem.sets["eval"] for tm in plan.methods]
    for s in sets[1:]:
        for a, b in zip(jax.tree.leaves(sets[0]), jax.tree.leaves(s)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for tm in plan.methods:
        assert tm.method.sim.config["observer"]["discretization"] == "implicit"
        assert tm.method.sim.config["run"]["dt"] == 2e-3
        direct = runner.run(tm.method.sim).metrics
        stored = data["evaluations"][tm.method.name]["paper"]["nominal"]["mae_steady_deg"]
        np.testing.assert_allclose(stored, np.asarray(direct["mae_steady_deg"]), rtol=1e-4)


KEYS = ("tuned_gains", "selected_step", "paper_mae", "tuned_mae", "paper_chatter", "tuned_chatter",
        "tuned_tau_steady", "tuned_ok")


class Killed(Exception):
    pass


def test_resume_after_a_kill_equals_the_uninterrupted_run(tuned_out, tmp_path):
    """One method (the cheapest compile) killed after its 2nd of 3 steps, then rerun: it continues
    from its checkpoint and ends where the uninterrupted two-method run's row did."""
    raw = tiny_raw('compare.tune.methods=["pd_gravity"]')

    def kill(method, step, row):
        if step == 2:
            raise Killed

    with pytest.raises(Killed):
        compare_tuned.compare_tuned(raw, tmp_path, progress=False, callback=kill)
    assert (tmp_path / "tune" / "pd_gravity" / "checkpoint.npz").exists()
    assert not (tmp_path / "table.json").exists()
    seen = []
    compare_tuned.compare_tuned(raw, tmp_path, progress=False, callback=lambda m, s, r: seen.append((m, s)))
    assert seen == [("pd_gravity", 3)]  # continued from the checkpoint of step 2
    ref = {r["method"]: r for r in json.loads((tuned_out / "table.json").read_text())["rows"]}["pd_gravity"]
    got = json.loads((tmp_path / "table.json").read_text())["rows"][0]
    for key in KEYS:
        assert got[key] == ref[key], key


def test_rerun_reuses_and_a_changed_method_is_refused(tuned_out, monkeypatch, capsys):
    before = (tuned_out / "tune" / "pd_gravity" / compare_tuned.EVALUATION).read_bytes()
    assert run_tuned(tuned_out, monkeypatch) == 0
    assert (tuned_out / "tune" / "pd_gravity" / compare_tuned.EVALUATION).read_bytes() == before
    capsys.readouterr()
    assert run_tuned(tuned_out, monkeypatch, ["compare.pd_gravity.controller.Kd=30.0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "pd_gravity" in err


@pytest.mark.parametrize("setting, message", [
    ('compare.pd_gravity.tune_fields=["controller.Kq"]',
     "compare.pd_gravity: compare.tune.fields + compare.pd_gravity.tune_fields: 'controller.Kq' is not"),
    ('compare.pd_gravity.tune_fields="controller.Kp"', "compare.pd_gravity.tune_fields must be a list"),
    ('compare.tune.methods=["proposed", "pid"]', "compare.tune.methods: unknown method 'pid'"),
    ("compare.tune.loop.controller.k1=3.0", "compare.tune.loop.controller: not a shared section"),
    ("compare.tune.steps=0", "compare.proposed: compare.tune.steps must be in (0, 2147483648)"),
    # issue 25, defect 8: the budget's error in the compare config's names, before anything runs
    ('compare.tune.method="cmaes"', "compare.proposed: compare.tune.budget = 6 is below one step of "
                                    "compare.tune.method = 'cmaes'"),
    ('compare.tune.gains=["observer.l1"]', "compare.tune.gains: use compare.tune.fields"),
    ("compare.pd_gravity.controller.Kd=0.0",
     "compare.pd_gravity: compare.tune.fields + compare.pd_gravity.tune_fields: controller.Kd = [0, 0] on a log scale"),
    ("compare.tune=3", "--tuned needs a [compare.tune] table"),
    ("compare.tune.loop.run.dt=-1.0", "run.dt must be > 0, got -1.0"),
])
def test_bad_settings_are_one_line_errors(setting, message, tmp_path, monkeypatch, capsys):
    assert run_tuned(tmp_path, monkeypatch, [setting]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "run.json").exists()
