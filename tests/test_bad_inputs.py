"""A representative subset of the bad-input corpus (tests/bad_inputs_cases.py), run in
process through diffctrl.cli.main: exit 2, one line ``error: ...``, no traceback.  The whole
corpus (over 200 cases, subprocesses, kills, damaged files) is experiments/bad_inputs.py."""
import sys
from pathlib import Path

import pytest

from diffctrl import cli

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the corpus beside this file
import bad_inputs_cases  # noqa: E402

BY_NAME = {c.name: c for c in bad_inputs_cases.CASES}
PENDING: dict[str, str] = {}  # case -> reason, for a defect not fixed yet (xfail, strict=False)
SUBSET = ["toml_unclosed_table", "toml_duplicate_key", "toml_non_utf8", "toml_binary_garbage", "config_unknown_key",
          "type_horizon_string", "type_custom_reference_without_offset", "set_without_equals",
          "nan_gain", "nan_in_reference_matrix", "bound_steady_start_in_last_step", "bound_seed_2_32",
          "bound_seed_2_63", "bound_k_a_below_reference", "bound_delta_minus_one", "bound_huge_trajectory_memory",
          "out_is_an_existing_file", "out_under_a_file", "out_empty_string", "out_in_proc",
          "tune_init_not_a_tuned_field", "tune_init_out_of_bounds",
          # issue 25: the defects of round 3 (each failed before its fix)
          "bound_more_than_2_31_steps", "bound_sample_every_beyond_the_run", "set_unquoted_dotted_tune_init",
          "set_unquoted_dotted_sweep_vary", "set_bad_quoted_key", "dtype_float32_overflow_gain",
          "dtype_float32_overflow_tune_init", "tune_cmaes_popsize_one", "tune_budget_2_63", "sweep_n_2_63",
          "out_name_too_long", "config_name_too_long", "tune_fields_the_plant_without_allow",
          "compare_tuned_cmaes_budget_names_compare_tune"]


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(reason=PENDING[n], strict=False))
                                  if n in PENDING else n for n in SUBSET])
def test_bad_input_gives_one_error_line_and_exit_2(name, tmp_path, monkeypatch, capsys):
    case = BY_NAME[name]
    assert case.cli and case.expect == "error"
    monkeypatch.chdir(tmp_path)
    prep = case.setup(tmp_path) if case.setup else None
    argv = case.argv(tmp_path, prep) if callable(case.argv) else list(case.argv)
    rc = cli.main(argv)  # an exception escaping here is the traceback the user would see
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "Traceback" not in err[0]


def test_the_corpus_is_large_and_named_uniquely():
    names = [c.name for c in bad_inputs_cases.CASES]
    assert len(names) >= 150 and len(set(names)) == len(names)
    classes = {n: bad_inputs_cases.case_class(n) for n in names}
    assert "other" not in classes.values(), [n for n, c in classes.items() if c == "other"]
    for surface in ("CLI flags", "[tune] / tune folder", "[sweep] / sweep folder", "[compare]", "Python API",
                    "kill during writes", "damaged file", "section: plant", "section: controller"):
        assert surface in classes.values(), surface
