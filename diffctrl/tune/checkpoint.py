"""Checkpoints of the tuner: plain NPZ (no pickle) in the run folder, tied to the config and
the tune settings (the method's included) by a fingerprint; the per-step history travels with
them.  The method's state is saved as the plain arrays of its ``to_arrays``."""
from __future__ import annotations

import dataclasses

import numpy as np

from diffctrl import io
from diffctrl.errors import CheckpointError, one_line
from diffctrl.tune.problem import Problem

CHECKPOINT = "checkpoint.npz"
FORMAT = 4  # 3: any method (state_<name> arrays), rollouts / wall time in the history; 4: the backtrack keeps its reference loss
HISTORY_KEYS = ("step", "rollouts", "val_rollouts", "wall", "loss", "val_loss", "eps", "lr", "grad_norm",
                "n_ok", "skipped", "backtracked", "step_time")
TIMING_KEYS = ("wall", "step_time")  # differ between an interrupted and an uninterrupted run
REMEDY = "use --fresh to start over (or another --out)"


def identity(problem: Problem) -> dict:
    """What a tuning run's numbers depend on: the evaluation config and the tune settings."""
    return {"config": problem.cfg, "tune": dataclasses.asdict(problem.settings)}


def fingerprint(problem: Problem) -> str:
    """SHA-256 of :func:`identity`: what a checkpoint belongs to."""
    return io.fingerprint(identity(problem))


class History:
    """Per-step records (lists of floats; :data:`HISTORY_KEYS`) and the physical values of the
    step's recorded point (the best validated candidate at a validation step, else the
    method's current point)."""

    def __init__(self, problem: Problem):
        self.rows = {k: [] for k in HISTORY_KEYS}
        self.gains = {p: [] for p in problem.shapes}

    def append(self, row: dict, gains: dict):
        for k in HISTORY_KEYS:
            self.rows[k].append(float(row[k]))
        for p in self.gains:
            self.gains[p].append(np.asarray(gains[p], np.float64).tolist())

    def arrays(self) -> dict:
        out = {f"hist_{k}": np.asarray(v, np.float64) for k, v in self.rows.items()}
        out.update({f"gain_{p}": np.asarray(v, np.float64) for p, v in self.gains.items()})
        return out

    @classmethod
    def from_arrays(cls, problem: Problem, z: dict) -> "History":
        h = cls(problem)
        h.rows = {k: z[f"hist_{k}"].tolist() for k in HISTORY_KEYS}
        h.gains = {p: z[f"gain_{p}"].tolist() for p in h.gains}
        return h


def _scale_arrays(scales: dict) -> dict:
    """The loss scales as arrays: the scalars in scale_names / scale_values, the references of
    tune.limits (arrays) as scale_array_<i> named by scale_array_names."""
    scalar = {k: v for k, v in scales.items() if np.ndim(v) == 0}
    arrays = [(k, v) for k, v in scales.items() if np.ndim(v) > 0]
    out = dict(scale_names=np.asarray(list(scalar)), scale_values=np.asarray(list(scalar.values()), np.float64),
               scale_array_names=np.asarray([k for k, _ in arrays], dtype=str))
    out.update({f"scale_array_{i}": np.asarray(v, np.float64) for i, (_, v) in enumerate(arrays)})
    return out


def _scales(z) -> dict:
    out = {k: float(v) for k, v in zip(z["scale_names"].tolist(), z["scale_values"].tolist())}
    for i, k in enumerate(np.asarray(z.get("scale_array_names", [])).tolist()):  # none before tune.limits
        out[k] = np.asarray(z[f"scale_array_{i}"], np.float64)
    return out


def save_checkpoint(path, problem: Problem, method, state, scales: dict, history: History) -> None:
    arrays = {f"state_{k}": v for k, v in method.to_arrays(state).items()}
    io.write_npz(path, fingerprint=np.asarray(fingerprint(problem)), format=np.asarray(FORMAT),
                 method=np.asarray(method.name), **_scale_arrays(scales), **arrays, **history.arrays())


def read_scales(path) -> dict:
    """The loss scales stored in a checkpoint (the method is built with them before its state
    is restored); the references of tune.limits are arrays."""
    z = io.read_npz(path, remedy=REMEDY)
    try:
        return _scales(z)
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path} is damaged ({one_line(exc)}): {REMEDY}") from None


def load_checkpoint(path, problem: Problem, method):
    """Restore (state, scales, history); a damaged checkpoint or one of another config or tune
    settings (another method included) is a one-line CheckpointError naming the file."""
    z = io.read_npz(path, remedy=REMEDY)
    if str(z.get("fingerprint")) != fingerprint(problem):
        raise CheckpointError(f"checkpoint {path} was written by a different config or tune settings: {REMEDY}")
    try:
        if int(z["format"]) != FORMAT:
            raise ValueError(f"format {int(z['format'])}, this diffctrl reads {FORMAT}")
        if str(z["method"]) != method.name:
            raise ValueError(f"method {str(z['method'])!r}, expected {method.name!r}")
        state = method.from_arrays({k[len("state_"):]: np.asarray(v) for k, v in z.items()
                                    if k.startswith("state_")})
        scales = _scales(z)
        history = History.from_arrays(problem, z)
        if len(history.rows["step"]) != method.steps_done(state):
            raise ValueError("the history does not match the step count")
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path} is damaged ({one_line(exc)}): {REMEDY}") from None
    return state, scales, history
