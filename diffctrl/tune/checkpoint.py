"""Checkpoints of the tuner: plain NPZ (no pickle) in the run folder, tied to the config and
the tune settings by a fingerprint; the per-step history travels with them."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import io
from diffctrl.errors import CheckpointError
from diffctrl.tune.optim import TuneState
from diffctrl.tune.problem import Problem

CHECKPOINT = "checkpoint.npz"
FORMAT = 2  # 2: the optimiser state is backtrack_on_failure's
HISTORY_KEYS = ("step", "loss", "val_loss", "eps", "lr", "grad_norm", "n_ok", "skipped", "backtracked",
                "step_time")
REMEDY = "use --fresh to start over (or another --out)"


def identity(problem: Problem) -> dict:
    """What a tuning run's numbers depend on: the evaluation config and the tune settings."""
    return {"config": problem.cfg, "tune": dataclasses.asdict(problem.settings)}


def fingerprint(problem: Problem) -> str:
    """SHA-256 of :func:`identity`: what a checkpoint belongs to."""
    return io.fingerprint(identity(problem))


class History:
    """Per-step records (lists of floats) and the physical gains after every step."""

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


def save_checkpoint(path, problem: Problem, state: TuneState, scales: dict, history: History) -> None:
    leaves = {f"state_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}
    io.write_npz(path, fingerprint=np.asarray(fingerprint(problem)), format=np.asarray(FORMAT),
                 scale_names=np.asarray(list(scales)), scale_values=np.asarray(list(scales.values()), np.float64),
                 **leaves, **history.arrays())


def load_checkpoint(path, problem: Problem, template: TuneState):
    """Restore (state, scales, history); a damaged checkpoint or one of another config is a
    one-line CheckpointError naming the file."""
    z = io.read_npz(path, remedy=REMEDY)
    if str(z.get("fingerprint")) != fingerprint(problem):
        raise CheckpointError(f"checkpoint {path} was written by a different config or tune settings: {REMEDY}")
    leaves, treedef = jax.tree.flatten(template)
    try:
        if int(z["format"]) != FORMAT:
            raise ValueError(f"format {int(z['format'])}, this diffctrl reads {FORMAT}")
        arrays = [np.asarray(z[f"state_{i}"]) for i in range(len(leaves))]
        for a, x in zip(arrays, leaves):
            if a.shape != np.shape(x):
                raise ValueError(f"a state entry has shape {a.shape}, expected {np.shape(x)}")
        scales = dict(zip(z["scale_names"].tolist(), z["scale_values"].tolist()))
        history = History.from_arrays(problem, z)
        if len(history.rows["step"]) != int(arrays[0]):
            raise ValueError("the history does not match the step count")
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path} is damaged ({io._one_line(exc)}): {REMEDY}") from None
    state = jax.tree.unflatten(treedef, [jnp.asarray(a, x.dtype) for a, x in zip(arrays, leaves)])
    return state, scales, history
