"""The package around the science: no import side effects, one version, the public names, the
optional extras, the CLI's XLA defaults and logging."""
import importlib.metadata
import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import diffctrl
from diffctrl import cli, xla_flags

ROOT = Path(__file__).resolve().parents[1]
# run a snippet with diffctrl from this checkout, XLA_FLAGS unset, optional modules blocked
BLOCK = "import sys; sys.modules.update({m: None for m in %r})\n"


def run_py(code: str, *args, block=(), env_extra=None):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(env_extra or {})
    src = (BLOCK % (list(block),) if block else "") + textwrap.dedent(code)
    return subprocess.run([sys.executable, "-c", src, *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=600)


def test_import_has_no_side_effects():
    out = run_py("""
        import os, sys, json
        import diffctrl, diffctrl.cli, diffctrl.xla_flags
        before = ("jax" in sys.modules, os.environ.get("XLA_FLAGS"))
        diffctrl.load_config  # first use imports jax, still without touching XLA_FLAGS
        print(json.dumps([before, ["jax" in sys.modules, os.environ.get("XLA_FLAGS")]]))
    """)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == [[False, None], [True, None]]


def test_cli_applies_the_xla_defaults_before_jax():
    out = run_py("""
        import os, sys
        from diffctrl import cli, xla_flags
        assert "jax" not in sys.modules
        try:
            cli.main(["--version"])
        except SystemExit:
            pass
        print(repr(os.environ.get("XLA_FLAGS")), repr(xla_flags.default_flags()))
    """)
    assert out.returncode == 0, out.stderr
    got, want = out.stdout.splitlines()[-1].split()  # after the --version line
    assert got == (want if want != "''" else "None")


@pytest.mark.parametrize("argv", ["--help", "--version", *(f"{job} --help" for job in cli.JOBS)])
def test_help_and_version_import_no_jax_and_no_other_job(argv):
    """The command as its entry runs it (``python -m diffctrl.cli``): ``--help``, ``--version`` and
    ``JOB --help`` print and exit 0 with neither jax, optax nor matplotlib imported, and no job
    module but the one named."""
    out = run_py("""
        import contextlib, io, json, runpy, sys
        sys.argv = ["diffctrl", *sys.argv[1:]]
        with contextlib.redirect_stdout(io.StringIO()) as buf:
            try:
                runpy.run_module("diffctrl.cli", run_name="__main__")
                code = "no exit"
            except SystemExit as e:
                code = e.code
        heavy = [m for m in ("jax", "optax", "matplotlib") if m in sys.modules]
        jobs = sorted(m for m in sys.modules if m.startswith("diffctrl.jobs.") and m != "diffctrl.jobs.literal")
        print(json.dumps([code, bool(buf.getvalue().strip()), heavy, jobs]))
    """, *argv.split())
    assert out.returncode == 0, out.stderr
    job = argv.split()[0]
    jobs = [job, *({"reproduce": ["simulate"]}.get(job, []))] if job in cli.JOBS else []  # reproduce runs simulate's code
    assert json.loads(out.stdout) == [0, True, [], sorted(cli.JOBS[j] for j in jobs)]


def test_help_texts_read_without_import_equal_the_imported_values():
    """``diffctrl.jobs.literal.literal`` (how --help avoids jax) gives what importing would."""
    names = [(path, "HELP") for path in cli.JOBS.values()] + [
        ("diffctrl.compare.run", "DEFAULT_CONFIG"), ("diffctrl.compare.tuned", "DEFAULT_OUT"), ("diffctrl.analysis", "GAINS")]
    out = run_py("""
        import importlib, json, sys
        from diffctrl.jobs.literal import literal
        names = json.loads(sys.argv[1])
        read = [literal(m, n) for m, n in names]
        assert "jax" not in sys.modules
        print(json.dumps([read, [getattr(importlib.import_module(m), n) for m, n in names]]))
    """, json.dumps(names))
    assert out.returncode == 0, out.stderr
    read, imported = json.loads(out.stdout)
    assert read == imported and all(read)


def test_default_flags_respect_the_switch_and_a_users_flags(monkeypatch):
    monkeypatch.setenv("DIFFCTRL_XLA_DEFAULTS", "0")
    assert xla_flags.default_flags() == ""
    monkeypatch.delenv("DIFFCTRL_XLA_DEFAULTS")
    monkeypatch.setenv("XLA_FLAGS", "--my_flag")
    assert xla_flags.apply_defaults() is False and os.environ["XLA_FLAGS"] == "--my_flag"


def test_one_version(capsys):
    assert diffctrl.__version__ == importlib.metadata.version("diffctrl")
    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"diffctrl {diffctrl.__version__}"


def test_public_names_resolve():
    for name in diffctrl.__all__:
        assert getattr(diffctrl, name) is not None, name
    for module in ("plants", "observers", "controllers", "actuators", "references", "metrics", "sweep", "tune"):
        assert module in diffctrl.__all__
    assert diffctrl.load_config is diffctrl.config.load
    with pytest.raises(AttributeError):
        diffctrl.no_such_name  # noqa: B018
    assert (ROOT / "diffctrl" / "py.typed").is_file()


def test_2dof_core_runs_without_the_optional_extras(tmp_path):
    """mujoco / mujoco-mjx (extra `jaka`) and cma (extra `cmaes`) blocked: every 2-DOF module
    imports, simulate runs, and the JAKA job says in one line what to install (exit 2)."""
    code = """
        import importlib, pkgutil, sys
        import diffctrl, diffctrl.jobs, diffctrl.plots
        skip = {"diffctrl.plants.mjx_arm"}  # the JAKA plant: needs the extra
        for pkg in ("diffctrl", "diffctrl.jobs", "diffctrl.plots", "diffctrl.plants", "diffctrl.observers",
                    "diffctrl.controllers"):
            for m in pkgutil.iter_modules(importlib.import_module(pkg).__path__, pkg + "."):
                if m.name not in skip:
                    importlib.import_module(m.name)
        from diffctrl import cli
        sys.exit(cli.main(sys.argv[1:]))
    """
    block = ("mujoco", "mujoco.mjx", "cma")
    short = ["--set", "run.horizon=0.2", "--set", "run.dt=1e-3", "--set", "run.steady_start=0.1",
             "--set", "run.save_every=1"]
    ok = run_py(code, "simulate", *short, "--no-plots", "--out", tmp_path / "sim", block=block)
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "sim" / "metrics.json").is_file()
    jaka = run_py(code, "reproduce", "jaka", "--out", tmp_path / "jaka", block=block)
    assert jaka.returncode == 2, jaka.stderr
    assert jaka.stderr.strip() == "error: this needs the optional dependency mujoco: pip install 'diffctrl[jaka]'"


