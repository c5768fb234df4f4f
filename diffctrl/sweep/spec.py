"""A sweep's spec: the ``[sweep]`` schema, validation of a config with a [sweep] section
(:func:`from_raw`, one-line ConfigError on mistakes) and what the rows depend on."""
from __future__ import annotations

import copy
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffctrl import config as config_lib, io, metrics as metrics_lib, scenarios
from diffctrl.config import ConfigError, Field

SWEEP = {
    "n": Field("int", None, gt=0, lt=2 ** 31, doc="number of rollouts (rollout i is indexed by an int32)"),
    "batch": Field("int", 64, gt=0, lt=2 ** 31, doc="rollouts per device per compiled call"),
    "rank_by": Field("str", "mae_steady_deg", doc="metric ranking the worst cases (max over joints)"),
    "levels": Field("vec", [], nonneg=True, doc="count rollouts whose rank_by exceeds each level"),
    "worst": Field("int", 10, nonneg=True, doc="worst cases listed in summary.json"),
    "trajectories": Field("int", 3, nonneg=True, doc="worst cases re-run with the trajectory"),
}
DEFAULT_METRICS = ("mae_deg", "mae_steady_deg", "rmse_steady_deg", "constraint_ratio", "tau_peak",
                   "effort", "chatter")
ALWAYS_KEPT = ("status", "sat_frac", "first_nonfinite_t")  # the last: when a diverged rollout diverged
# [sweep] keys that only shape how the job runs or is summarised, not the per-rollout numbers:
# left out of the fingerprint, so a resumed sweep may change them.
RUNTIME_KEYS = ("rank_by", "levels", "worst", "trajectories")
QUANTILES = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)
SATURATION_LEVELS = (0.0, 0.01, 0.1)
FORMAT = 1


class Sweep(NamedTuple):
    """A validated sweep: the loop (static), the scenario spec and the options."""

    sim: config_lib.Sim  # loop built for the widest scenario; config includes [sweep]
    spec: scenarios.Spec
    metrics: tuple[str, ...]  # kept per rollout
    fingerprint: str  # sha256 of everything the per-rollout numbers depend on

    @property
    def options(self) -> dict:
        return self.sim.config["sweep"]


def load(path=None, overrides: list[str] | None = None):
    """Read a sweep config (TOML with a [sweep] section) and validate it -> :class:`Sweep`.
    ``path`` a folder (a finished sweep's ``--out``): its results instead, as labelled arrays
    (:func:`diffctrl.sweep.results.load_results` -> ``SweepData``)."""
    if path is not None and Path(path).is_dir():
        from diffctrl.errors import UserError
        from diffctrl.sweep.results import load_results

        if overrides:
            raise UserError(f"diffctrl.sweep.load({str(path)!r}): a results folder takes no overrides")
        return load_results(path)
    return from_raw(config_lib.load_raw(path, overrides))


def from_raw(raw: dict) -> Sweep:
    """Validate a raw config dict with a [sweep] section (one-line ConfigError on mistakes)."""
    if "sweep" not in raw:
        raise ConfigError("missing section [sweep] (a sweep needs at least sweep.n)")
    cfg = config_lib.validate(raw, extra_sections=("sweep",))
    sec = config_lib.validate_section("sweep", raw["sweep"], SWEEP, None, allow_sub=("vary", "metrics"))
    spec = scenarios.parse(cfg, sec.get("vary", {}), where="sweep.vary")
    if spec.grid_size > 1 and sec["n"] % spec.grid_size:
        raise ConfigError(f"sweep.n = {sec['n']} must be a multiple of the grid size {spec.grid_size} "
                          f"(every grid point the same number of times)")
    n_joints = config_lib.plant_kind(cfg["plant"]["kind"]).n_joints(cfg["plant"])
    shapes = jax.eval_shape(lambda: metrics_lib.finalize(
        metrics_lib.init(n_joints, jnp.float32), n_steps=1, dt=1.0, steady_start=0.0,
        constraint=jnp.ones(n_joints)))
    names = sec.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(names, list) or not all(isinstance(m, str) for m in names):
        raise ConfigError(f"sweep.metrics must be a list of metric names, got {names!r}")
    for m in names:
        if m not in shapes:
            raise ConfigError(f"sweep.metrics: unknown metric {m!r} (known: {', '.join(shapes)})")
    kept = tuple(dict.fromkeys([*names, *ALWAYS_KEPT]))
    if sec["rank_by"] not in kept:
        raise ConfigError(f"sweep.rank_by = {sec['rank_by']!r} must be one of the kept metrics "
                          f"({', '.join(kept)})")
    cfg["sweep"] = {**sec, "vary": raw["sweep"].get("vary", {}), "metrics": list(kept)}
    sim = config_lib.Sim(loop=config_lib.build_loop(scenarios.static_config(cfg, spec)),
                         params=config_lib.build_params(cfg), config=cfg, seed=cfg["run"]["seed"])
    return Sweep(sim, spec, kept, fingerprint(cfg))


def results_config(cfg: dict) -> dict:
    out = copy.deepcopy(cfg)
    for key in RUNTIME_KEYS:
        out["sweep"].pop(key, None)
    return out


def fingerprint(cfg: dict) -> str:
    """sha256 of the validated config minus the runtime-only [sweep] keys."""
    return io.fingerprint(identity(cfg))


def identity(cfg: dict) -> dict:
    """What the per-rollout numbers depend on (the run folder's identity; task.follow_k_a is
    part of the config: a drawn controller.k_a moves the constraint with it)."""
    return {"format": FORMAT, "config": results_config(cfg)}

