"""Every script under experiments/ runs and is indexed in experiments/README.md: each one's
``--help`` in one child process (the measurements take minutes to hours at full size; their smoke
modes are tested next to the code they measure, bench_two_link.py's here).  The modules the scripts import (the parts of the GPU suite) are named here and
must not be scripts; no test imports experiments/ (what a test needs lives in the library or in
tests/)."""
import ast
import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = {"gpu_cli_parts.py", "gpu_parts.py"}  # imported (by gpu_suite.py), not run
DRIVER = r'''
import contextlib, io, json, runpy, sys, traceback
out = {}
for path in sys.argv[1:]:
    sys.argv, buf = [path, "--help"], io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            runpy.run_path(path, run_name="__main__")
        out[path] = "ran without exiting"
    except SystemExit as e:
        out[path] = "ok" if e.code in (0, None) and "usage:" in buf.getvalue() else f"exit {e.code}"
    except BaseException:
        out[path] = traceback.format_exc()[-600:]
print(json.dumps(out))
'''


def test_every_experiment_script_has_a_working_help():
    scripts = sorted(p for p in (ROOT / "experiments").glob("*.py") if p.name not in MODULES)
    assert len(scripts) > 20 and all((ROOT / "experiments" / m).exists() for m in MODULES)
    r = subprocess.run([sys.executable, "-c", DRIVER, *map(str, scripts)], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert {Path(k).name: v for k, v in got.items() if v != "ok"} == {}


def test_bench_two_link_table3_smoke(tmp_path):
    """bench_two_link.py --table3 (docs/performance.md's CPU rows and simulated s per wall s at Table
    3's accuracy, one run) at tiny sizes: each loop printed as its config builds it (the JAX loop
    implicit at the packaged dt = 2e-3, the NumPy loop explicit at 1e-4), and the JSON's rows."""
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "experiments/bench_two_link.py", "--smoke", "--table3", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "observer implicit, dt = 0.002 s, 20 steps per rollout" in r.stdout
    assert "--set run.dt=1e-4: observer explicit, dt = 0.0001 s, 20 steps (one rollout)" in r.stdout
    assert "| JAX jit + vmap, metrics only | implicit, 0.002 | 4 |" in r.stdout
    d = json.loads(out.read_text())
    t3 = d["table3"]
    assert t3["jax_loop"]["observer"] == "implicit" and t3["jax_loop"]["dt"] == 2e-3
    assert t3["numpy_loop"]["observer"] == "explicit" and t3["numpy_loop"]["dt"] == 1e-4
    assert [x["batch"] for x in t3["jax"]] == [1, 4] and all(x["sim_s_per_s"] > 0 for x in t3["jax"])
    assert t3["numpy_single_sim_s_per_s"] > 0 and {"git", "command", "versions"} <= set(d["provenance"])


def test_shell_scripts_parse():
    for path in sorted((ROOT / "experiments").glob("*.sh")):
        r = subprocess.run(["bash", "-n", str(path)], capture_output=True, text=True)
        assert r.returncode == 0, (path.name, r.stderr)


def test_the_index_names_every_script():
    """experiments/README.md has one row per script (.py and .sh), and no row of a script that is gone."""
    rows = set(re.findall(r"^\| `([\w.-]+\.(?:py|sh))` \|", (ROOT / "experiments" / "README.md").read_text(), re.M))
    scripts = {p.name for p in (ROOT / "experiments").iterdir() if p.suffix in (".py", ".sh")}
    assert rows == scripts, (sorted(scripts - rows), sorted(rows - scripts))


def test_no_test_imports_experiments():
    """What a test needs from an experiment lives in the library (or tests/): no test puts
    experiments/ on sys.path, loads a file from it or imports a module named as one of its scripts."""
    scripts = {p.stem for p in (ROOT / "experiments").glob("*.py")}
    reach = re.compile(r"(?:sys\.path\.(?:insert|append)|spec_from_file_location)\(.*experiments")  # on one line
    bad = {}
    for path in sorted((ROOT / "tests").glob("*.py")):
        text = path.read_text()
        names = set()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                names.add(node.module.split(".")[0])
        if found := sorted(names & scripts) + reach.findall(text):
            bad[path.name] = found
    assert not bad, bad


RESULTS = ROOT / "experiments" / "results"
CITED = re.compile(r"experiments/results/[\w./*{},+-]*")


def _expand(path: str) -> list[str]:
    """`a.{json,png}` -> [a.json, a.png] (one brace group, as the docs write them)."""
    m = re.search(r"\{([^{}]*)\}", path)
    return [path[:m.start()] + alt + path[m.end():] for alt in m.group(1).split(",")] if m else [path]


def _index_results() -> set[str]:
    """The results cells of experiments/README.md's tables, as paths under results/: "`a`, `b`"
    or "`folder/`: `a`, `b`" (each under folder); "default ... (none kept)" and "—" name none."""
    out = set()
    for line in (ROOT / "experiments" / "README.md").read_text().splitlines():
        cells = line.split(" | ")
        if not line.startswith("| `") or len(cells) < 3:
            continue
        cell = cells[3] if len(cells) >= 5 else cells[0][2:]  # script tables: 4th column; CLI table: 1st
        if "none kept" in cell or cell.strip() == "—":
            continue
        folder, _, rest = cell.partition("`: ") if re.match(r"`[\w.-]+/`: ", cell) else ("", "", cell)
        folder = folder.strip("`")
        for name in re.findall(r"`([^`]+)`", rest):
            out.update(folder + p for p in _expand(name))
    return out


def test_cited_results_exist_and_results_holds_folders_only():
    """Every experiments/results/... path cited in docs/, README.md and experiments/README.md
    (globs and {a,b} included) and every file of the index's results column exists; results/ holds
    folders only (results/<writer>/<name>, experiments/README.md)."""
    loose = sorted(p.name for p in RESULTS.iterdir() if not p.is_dir())
    assert loose == [], f"files directly in experiments/results/ (move them under results/<writer>/): {loose}"
    texts = {p: p.read_text() for p in [ROOT / "README.md", ROOT / "experiments" / "README.md",
                                        *sorted((ROOT / "docs").glob("*.md"))]}
    cited = {(p.relative_to(ROOT).as_posix(), m.rstrip(".,;:")) for p, t in texts.items() for m in CITED.findall(t)}
    assert len(cited) > 50
    missing = sorted((doc, c) for doc, c in cited for path in _expand(c)
                     if not (list(ROOT.glob(path)) if "*" in path else (ROOT / path).exists()))
    assert missing == [], missing
    indexed = _index_results()
    assert len(indexed) > 30
    missing = sorted(p for p in indexed if not (list(RESULTS.glob(p)) if "*" in p else (RESULTS / p).exists()))
    assert missing == [], missing
