"""Entry-point setup shared by the CLI jobs: float64 on request, then load the config."""
from __future__ import annotations

import jax

from diffctrl import config as config_lib


def load_raw_for_cli(path, overrides) -> dict:
    """Read a raw config for a CLI job, enabling float64 first if any of its time loops asks
    for it (``run.dtype``, or the tuner's ``tune.run.dtype``)."""
    raw = config_lib.load_raw(path, overrides)
    tune = raw.get("tune")
    runs = [raw.get("run"), tune.get("run") if isinstance(tune, dict) else None]
    if any(isinstance(r, dict) and r.get("dtype") == "float64" for r in runs):
        jax.config.update("jax_enable_x64", True)
    return raw


def load_for_cli(path, overrides, extra_sections=()):
    """Load a config for a CLI job, enabling float64 first if the config asks for it."""
    return config_lib.build(config_lib.validate(load_raw_for_cli(path, overrides), extra_sections))
