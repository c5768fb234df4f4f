"""Memory needed by a rollout, checked before anything is allocated or compiled (issue 14):
:func:`check_rollout_memory` refuses, in one line naming run.horizon and run.save_every, a
recorded trajectory that cannot fit (:func:`diffctrl.core.rollout` calls it when it traces a trajectory rollout)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from diffctrl.errors import ResourceError

__all__ = ["HOST_COPIES", "RECORD_FIELDS", "ResourceError", "available_memory_bytes", "check_rollout_memory",
           "estimate_rollout_bytes"]


RECORD_FIELDS = 13  # len(core.StepRecord._fields): t and 12 per-joint arrays (core checks it at import)
HOST_COPIES = 2  # a recorded trajectory lives on the device and once more on the host (np.asarray)


def estimate_rollout_bytes(config, dtype, *, batch: int = 1, trajectory: bool = True) -> int:
    """Bytes the recorded output of ``batch`` rollouts takes: (n_steps / save_every) saved
    samples × the :class:`StepRecord` fields (``t`` a scalar, the others (n,)) × the dtype size
    × batch.  Metrics mode keeps no trajectory: its carry (a few kB) is not counted."""
    if not trajectory:
        return 0
    n_saved = config.n_steps // config.save_every
    per_sample = 1 + (RECORD_FIELDS - 1) * config.n_joints
    return int(n_saved) * per_sample * jnp.dtype(dtype).itemsize * int(batch)


def available_memory_bytes() -> int | None:
    """Memory a run may use now: the host's MemAvailable (/proc/meminfo, else os.sysconf), and
    on an accelerator also the device's free memory; the smaller.  None if unknown."""
    import os

    host = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    host = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if host is None:
        try:
            host = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            host = None
    sizes = [host] if host else []
    try:
        dev = jax.devices()[0]
        stats = dev.memory_stats() if dev.platform != "cpu" else None
        if stats and "bytes_limit" in stats:
            sizes.append(int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)))
    except Exception:  # noqa: BLE001 (a backend without memory stats: the host figure stands)
        pass
    return min(sizes) if sizes else None


def _gb(x: float) -> str:
    return f"{x / 1e9:.2f} GB" if x >= 1e8 else f"{x / 1e6:.1f} MB"


def check_rollout_memory(config, dtype, *, batch: int = 1, trajectory: bool = True,
                         available: int | None = None, fraction: float = 0.8) -> int:
    """Refuse (:class:`ResourceError`, one line) a rollout whose recorded output, device and host
    copy (:data:`HOST_COPIES`), would exceed ``fraction`` of the available memory; returns the
    estimate in bytes.  Call it before jitting (it only reads the config)."""
    need = HOST_COPIES * estimate_rollout_bytes(config, dtype, batch=batch, trajectory=trajectory)
    avail = available_memory_bytes() if available is None else available
    if avail is not None and need > fraction * avail:
        n_saved = config.n_steps // config.save_every
        raise ResourceError(
            f"run.horizon = {config.n_steps * config.dt:g} s with run.save_every = {config.save_every} records "
            f"{n_saved} samples per rollout: the trajectory of {batch} rollout(s) needs ~{_gb(need)} "
            f"(device + host copy) but {_gb(avail)} is available: raise run.save_every or shorten run.horizon")
    if need > 1e9:
        import logging

        logging.getLogger("diffctrl").warning("the recorded trajectory needs ~%s (device + host copy)", _gb(need))
    return need

