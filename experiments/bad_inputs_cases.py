"""The bad-input corpus replayed by experiments/bad_inputs.py (and, a subset, by
tests/test_bad_inputs.py): malformed TOML, wrong types, NaN/inf, bounds, bad paths, damaged
checkpoints and chunks, non-UTF-8 configs, kills during writes, and valid inputs whose results
must be right (exit 0)."""
from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path
from typing import Callable, NamedTuple


class SkipCase(Exception):
    """The case cannot be set up on this machine."""


class Case(NamedTuple):
    name: str
    argv: object  # list of CLI args, or callable(tmp, prep) -> list; for cli=False [python source]
    expect: str = "error"  # "error": exit 2 + one line; "ok": exit 0 (+ check)
    setup: Callable | None = None  # setup(tmp) -> prep
    check: Callable | None = None  # check(tmp, stdout, stderr) -> (ok, note), for expect = "ok"
    cli: bool = True
    kill_after: float | None = None  # send `signal` after this many seconds
    signal: int = signal.SIGKILL
    then: Callable | None = None  # then(tmp, prep) -> argv of a follow-up CLI run (judged instead)
    timeout: float | None = None


SHORT = ["--set", "run.horizon=0.2", "--set", "run.dt=1e-3", "--set", "run.steady_start=0.1",
         "--set", "run.save_every=1"]
SIM = ["simulate", "--no-plots", *SHORT]


def sim(*sets, out="out"):
    args = list(SIM)
    for s in sets:
        args += ["--set", s]
    return args + ["--out", out]


def write(name: str, content: str | bytes):
    def setup(tmp: Path):
        p = tmp / name
        p.parent.mkdir(parents=True, exist_ok=True)
        (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
        return p
    return setup


def cfg_file(content, *sets):
    return dict(setup=write("c.toml", content),
                argv=lambda tmp, p: ["simulate", "--no-plots", "--config", str(p), *SHORT,
                                     *sum((["--set", s] for s in sets), []), "--out", "out"])


def metrics_status(expected: str):
    def check(tmp: Path, out, err):
        path = tmp / "out" / "metrics.json"
        if not path.is_file():
            return False, "no metrics.json"
        m = json.loads(path.read_text())
        ok = m["status"] == expected
        return ok, "" if ok else f"status {m['status']!r}, expected {expected!r}"
    return check


def api(src: str) -> dict:
    """A Python-API case: `src` must raise the library's one-line error (printed as
    ``error: ...``, exit 2) -- anything else escaping is a FAIL."""
    wrapped = ("import sys\nimport diffctrl\nfrom diffctrl import config, core, memory\n"
               "try:\n" + "".join(f"    {ln}\n" for ln in src.splitlines()) +
               "except (config.ConfigError, memory.ResourceError) as e:\n"
               "    print('error:', e, file=sys.stderr); sys.exit(2)\n"
               "print('no error raised', file=sys.stderr); sys.exit(0)\n")
    return dict(argv=[wrapped], cli=False)


# -- sweep / tune folders to damage -------------------------------------------------------------

SWEEP = """[run]
horizon = 0.2
dt = 1.0e-3
steady_start = 0.1
save_every = 1
[sweep]
n = 8
batch = 2
metrics = ["mae_steady_deg"]
worst = 1
trajectories = 0
[sweep.vary]
"plant.delta" = { dist = "uniform", low = 0.0, high = 0.4 }
"""
TUNE_SETS = ["run.horizon=0.3", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1",
             "plant.q0=[1.95, 2.05]", "tune.run.horizon=0.3", "tune.run.dt=1e-3",
             "tune.run.steady_start=0.1", "tune.batch=2", "tune.val_batch=2", "tune.val_every=2",
             "tune.eval_batch=2", "tune.steps=4", "tune.checkpoint_every=1",
             'tune.fields=["controller.k1", "controller.K"]', 'tune.method="gradient"', "tune.budget=0"]
SWEEP_BIG = SWEEP.replace("n = 8\nbatch = 2", "n = 600\nbatch = 4")
ROOT = Path(__file__).resolve().parents[1]


def sweep_argv(tmp, _=None, *extra):
    return ["sweep", "--config", str(tmp / "s.toml"), "--out", str(tmp / "sw"), "--no-progress", "--no-plots", *extra]


def tune_argv(tmp, _=None, *extra):
    sets = sum((["--set", s] for s in TUNE_SETS), [])
    return ["tune", "--config", str(ROOT / "configs" / "tune_two_link.toml"), *sets, "--out", str(tmp / "tu"),
            "--no-progress", *extra]


def _cli(tmp, argv):
    import os
    import sys
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "diffctrl.cli", *argv], cwd=tmp, env=env, capture_output=True,
                       text=True, timeout=600)
    if r.returncode != 0:
        raise RuntimeError(f"setup run failed: {r.stderr.strip().splitlines()[-1:]}")


