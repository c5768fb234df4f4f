"""Replay the bad-input corpus (issue 14) against the CLI and the Python API; print a table.

Each case runs ``python -m diffctrl.cli ...`` in a subprocess (short horizons) in its own
scratch folder, or a few lines of Python API in a subprocess.  Verdict:

* ``ok``   -- a user mistake: exit 2, exactly one stderr line ``error: ...`` (argparse's usage +
  ``error:`` line also counts), no traceback; or a valid input: exit 0 and correct results
  (the case's check, e.g. metrics.json with the expected status);
* ``FAIL`` -- anything else (traceback, exit 0 on a bad input, wrong result, several lines,
  ran past its time limit);
* ``skip`` -- the case cannot be set up here (e.g. a read-only mount without the privilege).

    python experiments/bad_inputs.py                 # every case, 2 at a time
    python experiments/bad_inputs.py -k out_ -j 1    # only cases whose name contains "out_"
    python experiments/bad_inputs.py --json table.json   # each row with its class (bad_inputs_cases.case_class)
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the corpus lives with the tests
from bad_inputs_cases import CASES, Case, SkipCase, case_class  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
            "PYTHONUNBUFFERED": "1"}


def _run(argv, cwd, timeout, kill_after=None, sig=signal.SIGKILL):
    """Run argv; with kill_after, send ``sig`` that many seconds in (a kill during the work)."""
    p = subprocess.Popen(argv, cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, errors="replace")
    try:
        if kill_after is not None:
            try:
                out, err = p.communicate(timeout=kill_after)
            except subprocess.TimeoutExpired:
                p.send_signal(sig)
                out, err = p.communicate(timeout=60)
        else:
            out, err = p.communicate(timeout=timeout)
        return p.returncode, out, err
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        return None, out, err


def _message(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if not lines:
        return ""
    if any(ln.startswith("Traceback") for ln in lines):
        return "Traceback ... " + lines[-1]
    errs = [ln for ln in lines if ln.startswith("error:") or ": error:" in ln]
    return (errs[-1] if errs else lines[-1]).strip()


def _clean_error(rc, err: str) -> tuple[bool, str]:
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("sweep:", "tune:"))]
    if rc != 2:
        return False, f"exit {rc}, expected 2"
    if any("Traceback" in ln for ln in lines):
        return False, "traceback"
    if len(lines) == 1 and lines[0].startswith("error: "):
        return True, ""
    if lines and lines[0].startswith("usage:") and ": error:" in lines[-1]:
        return True, "argparse"
    return False, f"{len(lines)} stderr lines"


def _unmount_under(folder: Path):
    """Unmount what a case mounted in its scratch folder (read-only / full-disk cases)."""
    try:
        mounts = [ln.split()[1] for ln in Path("/proc/mounts").read_text().splitlines()]
    except OSError:
        return
    for m in sorted((m for m in mounts if m.startswith(str(folder) + "/")), reverse=True):
        subprocess.run(["umount", m], capture_output=True)


def run_case(case: Case, timeout: float) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="badin_"))
    try:
        return _run_case(case, tmp, timeout)
    finally:
        _unmount_under(tmp)
        shutil.rmtree(tmp, ignore_errors=True)


def _run_case(case: Case, tmp: Path, timeout: float) -> dict:
    t0 = time.perf_counter()
    try:
        prep = case.setup(tmp) if case.setup else None
    except SkipCase as exc:
        return dict(case=case.name, cls=case_class(case.name), rc="-", message=str(exc), verdict="skip", note="", wall=0.0)
    except Exception as exc:  # noqa: BLE001 (a setup step failed: report it, go on)
        return dict(case=case.name, cls=case_class(case.name), rc="-", message=f"setup failed: {exc!r}"[:200],
                    verdict="FAIL", note="setup", wall=0.0)
    argv = case.argv(tmp, prep) if callable(case.argv) else list(case.argv)
    argv = [sys.executable, "-m", "diffctrl.cli", *argv] if case.cli else [sys.executable, "-c", argv[0]]
    rc, out, err = _run(argv, tmp, case.timeout or timeout, case.kill_after, case.signal)
    if case.then is not None:  # the follow-up run (e.g. --resume after a kill)
        argv2 = case.then(tmp, prep)
        rc, out, err = _run([sys.executable, "-m", "diffctrl.cli", *argv2], tmp, case.timeout or timeout)
    msg = _message(err) if rc != 0 else (out.strip().splitlines() or [""])[-1]
    if rc is None:
        verdict, note = False, "timeout"
    elif case.expect == "error":
        verdict, note = _clean_error(rc, err)
    else:
        verdict, note = (rc == 0 and "Traceback" not in err), (f"exit {rc}" if rc else "")
        if verdict and case.check is not None:
            ok, note = case.check(tmp, out, err)
            verdict = verdict and ok
    return dict(case=case.name, cls=case_class(case.name), rc=rc, message=msg[:160], verdict="ok" if verdict else "FAIL",
                note=note, wall=round(time.perf_counter() - t0, 1))


def main():
    ap = argparse.ArgumentParser(description="replay the bad-input corpus against diffctrl")
    ap.add_argument("-k", default="", help="only cases whose name contains this")
    ap.add_argument("-j", "--jobs", type=int, default=2, help="cases run at a time")
    ap.add_argument("--timeout", type=float, default=240.0, help="seconds per case")
    ap.add_argument("--json", help="also write the table as JSON here")
    a = ap.parse_args()
    cases = [c for c in CASES if a.k in c.name]
    with ThreadPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(lambda c: run_case(c, a.timeout), cases))
    w = max(len(r["case"]) for r in rows)
    print(f"{'case':{w}s}  {'exit':>4s}  {'verdict':7s}  message")
    for r in rows:
        note = f" [{r['note']}]" if r["note"] else ""
        print(f"{r['case']:{w}s}  {str(r['rc']):>4s}  {r['verdict']:7s}  {r['message']}{note}")
    counts = {v: sum(r["verdict"] == v for r in rows) for v in ("ok", "FAIL", "skip")}
    tracebacks = sum("Traceback" in r["message"] for r in rows)
    print(f"\n{len(rows)} cases: {counts['ok']} ok, {counts['FAIL']} FAIL, {counts['skip']} skip; "
          f"{tracebacks} tracebacks")
    if a.json:  # the rows with provenance (versions, command line, commit), written atomically
        sys.path.insert(0, str(ROOT))
        from diffctrl import io
        from diffctrl.provenance import provenance

        io.write_json(Path(a.json), {**provenance(None, None), "rows": rows})
    return 0 if counts["FAIL"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
