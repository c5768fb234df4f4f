"""Entry-point setup shared by the CLI jobs: float64 on request, then load the config."""
from __future__ import annotations

import jax

from diffctrl import config as config_lib


def load_for_cli(path, overrides, extra_sections=()):
    """Load a config for a CLI job, enabling float64 first if the config asks for it."""
    raw = config_lib.load_raw(path, overrides)
    if raw.get("run", {}).get("dtype") == "float64":
        jax.config.update("jax_enable_x64", True)
    return config_lib.build(config_lib.validate(raw, extra_sections))