def test_verbosity_flags_set_the_diffctrl_logger(capsys):
    log = logging.getLogger("diffctrl.jobs.example")
    try:
        for verbosity, level in ((1, logging.DEBUG), (0, logging.INFO), (-1, logging.WARNING), (-2, logging.ERROR)):
            cli.setup_logging(verbosity)
            assert logging.getLogger("diffctrl").level == level
        cli.setup_logging(-1)
        log.info("hidden")
        log.warning("shown")
        out = capsys.readouterr()
        assert out.out == "" and out.err == "warning: shown\n"
        cli.setup_logging(0)
        log.info("wrote x")
        assert capsys.readouterr().out == "wrote x\n"
        assert sum(isinstance(h, cli.LogHandler) for h in logging.getLogger("diffctrl").handlers) == 1
    finally:
        cli.setup_logging(0)
    with pytest.raises(SystemExit):
        cli.main(["-q", "-v", "--help"])


def test_subpackages_expose_their_modules_after_import_diffctrl():
    out = run_py("""
        import sys
        import diffctrl
        q = [0.1, 0.2]
        print(diffctrl.plants.two_link.mass_matrix(diffctrl.plants.two_link.default_params(), __import__("jax").numpy.array(q)).shape,
              diffctrl.observers.hybrid.__name__, diffctrl.controllers.blf.__name__, "mujoco" in sys.modules)
    """)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["(2,", "2)", "diffctrl.observers.hybrid", "diffctrl.controllers.blf", "False"]
