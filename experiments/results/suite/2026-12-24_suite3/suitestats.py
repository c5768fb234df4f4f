"""Per-test timeline of a pytest(-xdist) run: worker, start/end, wall, process CPU, XLA compiles,
compile / trace / lowering seconds, persistent-cache hits.  `-p suitestats` with this folder on PYTHONPATH;
SUITESTATS_OUT names the folder (one TSV per worker)."""
import collections, os, time
import pytest

_stats = collections.defaultdict(lambda: [0, 0.0, 0, 0.0, 0.0])  # compiles, compile s, hits, trace s, lower s
_cur = ["<collect>"]


def _dur(event, secs, **kw):
    s = _stats[_cur[0]]
    if event == "/jax/core/compile/backend_compile_duration":
        s[0] += 1; s[1] += secs
    elif event == "/jax/core/compile/jaxpr_trace_duration":
        s[3] += secs
    elif event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        s[4] += secs


def _ev(event, **kw):
    if event == "/jax/compilation_cache/cache_hits":
        _stats[_cur[0]][2] += 1


def pytest_sessionstart(session):
    import jax
    jax.monitoring.register_event_duration_secs_listener(_dur)
    jax.monitoring.register_event_listener(_ev)


_rows = []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _cur[0] = item.nodeid
    t, c = time.time(), time.process_time()
    yield
    s = _stats[item.nodeid]
    _rows.append((item.nodeid, t, time.time(), time.process_time() - c, *s))
    _cur[0] = "<between>"


def pytest_sessionfinish(session):
    w = os.environ.get("PYTEST_XDIST_WORKER", "main")
    out = os.environ.get("SUITESTATS_OUT", "/tmp/suitestats")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, f"{w}.tsv"), "w") as f:
        f.write("worker\tnodeid\tstart\tend\twall\tcpu\tcompiles\tcompile_s\thits\ttrace_s\tlower_s\n")
        for nid, t0, t1, cpu, nc, cs, hits, ts, ls in _rows:
            f.write(f"{w}\t{nid}\t{t0:.3f}\t{t1:.3f}\t{t1 - t0:.2f}\t{cpu:.2f}\t{nc}\t{cs:.2f}\t{hits}\t{ts:.2f}\t{ls:.2f}\n")
