"""diffctrl.io: atomic writes (umask, no temporary left behind), damaged files named, provenance,
and the run folder (writable before compute, locked, refuses another run or a foreign resume)."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffctrl import cli, errors, io

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def restore_x64():
    """The tune config asks for float64, which the CLI turns on process-wide: restore it."""
    import jax

    before = jax.config.jax_enable_x64
    yield
    jax.config.update("jax_enable_x64", before)


@pytest.fixture
def umask():
    """Set a umask for one test, restored afterwards."""
    saved = []

    def set_(mask):
        saved.append(os.umask(mask))

    yield set_
    if saved:
        os.umask(saved[0])


def tmp_files(folder: Path) -> list[Path]:
    return sorted(folder.rglob("*.tmp"))


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)])
def test_atomic_writes_honour_the_umask(tmp_path, umask, mask, mode):
    umask(mask)
    io.write_json(tmp_path / "a.json", {"x": 1.0})
    io.write_npz(tmp_path / "b.npz", x=np.arange(3))
    io.write_text(tmp_path / "c.txt", "hello")
    for name in ("a.json", "b.npz", "c.txt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode, name


def test_an_exception_during_a_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "result.json"
    io.write_json(path, {"good": True})

    def broken(fh):
        fh.write(b"{\"half\": ")
        raise RuntimeError("disk full, say")

    with pytest.raises(RuntimeError):
        io.atomic_write(path, broken)
    assert json.loads(path.read_text()) == {"good": True}
    assert tmp_files(tmp_path) == []


def test_a_kill_during_a_write_keeps_the_old_file_and_the_folder_cleans_up(tmp_path):
    path = tmp_path / "checkpoint.npz"
    io.write_npz(path, x=np.arange(5))
    code = ("import os, signal, numpy as np; from diffctrl import io\n"
            f"io.atomic_write({str(path)!r}, lambda fh: (fh.write(b'x' * 4096), fh.flush(), "
            "os.kill(os.getpid(), signal.SIGKILL)))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == -signal.SIGKILL
    (orphan,) = tmp_files(tmp_path)
    assert orphan.name.startswith(".checkpoint.npz.")
    np.testing.assert_array_equal(io.read_npz(path)["x"], np.arange(5))  # the old file, whole
    (tmp_path / "run.json").unlink(missing_ok=True)
    with io.RunFolder.open(tmp_path, job="simulate"):
        assert tmp_files(tmp_path) == []


def test_save_figure_is_atomic(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure()
    fig.add_subplot().plot([0, 1], [1, 0])
    path = io.save_figure(fig, tmp_path / "f.png", dpi=50)
    good = path.read_bytes()
    assert good[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError):
        io.save_figure(fig, tmp_path / "f.png", format="no-such-format")
    assert path.read_bytes() == good and tmp_files(tmp_path) == []


def test_damaged_files_are_named_in_one_line(tmp_path):
    io.write_npz(tmp_path / "c.npz", x=np.arange(1000))
    data = (tmp_path / "c.npz").read_bytes()
    (tmp_path / "c.npz").write_bytes(data[: len(data) // 2])
    (tmp_path / "s.json").write_text('{"fingerprint": "ab')
    (tmp_path / "latin1.toml").write_bytes("k = 'caf\xe9'".encode("latin-1"))
    for call, name in ((lambda: io.read_npz(tmp_path / "c.npz", remedy="use --fresh"), "c.npz"),
                       (lambda: io.read_json(tmp_path / "s.json"), "s.json"),
                       (lambda: io.read_json(tmp_path / "latin1.toml"), "latin1.toml")):
        with pytest.raises(errors.CheckpointError) as exc:
            call()
        assert str(tmp_path / name) in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(errors.UserError, match="is not UTF-8 text"):
        io.read_text(tmp_path / "latin1.toml", "config")


def test_run_folder_refuses_a_second_run_while_one_holds_it(tmp_path):
    with io.RunFolder.open(tmp_path / "out", {"a": 1}, job="tune"):
        with pytest.raises(errors.RunFolderError, match=f"in use by another run \\(pid {os.getpid()}\\)"):
            io.RunFolder.open(tmp_path / "out", {"a": 2}, job="tune")
        with pytest.raises(errors.RunFolderError, match="in use"):
            io.RunFolder.open(tmp_path / "out", {"a": 1}, job="tune", resume=True)
    with io.RunFolder.open(tmp_path / "out", {"a": 1}, job="tune", resume=True) as f:  # released
        assert f.resumed


def test_a_finished_run_leaves_no_lock_file(tmp_path):
    """Issue 25, defect 10: the lock file goes with the run; one left by a kill is taken over."""
    out = tmp_path / "out"
    with io.RunFolder.open(out, {"a": 1}, job="tune"):
        assert (out / io.LOCK_NAME).is_file()
    assert not (out / io.LOCK_NAME).exists() and sorted(p.name for p in out.iterdir()) == ["run.json"]
    with io.RunFolder.open(out, job="simulate"):
        pass
    assert not (out / io.LOCK_NAME).exists()
    (out / io.LOCK_NAME).write_text("12345\n")  # a killed run's lock file, no process holds it
    with io.RunFolder.open(out, {"a": 1}, job="tune", resume=True) as f:
        assert f.resumed and (out / io.LOCK_NAME).read_text() == f"{os.getpid()}\n"
    assert not (out / io.LOCK_NAME).exists()


def test_run_folder_refuses_another_run_and_a_foreign_resume(tmp_path):
    out = tmp_path / "out"
    with io.RunFolder.open(out, {"config": {"plant": {"m1": 1.0}}}, job="tune") as f:
        assert not f.resumed and f.record["job"] == "tune"
        (out / "checkpoint.npz").write_bytes(b"state")
    other = {"config": {"plant": {"m1": 2.0}}}
    with pytest.raises(errors.CheckpointError, match=r"refusing to resume: .*run.json was written by a "
                                                     r"different config \(plant.m1: 1.0 there, 2.0 here\)"):
        io.RunFolder.open(out, other, job="tune", resume=True)
    with pytest.raises(errors.RunFolderError, match="holds a run of a different config .*--fresh"):
        io.RunFolder.open(out, other, job="tune")
    with pytest.raises(errors.RunFolderError, match="already holds this tune run: pass --resume"):
        io.RunFolder.open(out, {"config": {"plant": {"m1": 1.0}}}, job="tune")
    with pytest.raises(errors.RunFolderError, match="holds a tune run, not a sweep run"):
        io.RunFolder.open(out, other, job="sweep", resume=True)
    assert (out / "checkpoint.npz").exists()  # nothing was touched
    with io.RunFolder.open(out, other, job="tune", fresh=True) as f:  # --fresh replaces the run
        assert not (out / "checkpoint.npz").exists() and f.record["identity"] == other


def test_run_folder_never_takes_someone_elses_files(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    for fresh in (False, True):
        with pytest.raises(errors.RunFolderError, match="has files but no run.json: not a tune folder"):
            io.RunFolder.open(tmp_path, {"a": 1}, job="tune", fresh=fresh)
    assert (tmp_path / "notes.txt").read_text() == "mine"
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "run.json").write_text("{not json")
    with pytest.raises(errors.CheckpointError, match="run.json is damaged .*--fresh"):
        io.RunFolder.open(tmp_path / "sub", {"a": 1}, job="tune", resume=True)


@pytest.mark.parametrize("where", ["file", "under_file", "proc"])
def test_unwritable_out_is_refused_before_any_compute(tmp_path, capsys, monkeypatch, where):
    from diffctrl import runner

    (tmp_path / "f").write_text("x")
    out = {"file": tmp_path / "f", "under_file": tmp_path / "f" / "sub", "proc": Path("/proc/diffctrl_out")}[where]
    monkeypatch.setattr(runner, "run", lambda *a, **k: pytest.fail("computed before checking --out"))
    assert cli.main(["simulate", "--no-plots", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and str(out) in err, err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(errors.RunFolderError, match="cannot write to output folder"):
            io.RunFolder.open(ro, {"a": 1}, job="tune")
    finally:
        ro.chmod(0o755)


def test_provenance_carries_the_command_line_and_the_commit(tmp_path, capsys, monkeypatch):
    from diffctrl import runner

    monkeypatch.setattr(runner, "run", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    argv = ["simulate", "--no-plots", "--out", str(tmp_path / "o"), "--set", "run.horizon=0.5",
            "--set", "run.steady_start=0.1"]
    assert cli.main(argv) == 130  # stopped where the rollout would start
    assert io.command() == ["diffctrl", *argv]
    prov = io.provenance({"run": {}}, 3)
    assert prov["argv"] == ["diffctrl", *argv] and "--set run.horizon=0.5" in prov["command"]
    assert prov["seed"] == 3 and prov["versions"]["numpy"] == np.__version__
    if (ROOT / ".git").exists():
        assert re.fullmatch(r"[0-9a-f]{40}", prov["git"]["commit"])


@pytest.mark.parametrize("job", [
    ["compare", "--set", "run.horizon=0.5", "--set", "run.steady_start=0.1"],
    ["sweep", "--config", str(ROOT / "configs" / "sweep_two_link.toml"), "--set", "sweep.n=8", "--no-progress"],
    ["tune", "--config", str(ROOT / "configs" / "tune_two_link.toml"), "--no-progress"],
], ids=lambda a: a[0])
def test_every_job_refuses_an_out_under_a_file(tmp_path, capsys, restore_x64, job):
    (tmp_path / "f").write_text("x")
    assert cli.main([*job, "--out", str(tmp_path / "f" / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot create output folder") and err.count("\n") == 1
    assert f"{tmp_path / 'f'} is a file" in err