def done_sweep(damage: Callable[[Path], None] | None = None):
    def setup(tmp: Path):
        (tmp / "s.toml").write_text(SWEEP)
        _cli(tmp, sweep_argv(tmp))
        if damage:
            damage(tmp / "sw")
    return setup


def done_tune(damage: Callable[[Path], None] | None = None):
    def setup(tmp: Path):
        _cli(tmp, tune_argv(tmp))
        if damage:
            damage(tmp / "tu")
    return setup


def truncate(path_glob: str, keep: int = 40):
    def damage(folder: Path):
        files = sorted(folder.glob(path_glob))
        if not files:
            raise RuntimeError(f"nothing matches {path_glob} in {folder}")
        data = files[0].read_bytes()
        files[0].write_bytes(data[:keep])
    return damage


def partial_sweep(tmp: Path):
    """A sweep folder as a kill leaves it: manifest and some chunks (a 600-rollout sweep killed
    once its first chunk is written); returns the chunk files."""
    import os
    import sys
    import time
    (tmp / "s.toml").write_text(SWEEP_BIG)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "diffctrl.cli", *sweep_argv(tmp)], cwd=tmp, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(240):  # kill once the first chunk is written (at most 120 s)
        if any((tmp / "sw" / "chunks").glob("*.npz")) or p.poll() is not None:
            break
        time.sleep(0.5)
    p.kill()
    p.wait()
    chunks = sorted((tmp / "sw" / "chunks").glob("*.npz"))
    if not chunks or (tmp / "sw" / "rollouts.npz").exists():
        raise RuntimeError("the sweep was not cut in the middle (machine too slow or too fast)")
    return chunks


def sweep_complete(tmp: Path, err: str, says: str):
    """The resumed sweep's rollouts.npz holds every rollout of its summary; stderr says ``says``."""
    import numpy as np

    try:
        n = json.loads((tmp / "sw" / "summary.json").read_text())["n"]
        with np.load(tmp / "sw" / "rollouts.npz") as z:
            rows = len(z["index"])
    except Exception as exc:  # noqa: BLE001 (the check reports it)
        return False, f"results unreadable: {type(exc).__name__}"
    if rows != n:
        return False, f"{rows} rows, summary says {n}"
    return (says in err), ("" if says in err else f"stderr lacks {says!r}")


def no_tmp_left(folder: str):
    def check(tmp: Path, out, err):
        left = [p.name for p in (tmp / folder).rglob("*.tmp")]
        return (not left), (f"orphan {left}" if left else "")
    return check


def _tmpfs(tmp: Path, name: str, options: str, why: str) -> Path:
    """A small tmpfs mounted at tmp/name (the case's folder; unmounted after the case)."""
    d = tmp / name
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(d)], capture_output=True)
    if r.returncode != 0:
        raise SkipCase(why)
    return d


def read_only_dir(tmp: Path):
    return _tmpfs(tmp, "ro", "ro,size=1m", "cannot mount a read-only tmpfs here (root ignores chmod)")


def full_disk(tmp: Path):
    return _tmpfs(tmp, "full", "size=64k", "cannot mount a small tmpfs here")


CUSTOM_REF = ["reference.preset='custom'", "reference.offset=[0.0, 0.0]", "reference.amplitude=[[1.0], [1.0]]",
              "reference.omega=[[1.0], [1.0]]", "reference.phase=[[0.0], [0.0]]"]

def _read(path) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


