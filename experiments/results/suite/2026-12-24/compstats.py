"""Per-test compile stats: backend compiles, their seconds, persistent-cache hits."""
import collections, os, time
import pytest

_stats = collections.defaultdict(lambda: [0, 0.0, 0, 0.0])  # compiles, secs, cache hits, tracing secs
_cur = ["<collect>"]

def _dur(event, secs, **kw):
    s = _stats[_cur[0]]
    if event == "/jax/core/compile/backend_compile_duration":
        s[0] += 1; s[1] += secs
    elif event == "/jax/core/compile/jaxpr_trace_duration":
        s[3] += secs

def _ev(event, **kw):
    if event == "/jax/compilation_cache/cache_hits":
        _stats[_cur[0]][2] += 1

def pytest_sessionstart(session):
    import jax
    jax.monitoring.register_event_duration_secs_listener(_dur)
    jax.monitoring.register_event_listener(_ev)
    if os.environ.get("COMPLOG"):
        _setup_log(jax)

@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _cur[0] = item.nodeid
    t, c = time.time(), time.process_time()
    yield
    _stats[item.nodeid].append(time.time() - t)
    _stats[item.nodeid].append(time.process_time() - c)
    _cur[0] = "<between>"

def pytest_sessionfinish(session):
    out = os.environ.get("COMPSTATS_OUT", "/tmp/suite/compstats.txt")
    with open(out, "a") as f:
        for k, v in sorted(_stats.items(), key=lambda kv: -kv[1][-1] if len(kv[1]) > 4 else 0):
            wall = v[4] if len(v) > 4 else 0
            cpu = v[5] if len(v) > 5 else 0
            f.write(f"{wall:7.1f}s wall {cpu:7.1f}s cpu {v[0]:4d} compiles {v[1]:7.1f}s compile {v[3]:6.1f}s trace {v[2]:3d} hits  {k}\n")

def _setup_log(jax):
    import logging
    jax.config.update("jax_log_compiles", True)
    _fh = open(os.environ["COMPLOG"], "a")
    class _H(logging.Handler):
        def emit(self, rec):
            msg = rec.getMessage()
            if msg.startswith("Finished") :
                _fh.write(f"{_cur[0].split('::')[-1][:50]} | {msg[:200]}\n"); _fh.flush()
    for name in ("jax",):
        lg = logging.getLogger(name); lg.addHandler(_H()); 
