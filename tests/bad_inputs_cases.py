"""The bad-input corpus replayed by experiments/bad_inputs.py (all of it) and by
tests/test_bad_inputs.py (a subset; it lives here so that no test imports experiments/):
malformed TOML, wrong types, NaN/inf, bounds, bad paths, damaged checkpoints and chunks, non-UTF-8
configs, kills during writes, and valid inputs whose results must be right (exit 0)."""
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


# the short runs' window t in [0.1, 0.2) s lies inside the start-up transient (85 / 18 deg mean
# error, status "not tracking" at the default task.track_tol_deg = 1): a smoke test's threshold
SHORT = ["--set", "run.horizon=0.2", "--set", "run.dt=1e-3", "--set", "run.steady_start=0.1",
         "--set", "run.save_every=1", "--set", "task.track_tol_deg=360"]
SIM = ["simulate", "--no-plots", *SHORT]
TRACK = ["run.horizon=3.0", "run.steady_start=2.0", "task.track_tol_deg=1.0"]  # later --set wins over SHORT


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
    wrapped = ("import sys\nimport diffctrl\nimport jax.numpy as jnp\nfrom diffctrl import config, core, errors, memory\n"
               "try:\n" + "".join(f"    {ln}\n" for ln in src.splitlines()) +
               "except (config.ConfigError, errors.UserError) as e:\n"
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
    return ["tune", "--config", str(ROOT / "diffctrl" / "configs" / "tune_two_link.toml"), *sets, "--out", str(tmp / "tu"),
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


# ---- round 3 (issue 25): every input surface ---------------------------------------------------

def sweep_with(*sets, text: str = SWEEP):
    """A sweep case on the 8-rollout SWEEP config with --set overrides."""
    return dict(setup=write("s.toml", text), argv=lambda tmp, p: sweep_argv(tmp, p, *sum((["--set", x] for x in sets), [])))


def tune_with(*sets):
    return dict(argv=lambda tmp, p: tune_argv(tmp, p, *sum((["--set", x] for x in sets), [])))


COMPARE = ["compare", "--set", "run.horizon=0.5", "--set", "run.steady_start=0.2", "--set", "run.save_every=100"]


def compare_with(*sets, tuned=False):
    return (COMPARE[:1] + (["--tuned", "--no-progress"] if tuned else []) + COMPARE[1:]
            + sum((["--set", x] for x in sets), []) + ["--out", "out"])


def status_is(*allowed: str, folder: str = "out"):
    def check(tmp: Path, out, err):
        path = tmp / folder / "metrics.json"
        if not path.is_file():
            return False, "no metrics.json"
        st = json.loads(path.read_text())["status"]
        return st in allowed, "" if st in allowed else f"status {st!r}, expected one of {allowed}"
    return check


def no_lock_left(folder: str = "out"):
    def check(tmp: Path, out, err):
        left = (tmp / folder / ".diffctrl.lock").exists()
        return (not left), ("a .diffctrl.lock was left" if left else "")
    return check


def damage_bytes(path_glob: str, data: bytes):
    def damage(folder: Path):
        files = sorted(folder.glob(path_glob))
        if not files:
            raise RuntimeError(f"nothing matches {path_glob} in {folder}")
        files[0].write_bytes(data)
    return damage


LONG = "a" * 300
SHORT_API = "['run.horizon=0.2', 'run.dt=1e-3', 'run.steady_start=0.1', 'run.save_every=1']"
API_SIM = f"sim = config.load(None, {SHORT_API})\n"
API_K1 = API_SIM + "b = config.param_builder(sim.config, ['controller.k1'])\n"

CASES += [
    # ---- CLI flags of every job
    Case("cli_simulate_unknown_flag", ["simulate", "--bogus"]),
    Case("cli_simulate_set_without_value", ["simulate", "--set"]),
    Case("cli_reproduce_bad_set", ["reproduce", "--set", "run.dt=0", "--out", "out"]),
    Case("cli_compare_unknown_flag", ["compare", "--nope"]),
    Case("cli_tune_without_config", ["tune"]),
    Case("cli_sweep_rerun_not_an_integer", lambda tmp, p: sweep_argv(tmp, p, "--rerun", "abc"), setup=write("s.toml", SWEEP)),
    Case("cli_sweep_devices_not_an_integer", lambda tmp, p: sweep_argv(tmp, p, "--devices", "x"), setup=write("s.toml", SWEEP)),
    Case("cli_sweep_negative_rerun", lambda tmp, p: sweep_argv(tmp, p, "--rerun", "-1"), setup=done_sweep()),
    Case("cli_sweep_too_many_devices", lambda tmp, p: sweep_argv(tmp, p, "--devices", "64"), setup=write("s.toml", SWEEP)),
    Case("cli_verbose_after_the_job", ["simulate", "-v"]),
    # ---- --set keys: quoting (defect 2)
    Case("set_unquoted_dotted_tune_init", **tune_with("tune.init.controller.k1=70.0")),
    Case("set_unquoted_dotted_sweep_vary", **sweep_with("sweep.vary.plant.delta.high=0.5")),
    Case("set_unclosed_quote_in_key", SIM + ["--set", 'a."b.c=1', "--out", "out"]),
    Case("set_bad_quoted_key", SIM + ["--set", "run.'dt'x=1e-3", "--out", "out"]),
    Case("set_quoted_key_unknown_field", SIM + ["--set", 'run."dt.x"=1e-3', "--out", "out"]),
    Case("valid_set_quoted_sweep_vary", expect="ok", check=lambda tmp, o, e: sweep_complete(tmp, e, ""),
         **sweep_with('sweep.vary."plant.delta".high=0.3')),
    # ---- [run] / [task] bounds and sizes (defects 1, 7)
    Case("bound_more_than_2_31_steps", sim("run.horizon=3e5", "run.dt=1e-4", "run.steady_start=0.2",
                                           "run.save_every=1000000")),
    Case("bound_sample_every_beyond_the_run", sim("run.sample_every=1000")),
    Case("bound_zero_unroll", sim("run.unroll=0")),
    Case("bound_negative_checkpoint_segment", sim("run.checkpoint_segment=-1")),
    Case("bound_zero_track_tol", sim("task.track_tol_deg=0")),
    Case("bound_negative_track_fail", sim("task.track_fail_deg=-1")),
    Case("nan_track_tol", sim("task.track_tol_deg=nan")),
    Case("type_checkpoint_not_bool", sim("run.checkpoint=1")),
    Case("type_noise_enabled_string", sim("noise.enabled='yes'")),
    Case("bound_noise_without_enabled", sim("noise.position_std=0.01")),
    # ---- values finite in float64, not in the run's dtype (defect 3)
    Case("dtype_float32_overflow_gain", sim("controller.k1=1e300")),
    Case("dtype_float32_overflow_disturbance", sim("disturbance.amplitude=[1e39, 1.0]")),
    Case("dtype_float32_overflow_tune_init", **tune_with('tune.init."controller.k1"=1e300')),
    Case("dtype_float32_overflow_tune_high", **tune_with('tune.fields=[{field = "controller.k1", low = 1.0, high = 1e300}]')),
    # ---- every section and kind
    Case("plant_err_m1_minus_one", sim("plant.err_m1=-1.0")),
    Case("plant_q0_string", sim("plant.q0='up'")),
    Case("plant_unknown_key", sim("plant.mass=3.0")),
    Case("plant_kind_jaka_with_the_two_link_keys", sim("plant.kind='jaka'")),
    Case("plant_jaka_q0_wrong_length", **cfg_file("[plant]\nkind = 'jaka'\nq0 = [0.0, 0.0]\n")),
    Case("disturbance_wrong_length", sim("disturbance.amplitude=[1.0, 2.0, 3.0]")),
    Case("disturbance_unknown_key", sim("disturbance.ampl=1.0")),
    Case("actuator_zero_slope", sim("actuator.m_r=0.0")),
    Case("actuator_zero_hysteresis_c", sim("actuator.hysteresis_c=0.0")),
    Case("actuator_inverse_span_below_tau_max", sim("actuator.inverse_span=10.0")),
    Case("actuator_saturation_string", sim("actuator.saturation='on'")),
    Case("observer_zero_l1", sim("observer.l1=0.0")),
    Case("observer_negative_ndo_c1", sim("observer.ndo_c1=-1.0")),
    Case("observer_discretization_choice", sim("observer.discretization='rk4'")),
    Case("observer_ndo_discretization_choice", sim("observer.ndo_discretization='magic'")),
    # --set controller.kind switches the kind (issue 26): the BLF's keys are dropped, with a note
    Case("valid_controller_kind_switch_drops_the_blf_keys", sim("controller.kind='nn_adaptive'"), expect="ok",
         check=lambda tmp, o, e: ("dropped controller.k_a" in o + e, "no note naming the dropped BLF keys")),
    Case("controller_pd_gravity_without_constraint", **cfg_file("[controller]\nkind = 'pd_gravity'\n")),
    Case("controller_pd_gravity_follow_k_a", **cfg_file("[controller]\nkind = 'pd_gravity'\n[task]\nfollow_k_a = true\n")),
    Case("controller_nn_adaptive_zero_centers", **cfg_file("[controller]\nkind = 'nn_adaptive'\ncenters = 0\n")),
    Case("controller_negative_K", sim("controller.K=[-5.0, 5.0]")),
    Case("reference_preset_choice", sim("reference.preset='paper_99'")),
    Case("reference_custom_unequal_rows", sim(*CUSTOM_REF[:2], "reference.amplitude=[[1.0, 2.0], [1.0]]", *CUSTOM_REF[3:])),
    Case("task_constraint_differs_from_k_a", sim("task.constraint=[3.5, 3.5]", "task.follow_k_a=true")),
    Case("task_negative_constraint", sim("task.follow_k_a=false", "task.constraint=[-1.0, 3.0]")),
    # ---- [tune] (defects 4, 9)
    Case("tune_cmaes_popsize_one", **tune_with('tune.method="cmaes"', "tune.cmaes.popsize=1", "tune.budget=64")),
    Case("tune_budget_2_63", **tune_with("tune.budget=9223372036854775808")),
    Case("tune_steps_2_40", **tune_with("tune.steps=1099511627776")),
    Case("tune_unknown_key", **tune_with("tune.stepz=3")),
    Case("tune_method_unknown", **tune_with('tune.method="lbfgs"')),
    Case("tune_weights_unknown_metric", **tune_with("tune.weights={mae = 1.0}")),
    Case("tune_weights_negative", **tune_with("tune.weights={rmse_steady = -1.0}")),
    Case("tune_limits_zero_ratio", **tune_with("tune.limits={chatter = 0.0}")),
    Case("tune_fields_the_plant_without_allow", **tune_with('tune.fields=["plant.m1"]')),
    Case("tune_fields_empty", **tune_with("tune.fields=[]")),
    Case("tune_fields_low_above_high", **tune_with('tune.fields=[{field = "controller.k1", low = 500.0, high = 5.0}]')),
    Case("tune_run_unknown_key", **tune_with("tune.run.horizn=1.0")),
    Case("tune_eps_end_above_start", **tune_with("tune.eps_end=0.5", "tune.eps_start=0.1")),
    Case("tune_vary_static_field", **tune_with('tune.vary={"run.dt" = {dist = "uniform", low = 1e-3, high = 2e-3}}')),
    # ---- [sweep] (defect 4)
    Case("sweep_n_2_63", **sweep_with("sweep.n=9223372036854775808")),
    Case("sweep_n_zero", **sweep_with("sweep.n=0")),
    Case("sweep_batch_zero", **sweep_with("sweep.batch=0")),
    Case("sweep_missing_section", setup=write("s.toml", "[run]\nhorizon = 0.2\n"), argv=sweep_argv),
    Case("sweep_vary_run_field", **sweep_with('sweep.vary={"run.dt" = {dist = "uniform", low = 1e-3, high = 2e-3}}')),
    Case("sweep_vary_unknown_dist", **sweep_with('sweep.vary={"plant.delta" = {dist = "cauchy", low = 0.0, high = 1.0}}')),
    Case("sweep_vary_normal_on_a_positive_gain", **sweep_with('sweep.vary={"controller.k1" = {dist = "normal", mean = 100.0, std = 10.0}}')),
    Case("sweep_metrics_unknown", **sweep_with('sweep.metrics=["nope"]')),
    Case("sweep_rank_by_not_kept", **sweep_with('sweep.rank_by="tau_rms"')),
    Case("sweep_grid_not_dividing_n", **sweep_with('sweep.vary={"controller.k1" = {dist = "grid", values = [50.0, 100.0, 200.0]}}')),
    # ---- [compare] (defect 8)
    Case("compare_negative_gain", compare_with("compare.pd_gravity.controller.Kp=-1.0")),
    Case("compare_unknown_key_in_a_method", compare_with("compare.pd_gravity.controller.nope=1.0")),
    Case("compare_tuned_cmaes_budget_names_compare_tune", compare_with('compare.tune.method="cmaes"', "compare.tune.steps=1",
                                                                      "compare.tune.batch=2", tuned=True)),
    Case("compare_tuned_unknown_method", compare_with('compare.tune.methods=["proposed", "pid"]', tuned=True)),
    Case("compare_tuned_table_not_a_table", compare_with("compare.tune=3", tuned=True)),
    Case("compare_tuned_the_plant_without_allow", compare_with('compare.tune.fields=["plant.m1"]', tuned=True)),
    # ---- the Python API with wrong types and shapes (defect 6)
    Case("api_rollout_params_none", **api(API_SIM + "core.rollout(sim.loop, None)")),
    Case("api_rollout_loop_none", **api(API_SIM + "core.rollout(None, sim.params)")),
    Case("api_rollout_leaf_of_the_wrong_shape", **api(
        API_SIM + "p = sim.params\ncore.rollout(sim.loop, p._replace(controller=p.controller._replace(k1=jnp.ones(3))))")),
    Case("api_param_builder_gain_shape_3", **api(API_K1 + "b({'controller.k1': jnp.ones(3)})")),
    Case("api_param_builder_gain_shape_2x2", **api(API_K1 + "b({'controller.k1': jnp.ones((2, 2))})")),
    Case("api_param_builder_complex", **api(API_K1 + "b({'controller.k1': 1 + 2j})")),
    Case("api_param_builder_dict_value", **api(API_K1 + "b({'controller.k1': {}})")),
    Case("api_param_builder_none_value", **api(API_K1 + "b({'controller.k1': None})")),
    Case("api_param_builder_string_gain", **api(API_K1 + "b({'controller.k1': '100'})")),
    Case("api_param_builder_overflow", **api(API_K1 + "b({'controller.k1': 1e300})")),
    Case("api_param_builder_missing_declared_field", **api(
        API_SIM + "config.param_builder(sim.config, ['controller.k1', 'controller.K'])({'controller.k1': 50.0})")),
    Case("api_param_builder_on_a_raw_dict", **api("config.param_builder({'run': {}}, ['controller.k1'])")),
    Case("api_param_builder_fields_a_string", **api(API_SIM + "config.param_builder(sim.config, 'controller.k1')")),
    Case("api_param_builder_values_a_list", **api(API_K1 + "b([50.0])")),
    Case("api_load_config_int", **api("diffctrl.load_config(123)")),
    Case("api_load_config_overrides_a_string", **api("diffctrl.load_config(None, 'controller.k1=50')")),
    Case("api_load_config_override_not_a_string", **api("diffctrl.load_config(None, [5])")),
    Case("api_missing_config_file", **api("diffctrl.load_config('nope.toml')")),
    Case("api_validate_not_a_dict_section", **api("config.validate({'run': 5})")),
    # ---- output paths and config names the file system refuses (defect 4)
    Case("out_name_too_long", SIM + ["--out", LONG]),
    Case("config_name_too_long", ["simulate", "--config", LONG + ".toml", "--out", "out"]),
    Case("out_sweep_name_too_long", lambda tmp, p: ["sweep", "--config", str(tmp / "s.toml"), "--out", LONG,
                                                    "--no-progress", "--no-plots"], setup=write("s.toml", SWEEP)),
    Case("config_with_a_nul_byte", **cfg_file(b"[run]\nhorizon = 0.2\x00\n")),
    # ---- damaged files of every kind
    Case("sweep_random_bytes_chunk_resume", lambda tmp, p: sweep_argv(tmp, p, "--resume"), expect="ok",
         setup=lambda tmp: (partial_sweep(tmp), damage_bytes("*.npz", bytes(range(256)) * 8)(tmp / "sw" / "chunks")),
         check=lambda tmp, o, e: sweep_complete(tmp, e, "recomputed")),
    Case("sweep_empty_manifest_resume", lambda tmp, p: sweep_argv(tmp, p, "--resume"),
         setup=done_sweep(damage_bytes("sweep.json", b""))),
    Case("sweep_manifest_of_another_job", lambda tmp, p: sweep_argv(tmp, p, "--resume"),
         setup=done_sweep(lambda f: (f / "sweep.json").write_text('{"job": "tune", "format": 1, "fingerprint": "x"}'))),
    Case("tune_random_bytes_checkpoint_resume", lambda tmp, p: tune_argv(tmp, p, "--resume"),
         setup=done_tune(damage_bytes("checkpoint.npz", bytes(range(256)) * 4))),
    Case("tune_damaged_run_record_resume", lambda tmp, p: tune_argv(tmp, p, "--resume"),
         setup=done_tune(damage_bytes("run.json", b'{"job": "tune", "fingerpr'))),
    Case("tune_run_record_without_fingerprint", lambda tmp, p: tune_argv(tmp, p, "--resume"),
         setup=done_tune(damage_bytes("run.json", b'{"job": "tune"}'))),
    # ---- kills during writes, for each job that writes a run folder
    Case("kill_tune_sigkill_then_resume", lambda tmp, p: tune_argv(tmp, p), expect="ok", kill_after=40,
         then=lambda tmp, p: tune_argv(tmp, p, "--resume"), check=no_tmp_left("tu")),
    Case("kill_compare_then_rerun", compare_with(), expect="ok", kill_after=30, timeout=500,
         then=lambda tmp, p: compare_with(), check=lambda tmp, o, e: (
             (tmp / "out" / "table.md").is_file() and not list((tmp / "out").rglob("*.tmp")), "no table or tmp left")),
    Case("interrupt_sweep_then_resume", lambda tmp, p: sweep_argv(tmp, p), expect="ok", setup=write("s.toml", SWEEP_BIG),
         kill_after=25, signal=signal.SIGTERM, then=lambda tmp, p: sweep_argv(tmp, p, "--resume"), check=no_tmp_left("sw")),
    # ---- valid inputs whose result is checked (defects 7, 10)
    Case("valid_window_inside_the_transient_is_not_tracking",
         SIM[:-2] + ["--set", "run.save_every=1", "--out", "out"], expect="ok", check=status_is("not tracking")),
    # a window past the start-up, at the default threshold (SHORT's smoke threshold would pass anything):
    # the paper case is ok there, the broken loops are not
    Case("valid_paper_case_tracks_past_the_start_up", sim(*TRACK), expect="ok", check=status_is("ok")),
    Case("valid_fallen_arm_is_a_failure", sim("actuator.tau_max=1e-30", *TRACK), expect="ok",
         check=status_is("not tracking", "barrier breached", "tracking lost")),
    Case("valid_observer_that_never_converges_is_a_failure", sim("observer.lipschitz=1e-9", *TRACK), expect="ok",
         check=status_is("not tracking", "barrier breached", "tracking lost")),
    Case("valid_simulate_leaves_no_lock_file", sim(), expect="ok", check=no_lock_left()),
    Case("valid_stale_lock_file_is_taken_over", sim(), expect="ok", setup=write("out/.diffctrl.lock", "99999\n"),
         check=no_lock_left()),
    Case("valid_sweep_leaves_no_lock_file", lambda tmp, p: sweep_argv(tmp, p), expect="ok", setup=write("s.toml", SWEEP),
         check=lambda tmp, o, e: ((not (tmp / "sw" / ".diffctrl.lock").exists()) and
                                  "failed (any status but ok):" in o, "lock left, or no failure rate printed")),
]


CLASSES = [  # (name prefix, class in docs/reliability.md)
    ("toml_", "malformed config file"), ("config_", "config file / path"), ("type_", "wrong type"),
    ("set_", "--set key"), ("kind_", "component kind"), ("nan_", "NaN / inf"), ("inf_", "NaN / inf"),
    ("bound_", "bounds and sizes"), ("dtype_", "finite in float64, not in the run's dtype"),
    ("plant_", "section: plant"), ("disturbance_", "section: disturbance"), ("actuator_", "section: actuator"),
    ("observer_", "section: observer"), ("controller_", "section: controller"), ("reference_", "section: reference"),
    ("task_", "section: task"), ("out_", "output path"), ("cli_", "CLI flags"), ("unknown_job", "CLI flags"),
    ("reproduce_", "CLI flags"), ("sweep_without", "CLI flags"), ("kill_", "kill during writes"),
    ("interrupt_", "kill during writes"), ("api_", "Python API"), ("valid_", "valid input, result checked"),
    ("compare_", "[compare]"),
]
DAMAGE_WORDS = ("truncated", "garbage", "random_bytes", "damaged", "empty_manifest", "without_fingerprint",
                "of_another_job", "foreign")


def case_class(name: str) -> str:
    """The class a case is counted under in docs/reliability.md."""
    if any(w in name for w in DAMAGE_WORDS):
        return "damaged file"
    if name.startswith("sweep_"):
        return "[sweep] / sweep folder"
    if name.startswith("tune_"):
        return "[tune] / tune folder"
    return next((c for p, c in CLASSES if name.startswith(p)), "other")