CASES = [
    # ---- malformed TOML / config files
    Case("toml_unclosed_table", **cfg_file("[run\nhorizon = 1.0\n")),
    Case("toml_double_equals", **cfg_file("[run]\nhorizon = = 1.0\n")),
    Case("toml_duplicate_key", **cfg_file("[run]\nhorizon = 1.0\nhorizon = 2.0\n")),
    Case("toml_duplicate_table", **cfg_file("[run]\ndt = 1e-3\n[run]\nseed = 1\n")),
    Case("toml_non_utf8", **cfg_file(b"[run]\n# \xff\xfe caf\xe9\nhorizon = 0.2\n")),
    Case("toml_binary_garbage", **cfg_file(bytes(range(256)) * 4)),
    Case("toml_bare_string", **cfg_file("[run]\ndtype = float64\n")),
    Case("toml_empty_file_is_the_paper_case", expect="ok", check=metrics_status("ok"), **cfg_file("")),
    Case("config_missing", ["simulate", "--config", "nope.toml", "--out", "out"]),
    Case("config_is_a_directory", lambda tmp, p: ["simulate", "--config", str(tmp), "--out", "out"]),
    Case("config_unknown_section", **cfg_file("[runn]\nhorizon = 1.0\n")),
    Case("config_unknown_key", sim("run.horizn=1.0")),
    Case("config_section_is_a_value", **cfg_file("run = 5\n")),
    # ---- wrong types
    Case("type_horizon_string", sim("run.horizon='abc'")),
    Case("type_horizon_bool", sim("run.horizon=true")),
    Case("type_dt_list", sim("run.dt=[1e-3, 1e-3]")),
    Case("type_seed_float", sim("run.seed=1.5")),
    Case("type_save_every_float", sim("run.save_every=0.5")),
    Case("type_gain_string", sim("controller.k1='x'")),
    Case("type_q0_wrong_length", sim("plant.q0=[0.0, 0.0, 0.0]")),
    Case("type_deadzone_choice", sim("actuator.deadzone='cubic'")),
    Case("type_matrix_entry", sim(*CUSTOM_REF[:2], "reference.amplitude=[[1.0], ['a']]", *CUSTOM_REF[3:])),
    Case("type_custom_reference_without_offset", sim(*[s for s in CUSTOM_REF if "offset" not in s])),
    Case("type_dtype_float16", sim("run.dtype='float16'")),
    Case("set_without_equals", SIM + ["--set", "run.horizon", "--out", "out"]),
    Case("set_empty_key_part", SIM + ["--set", "run..dt=1e-3", "--out", "out"]),
    Case("set_through_a_value", SIM + ["--set", "run.horizon.x=1", "--out", "out"]),
    Case("kind_unknown_controller", sim("controller.kind='nope'")),
    Case("kind_unknown_plant", sim("plant.kind='nope'")),
    # ---- NaN / inf
    Case("nan_horizon", sim("run.horizon=nan")),
    Case("inf_dt", sim("run.dt=inf")),
    Case("nan_gain", sim("controller.K=nan")),
    Case("inf_disturbance_entry", sim("disturbance.amplitude=[inf, 1.0]")),
    Case("nan_delta", sim("plant.delta=nan")),
    Case("nan_noise", sim("noise.position_std=nan")),
    Case("nan_in_reference_matrix", sim(*CUSTOM_REF[:2], "reference.amplitude=[[nan], [1.0]]", *CUSTOM_REF[3:])),
    Case("inf_in_reference_matrix", sim(*CUSTOM_REF[:3], "reference.omega=[[inf], [1.0]]", CUSTOM_REF[4])),
    # ---- bounds
    Case("bound_negative_horizon", sim("run.horizon=-1.0")),
    Case("bound_zero_dt", sim("run.dt=0.0")),
    Case("bound_negative_steady_start", sim("run.steady_start=-1.0")),
    Case("bound_steady_start_at_horizon", sim("run.steady_start=0.2")),
    Case("bound_steady_start_in_last_step", sim("run.steady_start=0.1995")),
    Case("bound_horizon_not_multiple_of_dt", sim("run.horizon=0.2005")),
    Case("bound_save_every_not_dividing", sim("run.save_every=7")),
    Case("bound_negative_seed", sim("run.seed=-1")),
    Case("bound_seed_2_32", sim("run.seed=4294967296")),
    Case("bound_seed_2_63", sim("run.seed=9223372036854775808")),
    Case("bound_delta_minus_one", sim("plant.delta=-1.0")),
    Case("bound_k_a_below_reference", sim("controller.k_a=1.0")),
    Case("bound_q0_outside_barrier", sim("plant.q0=[200.0, 0.0]")),
    Case("bound_b_r_below_b_l", sim("actuator.b_r=-5.0", "actuator.b_l=1.0")),
    Case("bound_zero_tau_max", sim("actuator.tau_max=0.0")),
    Case("bound_zero_substeps", sim("run.substeps=0")),
    Case("bound_zero_sample_every", sim("run.sample_every=0")),
    # 1e9 samples of 25 floats (~200 GB with the host copy): refused on any machine, at trace time
    Case("bound_huge_trajectory_memory", sim("run.horizon=1e5", "run.dt=1e-4", "run.save_every=1"), timeout=60),
    # ---- bad output paths
    Case("out_is_an_existing_file", lambda tmp, p: SIM + ["--out", str(p)], setup=write("f.txt", "x")),
    Case("out_under_a_file", lambda tmp, p: SIM + ["--out", str(p / "sub")], setup=write("f.txt", "x")),
    Case("out_in_proc", SIM + ["--out", "/proc/diffctrl_out"]),
    Case("out_dev_null", SIM + ["--out", "/dev/null"]),
    Case("out_empty_string", SIM + ["--out", ""]),
    Case("out_read_only_mount", lambda tmp, d: SIM + ["--out", str(d / "x")], setup=read_only_dir),
    Case("out_full_disk", lambda tmp, d: ["simulate", *SHORT, "--out", str(d / "x")], setup=full_disk),
    Case("out_sweep_is_a_file", lambda tmp, p: ["sweep", "--config", str(tmp / "s.toml"), "--out", str(p),
                                                "--no-progress", "--no-plots"],
         setup=lambda tmp: (write("s.toml", SWEEP)(tmp), write("f.txt", "x")(tmp))[1]),
    # ---- damaged checkpoints, chunks, manifests
    # a damaged chunk is named in a warning, removed and recomputed: exit 0 with complete results
    Case("sweep_truncated_chunk_resume", lambda tmp, p: sweep_argv(tmp, p, "--resume"), expect="ok",
         setup=lambda tmp: (partial_sweep(tmp), truncate("*.npz")(tmp / "sw" / "chunks")),
         check=lambda tmp, o, e: sweep_complete(tmp, e, "recomputed")),
    Case("sweep_truncated_manifest_resume", lambda tmp, p: sweep_argv(tmp, p, "--resume"),
         setup=done_sweep(truncate("sweep.json", 30))),
    Case("sweep_garbage_manifest_resume", lambda tmp, p: sweep_argv(tmp, p, "--resume"),
         setup=done_sweep(lambda f: (f / "sweep.json").write_bytes(b"\x00\xff garbage"))),
    # a damaged rollouts.npz of a finished sweep is rebuilt from its chunks on --resume
    Case("sweep_truncated_results_resume", lambda tmp, p: sweep_argv(tmp, p, "--resume"), expect="ok",
         setup=done_sweep(truncate("rollouts.npz", 100)), check=lambda tmp, o, e: sweep_complete(tmp, e, "")),
    Case("sweep_resume_in_a_foreign_folder", lambda tmp, p: sweep_argv(tmp, p, "--resume"),
         setup=lambda tmp: (write("s.toml", SWEEP)(tmp), write("sw/notes.txt", "mine")(tmp))),
    Case("sweep_rerun_out_of_range", lambda tmp, p: sweep_argv(tmp, p, "--rerun", "99"), setup=done_sweep()),
    Case("sweep_zero_devices", lambda tmp, p: sweep_argv(tmp, p, "--devices", "0"),
         setup=write("s.toml", SWEEP)),
    Case("tune_truncated_checkpoint_resume", lambda tmp, p: tune_argv(tmp, p, "--resume"),
         setup=done_tune(truncate("checkpoint.npz", 64))),
    # --resume with nothing to resume: says so on stderr and starts from step 0
    Case("tune_resume_without_checkpoint", lambda tmp, p: tune_argv(tmp, p, "--resume"), expect="ok",
         check=lambda tmp, o, e: ("nothing to resume" in e, "no 'nothing to resume' warning")),
    Case("tune_second_run_other_settings", lambda tmp, p: tune_argv(tmp, p, "--set", "tune.lr=0.5"),
         setup=done_tune()),
    # tune.init names a field that is not tuned (TUNE_SETS tune k1 and K), and a start out of bounds
    Case("tune_init_not_a_tuned_field", lambda tmp, p: tune_argv(tmp, p, "--set", 'tune.init={"observer.l1" = 5.0}')),
    Case("tune_init_out_of_bounds", lambda tmp, p: tune_argv(tmp, p, "--set", 'tune.init={"controller.K" = -1.0}')),
    # ---- kills during writes (judged on the follow-up run)
    Case("kill_sweep_then_resume", lambda tmp, p: sweep_argv(tmp, p), expect="ok",
         setup=write("s.toml", SWEEP_BIG),
         kill_after=25, then=lambda tmp, p: sweep_argv(tmp, p, "--resume"), check=no_tmp_left("sw")),
    Case("interrupt_tune_then_resume", lambda tmp, p: tune_argv(tmp, p), expect="ok", kill_after=40,
         signal=signal.SIGINT, then=lambda tmp, p: tune_argv(tmp, p, "--resume"), check=no_tmp_left("tu")),
    Case("kill_simulate_then_rerun", SIM + ["--out", "out"], expect="ok", kill_after=12,
         then=lambda tmp, p: SIM + ["--out", "out"], check=metrics_status("ok")),
    # ---- CLI usage
    Case("unknown_job", ["frobnicate"]),
    Case("sweep_without_config", ["sweep"]),
    Case("reproduce_unknown_case", ["reproduce", "nope", "--out", "out"]),
    # ---- valid inputs: exit 0 and the right result
    Case("valid_short_simulate", sim(), expect="ok", check=metrics_status("ok")),
    Case("valid_diverging_loop_reports_non_finite",
         ["simulate", "--no-plots", "--set", "run.horizon=2", "--set", "run.dt=1e-2", "--set", "run.steady_start=1",
          "--set", "run.save_every=1", "--set", "actuator.saturation=false", "--set", "controller.K=1e5",
          "--out", "out"], expect="ok", check=metrics_status("non-finite")),
    Case("valid_spinning_arm_is_tracking_lost",
         ["simulate", "--no-plots", "--set", "run.horizon=4", "--set", "run.dt=1e-3", "--set", "run.steady_start=2",
          "--set", "run.save_every=1", "--set", "actuator.tau_max=3", "--out", "out"],
         expect="ok", check=metrics_status("tracking lost")),
    Case("valid_compare_with_a_diverging_method",
         ["compare", "--set", "run.horizon=0.5", "--set", "run.steady_start=0.2", "--set", "run.save_every=100",
          "--set", "actuator.saturation=false", "--set", "compare.pd_gravity.controller.Kp=1e12",
          "--set", "compare.pd_gravity.controller.Kd=1e8", "--out", "out"], expect="ok",
         check=lambda tmp, o, e: (any((tmp / "out").glob("*.csv")), "no table written")),
    Case("valid_compare_implicit_ndo60_diverges",  # the brief's case: proposed_ndo60 diverges at t = 0.35 s
         ["compare", "--set", "observer.discretization='implicit'", "--set", "run.dt=2e-3", "--set", "run.horizon=1",
          "--set", "run.steady_start=0.5", "--set", "run.save_every=50", "--out", "out"], expect="ok", timeout=400,
         check=lambda tmp, o, e: ("diverged at t = " in _read(tmp / "out" / "table.md")
                                  and (tmp / "out" / "fig8_errors.png").exists(), "no diverged row / figure")),
    # ---- Python API
    Case("api_wrong_type", **api("config.load(None, ['run.horizon=\"x\"'])")),
    Case("api_non_utf8_config", **api("open('c.toml', 'wb').write(b'\\xff\\xfe')\nconfig.load('c.toml')")),
    Case("api_param_builder_static_field", **api(
        "sim = config.load(None, ['run.horizon=0.2', 'run.dt=1e-3', 'run.steady_start=0.1', 'run.save_every=1'])\n"
        "config.param_builder(sim.config, ['noise.position_std'])({'noise.position_std': 0.05})")),
    Case("api_memory_estimate_refuses", **api(
        "sim = config.load(None, ['run.horizon=1e5'])\n"
        "memory.check_rollout_memory(sim.loop.config, 'float32', available=10**9)")),
    Case("api_seed_2_32", **api("config.load(None, ['run.seed=4294967296'])")),
]
