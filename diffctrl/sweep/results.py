"""A finished sweep's rows as labelled arrays, joints as a dimension: :func:`load_results`.

``rollouts.npz`` stores one row per rollout (``metric/<name>``, ``param/<field>``: (n,) or
(n, joints)); ``summary.json`` flattens per-joint columns to ``name[j]`` strings (j from 1).
For analysis the rows are better as arrays whose axes say what they are::

    data = diffctrl.sweep.load_results("results/sweep_two_link")
    data.metric("mae_steady_deg", joint=1)     # (n,) joint 1, deg
    data.metrics["mae_steady_deg"]             # (n, joints)
    data.joints                                # array([1, 2]): the joint axis' labels
    data.to_pandas()                           # rows = rollouts, columns (group, name, joint); pandas optional
    data.to_xarray()                           # Dataset over (rollout, joint); xarray optional

The same type whatever is installed (NumPy only); the converters import pandas / xarray when
called and say in one line what to install when they are missing.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from diffctrl import io
from diffctrl import metrics as metrics_lib
from diffctrl.errors import UserError

ROLLOUTS, SUMMARY = "rollouts.npz", "summary.json"


class SweepData(NamedTuple):
    """One finished sweep.  Per-joint arrays have the joint axis last (index 0 is joint 1)."""

    index: np.ndarray  # (n,) rollout index (reproducible alone: diffctrl sweep --rerun I)
    status: np.ndarray  # (n,) status name per rollout ("ok", "non-finite", ...)
    metrics: dict  # name -> (n,) or (n, joints) array (status excluded: see ``status``)
    params: dict  # drawn config field -> (n,) or (n, joints) array
    joints: np.ndarray  # (joints,) the joint labels 1..n_joints
    summary: dict  # summary.json as written

    def metric(self, name: str, joint: int | None = None) -> np.ndarray:
        """Metric ``name`` per rollout; ``joint`` counted from 1 (as in every table and figure)."""
        return _pick(self.metrics, "metric", name, joint, len(self.joints))

    def param(self, name: str, joint: int | None = None) -> np.ndarray:
        """Drawn field ``name`` per rollout; ``joint`` counted from 1."""
        return _pick(self.params, "param", name, joint, len(self.joints))

    def to_pandas(self):
        """A DataFrame indexed by rollout, columns (group, name, joint): group "metric" /
        "param" / "status"; joint 1..n for per-joint columns, 0 for per-rollout ones."""
        try:
            import pandas as pd
        except ModuleNotFoundError:
            raise UserError("SweepData.to_pandas needs pandas: pip install pandas") from None
        cols = {("status", "status", 0): self.status}
        for group, arrays in (("metric", self.metrics), ("param", self.params)):
            for name, v in arrays.items():
                if v.ndim == 1:
                    cols[(group, name, 0)] = v
                elif v.ndim == 2:
                    cols.update({(group, name, int(j)): v[:, k] for k, j in enumerate(self.joints[:v.shape[1]])})
        frame = pd.DataFrame(cols, index=pd.Index(self.index, name="rollout"))
        frame.columns = pd.MultiIndex.from_tuples(frame.columns, names=["group", "name", "joint"])
        return frame

    def to_xarray(self):
        """An xarray Dataset over dims ("rollout", "joint"), variables "metric/<name>",
        "param/<field>" and "status"."""
        try:
            import xarray as xr
        except ModuleNotFoundError:
            raise UserError("SweepData.to_xarray needs xarray: pip install xarray") from None
        n_j = len(self.joints)
        dims = lambda v: ("rollout",) if v.ndim == 1 else ("rollout", "joint") if v.shape[1] == n_j else None
        data = {"status": (("rollout",), self.status)}
        for group, arrays in (("metric", self.metrics), ("param", self.params)):
            for name, v in arrays.items():
                if (d := dims(v)) is not None:
                    data[f"{group}/{name}"] = (d, v)
        return xr.Dataset(data, coords={"rollout": self.index, "joint": self.joints})


def _pick(arrays: dict, what: str, name: str, joint, n_joints: int) -> np.ndarray:
    if name not in arrays:
        raise UserError(f"no {what} {name!r} in this sweep (it has: {', '.join(sorted(arrays)) or 'none'})")
    v = arrays[name]
    if joint is None:
        return v
    if v.ndim != 2:
        raise UserError(f"{what} {name!r} has one value per rollout, not one per joint: leave joint out")
    if not (isinstance(joint, (int, np.integer)) and 1 <= joint <= v.shape[1]):
        raise UserError(f"joint must be 1..{v.shape[1]} (joints are counted from 1), got {joint!r}")
    return v[:, joint - 1]


def load_results(out) -> SweepData:
    """The rows of the finished sweep in folder ``out`` (``rollouts.npz`` and ``summary.json``)."""
    out = Path(out)
    if not (out / ROLLOUTS).is_file():
        raise UserError(f"{out}: no {ROLLOUTS}: not a finished sweep (diffctrl sweep --out {out}, or --resume)")
    rows = io.read_npz(out / ROLLOUTS, "rerun the sweep with --fresh")
    summary = io.read_json(out / SUMMARY, "rerun the sweep with --resume") if (out / SUMMARY).is_file() else {}
    metrics = {k[7:]: v for k, v in rows.items() if k.startswith("metric/") and k != "metric/status"}
    params = {k[6:]: v for k, v in rows.items() if k.startswith("param/")}
    widths = [v.shape[1] for v in metrics.values() if v.ndim == 2]
    n_joints = max(widths) if widths else 1
    names = np.asarray([metrics_lib.STATUS_NAMES[int(s)] for s in rows["metric/status"]])
    return SweepData(index=rows["index"], status=names, metrics=metrics, params=params,
                     joints=np.arange(1, n_joints + 1), summary=summary)
