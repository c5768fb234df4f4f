from diffctrl import xla_flags

xla_flags.apply_defaults()  # first, before jax: the suite runs with the CLI's XLA flags
import jax  # noqa: E402
import pytest  # noqa: E402

from diffctrl import config  # noqa: E402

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
