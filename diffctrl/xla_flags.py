"""Default XLA flags, applied by ``import diffctrl`` when jax is not imported yet.

On 2-core CPUs XLA's legacy CPU emitters are faster for this workload
(``--xla_cpu_use_fusion_emitters=false``: ~1.5x for the closed loop, ~30x for vmapped MJX,
measured with jaxlib 0.10.2).  Newer jaxlib releases no longer know the flag and abort at
start-up on an unknown flag (seen with jaxlib 0.11.2), so it is only set for jaxlib < 0.11,
never over a user's own XLA_FLAGS, and not at all with DIFFCTRL_XLA_DEFAULTS=0.
"""
from __future__ import annotations

import importlib.metadata
import os

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def default_flags() -> str:
    """The flags diffctrl would set: the CPU flag for jaxlib < 0.11, else nothing."""
    if os.environ.get("DIFFCTRL_XLA_DEFAULTS", "1") == "0":
        return ""
    try:
        major, minor = (int(x) for x in importlib.metadata.version("jaxlib").split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return ""
    return CPU_FLAG if (major, minor) < (0, 11) else ""


def apply_defaults() -> None:
    if "XLA_FLAGS" not in os.environ and default_flags():
        os.environ["XLA_FLAGS"] = default_flags()
