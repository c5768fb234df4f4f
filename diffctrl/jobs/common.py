"""What the user-facing jobs share: result files written atomically, provenance, JSON-able
metrics, and a cached jitted runner.

Results and checkpoints are plain data (JSON, TOML, NPZ without pickle), never code.
"""
from __future__ import annotations

import functools
import importlib.metadata
import json
import os
import platform
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from diffctrl import core, metrics as metrics_lib

PACKAGES = ("diffctrl", "jax", "jaxlib", "numpy", "optax", "matplotlib", "mujoco", "mujoco-mjx")


def versions() -> dict:
    """Python, package versions and the JAX backend, for every results file."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out["backend"] = jax.default_backend()
    out["devices"] = [str(d) for d in jax.devices()]
    return out


def to_jsonable(x: Any):
    """Arrays -> lists/floats (NaN/inf -> None-free strings are avoided: JSON gets null)."""
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (jax.Array, np.ndarray, np.generic)):
        a = np.asarray(x)
        if a.dtype == bool:
            return a.tolist()
        if np.issubdtype(a.dtype, np.integer):
            return a.tolist()
        a = a.astype(np.float64)
        return _clean(a.tolist())
    if isinstance(x, float):
        return _clean(x)
    return x


def _clean(v):
    if isinstance(v, list):
        return [_clean(u) for u in v]
    return v if np.isfinite(v) else None


def _atomic_write(path: Path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path, obj) -> None:
    """Write JSON atomically (temp file + fsync + rename): a crash never leaves half a file."""
    data = json.dumps(to_jsonable(obj), indent=2, allow_nan=False).encode()
    _atomic_write(Path(path), lambda fh: fh.write(data))


def write_text(path, text: str) -> None:
    _atomic_write(Path(path), lambda fh: fh.write(text.encode()))


def write_bytes(path, data: bytes) -> None:
    """Write bytes (e.g. a rendered PNG) atomically."""
    _atomic_write(Path(path), lambda fh: fh.write(data))


def write_npz(path, **arrays) -> None:
    """Write an NPZ atomically; load it with ``np.load(path, allow_pickle=False)``."""
    _atomic_write(Path(path), lambda fh: np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()}))


def read_npz(path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def metrics_report(m: dict) -> dict:
    """Metrics as plain Python, with the status as its name."""
    out = to_jsonable(m)
    out["status"] = metrics_lib.STATUS_NAMES[int(np.asarray(m["status"]))]
    return out


@functools.lru_cache(maxsize=32)
def jitted_rollout(loop: core.Loop, trajectory: bool):
    """One compiled rollout per (loop, mode); a second call with new params does not recompile."""
    return jax.jit(lambda params, key: core.rollout(loop, params, key, trajectory=trajectory))


@functools.lru_cache(maxsize=32)
def jitted_batch(loop: core.Loop, trajectory: bool = False):
    """vmap over a leading batch axis of params and keys."""
    return jax.jit(jax.vmap(lambda params, key: core.rollout(loop, params, key, trajectory=trajectory)))


def run(sim, *, trajectory: bool = False, key=None) -> core.RolloutResult:
    """Run one config's rollout (compiled once per loop)."""
    if key is None:
        key = jax.random.PRNGKey(sim.seed)
    return jax.block_until_ready(jitted_rollout(sim.loop, trajectory)(sim.params, key))


def provenance(sim, extra: dict | None = None) -> dict:
    out = {"config": sim.config, "seed": sim.seed, "versions": versions()}
    out.update(extra or {})
    return out
