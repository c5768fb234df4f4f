import atexit
import gc
import logging
import os
import shutil
import tempfile

from diffctrl import xla_flags

xla_flags.apply_defaults()  # first, before jax: the suite runs with the CLI's XLA flags

# One compiled loop reused by several tests: many tests build the same computation again (a fresh
# jax.jit of a new lambda, a Problem made again with the same settings, the CLI run in a
# subprocess), and on 2 CPU cores the XLA compile, not the rollout, is most of their cost.  JAX's
# persistent compilation cache, keyed on the lowered program, the compile options and XLA_FLAGS,
# hands such a repeat the executable compiled the first time: the same machine code, so the same
# numbers.  It lives in a fresh folder per test session (a clean checkout starts cold, as CI
# does; nothing carries over between runs) and is set through the environment before jax is
# imported, so the CLI subprocesses of the tests share it too.  A JAX_COMPILATION_CACHE_DIR of the
# user's own is left as it is.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="diffctrl-tests-xla-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")  # not the ~ms trivia
import jax  # noqa: E402
import pytest  # noqa: E402

from diffctrl import config  # noqa: E402

# Fewer full garbage collections while the tests trace: tracing a closed loop (its jvp, vmap and
# scan rules) allocates millions of short-lived objects, and each full collection walks the whole
# heap (jax, numpy, mujoco, every jaxpr kept) and runs jax's backend collection after it.  The
# objects alive now (the imported modules) are frozen out of the collections, and the young
# generations are collected less often; the collector still runs, so cyclic garbage is freed.
# Tracing the tuner's forward-mode batch gradient twice took 2.5 instead of 3.3-4.0 CPU-s, and
# test_tune_targets + test_tune_lm 89 instead of 99 CPU-s side by side, peak memory lower
# (experiments/results/suite/2026-12-24_suite3/).  Numbers are unchanged (GC frees memory only).
gc.freeze()
gc.set_threshold(10_000, 20, 100)

SHORT = ["run.horizon=0.5", "run.dt=1e-3", "run.steady_start=0.1", "run.save_every=1"]


@pytest.fixture
def x64():
    """float64 for one test, restored afterwards (the library never toggles it itself)."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)


@pytest.fixture(scope="module")
def x64_module():
    """float64 for a whole test module (``pytestmark = pytest.mark.usefixtures("x64_module")``)."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)


def short_sim(*overrides, base=SHORT, path=None):
    """The paper case on a short horizon / coarse step (small compiles), plus overrides."""
    return config.load(path, list(base) + list(overrides))


_LOG = logging.getLogger("diffctrl")
_LOG_PRISTINE = (list(_LOG.handlers), _LOG.level, _LOG.propagate)  # before any test ran the CLI


@pytest.fixture(autouse=True)
def _global_state_restored():
    """Each test starts with the ``diffctrl`` logger as a library user has it (a CLI run of an
    earlier test or of a module fixture, ``setup_logging``: a stdout handler, INFO, must not make
    a later in-process library call print its notes) and leaves float64 as it found it."""
    _LOG.handlers[:], level, _LOG.propagate = list(_LOG_PRISTINE[0]), _LOG_PRISTINE[1], _LOG_PRISTINE[2]
    _LOG.setLevel(level)
    x64 = jax.config.jax_enable_x64
    yield
    jax.config.update("jax_enable_x64", x64)  # a CLI run in process turns float64 on for a float64 config
