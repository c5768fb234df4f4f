"""diffctrl's default XLA flags: applied by the ``diffctrl`` command, and by a library user who
asks for them.  ``import diffctrl`` itself never changes ``XLA_FLAGS``.

On 2-core CPUs XLA's legacy CPU emitters are faster for this workload
(``--xla_cpu_use_fusion_emitters=false``: ~1.5x for the closed loop, ~30x for vmapped MJX,
measured with jaxlib 0.10.2).  Newer jaxlib releases no longer know the flag and abort at
start-up on an unknown flag (seen with jaxlib 0.11.2), so it is only set for jaxlib < 0.11,
never over a user's own XLA_FLAGS, and not at all with DIFFCTRL_XLA_DEFAULTS=0.

XLA reads ``XLA_FLAGS`` once, when jax first initialises its backend, so in your own script
apply the defaults before importing jax::

    from diffctrl import xla_flags
    xla_flags.apply_defaults()          # first: before `import jax`
    import jax, diffctrl

(``from diffctrl import xla_flags`` does not import jax.)  The same from the shell:
``XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python my_script.py`` (jaxlib < 0.11 only).
Called after jax is imported, :func:`apply_defaults` changes nothing and logs a warning, so the
numbers of a script do not depend on the order of its imports without saying so.
"""
from __future__ import annotations

import importlib.metadata
import logging
import os
import sys

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"

log = logging.getLogger(__name__)


def default_flags() -> str:
    """The flags diffctrl would set: the CPU flag for jaxlib < 0.11, else nothing.

    Returns
    -------
    str
        ``""`` when ``DIFFCTRL_XLA_DEFAULTS=0``, jaxlib is missing or >= 0.11.
    """
    if os.environ.get("DIFFCTRL_XLA_DEFAULTS", "1") == "0":
        return ""
    try:
        major, minor = (int(x) for x in importlib.metadata.version("jaxlib").split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return ""
    return CPU_FLAG if (major, minor) < (0, 11) else ""


def apply_defaults() -> bool:
    """Set ``XLA_FLAGS`` to :func:`default_flags` if it is unset and jax is not imported yet.

    Returns
    -------
    bool
        True when ``XLA_FLAGS`` was set by this call.
    """
    flags = default_flags()
    if "XLA_FLAGS" in os.environ or not flags:
        return False
    if "jax" in sys.modules:
        log.warning("diffctrl: jax is already imported, XLA_FLAGS=%s not applied "
                    "(call xla_flags.apply_defaults() before `import jax`)", flags)
        return False
    os.environ["XLA_FLAGS"] = flags
    log.debug("XLA_FLAGS=%s", flags)
    return True
