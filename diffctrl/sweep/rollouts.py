"""Rollouts of a sweep by index, and their execution on a 1-D device mesh.

Rollout i runs the scenario ``sample(k_scenario, i)`` with the noise key ``fold_in(k_noise, i)``,
``(k_scenario, k_noise) = split(PRNGKey(seed))``: it depends on the config, the seed and i only.
A chunk is one call of the compiled ``vmap(rollout)`` over exactly ``sweep.batch`` lanes per
device, its batch axis sharded over the mesh (axis ``"batch"``).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from diffctrl import config as config_lib, core, scenarios
from diffctrl.config import ConfigError
from diffctrl.sweep.spec import Sweep


def _keys(seed: int):
    k_scenario, k_noise = jax.random.split(jax.random.PRNGKey(seed))
    return k_scenario, k_noise


def scenario_fn(sw: Sweep):
    """``scenario(index) -> (drawn values {field: array}, LoopParams)``: pure, traceable."""
    setter = config_lib.FieldSetter(sw.sim.config, sw.spec.paths, where="sweep")
    draw = scenarios.make_sampler(sw.spec, sw.sim.params.constraint.dtype)
    k_scenario, _ = _keys(sw.sim.seed)

    def scenario(index):
        values = draw(k_scenario, index)
        return values, setter(sw.sim.params, values)

    return scenario


TRAJECTORY_POINTS = 20000  # a worst case's trajectory: every control step up to this many samples


def trajectory_every(n_steps: int, points: int = TRAJECTORY_POINTS) -> int:
    """The decimation of a worst case's recorded trajectory: 1 (every control step) when the run
    has at most ``points`` steps, else the smallest divisor of ``n_steps`` that keeps it below."""
    s = max(1, -(-n_steps // points))
    while n_steps % s:
        s += 1
    return s


def rollout_fn(sw: Sweep, *, trajectory: bool = False):
    """``one(index) -> (drawn values, RolloutResult)``: rollout ``index`` of the sweep, pure.
    With ``trajectory`` the run is recorded at :func:`trajectory_every` (full resolution up to
    :data:`TRAJECTORY_POINTS` samples), not at ``run.save_every`` (the plots' decimation)."""
    scenario = scenario_fn(sw)
    _, k_noise = _keys(sw.sim.seed)
    loop = sw.sim.loop
    if trajectory:
        every = trajectory_every(loop.config.n_steps)
        loop = loop._replace(config=dataclasses.replace(loop.config, save_every=every))

    def one(index):
        values, params = scenario(index)
        return values, core.rollout(loop, params, jax.random.fold_in(k_noise, index), trajectory=trajectory)

    return one


class Rerun(NamedTuple):
    values: dict  # the drawn field values of the rollout
    metrics: dict  # its kept metrics, bit for bit those of the sweep
    trajectory: core.StepRecord | None  # with trajectory=True: the recorded run ...
    trajectory_metrics: dict | None  # ... and all its metrics (a different program, see rerun)


def rerun(sw: Sweep, index: int, *, devices: int = 1, trajectory: bool = False) -> Rerun:
    """Re-run rollout ``index`` alone.

    The metrics come from the sweep's own program (``sweep.batch`` lanes per device, every lane
    set to ``index``) on ``devices`` devices: pass the row's ``devices`` entry (the mesh size it
    was computed on) and they equal the sweep's row bit for bit.  With ``trajectory=True`` the
    rollout is also run once with its trajectory recorded; that is another XLA program, so in
    float32 its numbers agree only to rounding amplified by the loop (see the module doc).
    """
    n = sw.options["n"]
    if not (isinstance(index, (int, np.integer)) and not isinstance(index, bool) and 0 <= index < n):
        raise ConfigError(f"rollout index must be an integer in [0, {n}), got {index!r}")
    mesh = device_mesh(devices)
    width = sw.options["batch"] * mesh.size
    compiled, sharded = chunk_fn(sw, mesh, width)
    values, mets = compiled(jax.device_put(np.full(width, index, np.int32), sharded))
    lane0 = lambda d: {k: np.asarray(v)[0] for k, v in d.items()}
    traj = traj_metrics = None
    if trajectory:
        _, res = jax.block_until_ready(trajectory_fn(sw)(jnp.asarray(index, jnp.int32)))
        traj, traj_metrics = res.trajectory, res.metrics
    return Rerun(lane0(values), lane0(mets), traj, traj_metrics)


def trajectory_fn(sw: Sweep):
    """jitted ``index -> (values, RolloutResult with trajectory)`` (at :func:`trajectory_every`)."""
    return jax.jit(rollout_fn(sw, trajectory=True))



def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh ("batch") over ``devices``: None = all (global) devices, an int = the first
    that many local devices (single process), or a sequence of devices."""
    if devices is None:
        devs = jax.devices()
    elif isinstance(devices, int):
        local = jax.local_devices()
        if jax.process_count() > 1:
            raise ConfigError("devices: a multi-process sweep always uses every device")
        if not 1 <= devices <= len(local):
            raise ConfigError(f"devices must be between 1 and {len(local)} (the local "
                              f"{local[0].platform} devices), got {devices}")
        devs = local[:devices]
    else:
        devs = list(devices)
    return Mesh(np.asarray(devs), ("batch",))


def chunk_fn(sw: Sweep, mesh: Mesh, width: int):
    """Compiled vmap of the rollout over ``width`` indices, batch axis sharded over the mesh."""
    one = rollout_fn(sw)
    keep = sw.metrics

    def batch(indices):
        values, res = jax.vmap(one)(indices)
        return values, {k: res.metrics[k] for k in keep}

    sharded = NamedSharding(mesh, PartitionSpec("batch"))
    fn = jax.jit(batch, in_shardings=sharded, out_shardings=NamedSharding(mesh, PartitionSpec()))
    return fn.lower(jax.ShapeDtypeStruct((width,), jnp.int32, sharding=sharded)).compile(), sharded

