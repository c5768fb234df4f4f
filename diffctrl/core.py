"""The component protocol and the one place where the closed loop is composed.

Every component is built by a factory ``make_x(config, ...) -> Component(init, step)``:

* ``init(params, ...) -> state``
* ``step(params, state, inputs) -> (state, outputs)``

A plant's state must expose ``.q`` and ``.qd`` (the true joint position and velocity); that is
all the loop reads from it.

Both are pure.  ``params`` and ``state`` are pytrees of float arrays (NamedTuples), so
``jax.grad``, ``jax.vmap`` and optax work on them unchanged; everything that changes the code
path (sizes, flags, integrator choices) lives in the frozen, hashable config closed over by the
factory.

:func:`make_loop` wires reference -> observer -> controller -> actuator -> plant into one step,
and :func:`rollout` runs it with ``lax.scan``.  Time stepping per control step k (t_k = k dt,
k counted from ``LoopConfig.k0``; t_k is exact whatever the dtype: an integer step count turned
into a compensated :class:`~diffctrl.timebase.Time`, which the plant and the time signals get):

1. measure y_k = q(t_k) (+ noise), held for ``sample_every`` control steps (multi-rate sampling);
2. advance the observer with y_k and the model torque that acted over [t_{k-1}, t_k];
3. compute the control from the estimates and the reference x_d(t_k + lead dt);
4. pass the command to apply now through the actuator chain (compensation, deadzone,
   hysteresis, saturation): step 3's (``delay = 0``) or step k-1's (``delay = 1``);
5. integrate the plant over [t_k, t_k + dt] with the torque held (zero-order hold).

**Timing model** (``run.delay``, ``run.reference_time``; docs/paper-notes.md): y_k is taken at
t_k; its torque acts over [t_k, t_{k+1}] (delay 0) or one period later (delay 1; the drive gets
0 over [t_0, t_1]); the controller regulates against x_d(t_{k+lead}), lead 1 being the time of
the one-step prediction (``observer.aligned = false``).  The metrics' error is q(t_k) − x_d(t_k).

Batching is ``vmap`` outside: nothing inside a component knows it is batched.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from diffctrl import metrics as metrics_lib, timebase
from diffctrl.loopcheck import check_rollout_args
from diffctrl.loopconfig import MAX_STEPS, LoopConfig  # noqa: F401  (declared with the [run] fields; re-exported)
from diffctrl.memory import RECORD_FIELDS, check_rollout_memory



class Component(NamedTuple):
    """A pair of pure functions ``init(params, ...) -> state``, ``step(params, state, inputs)``."""

    init: Callable[..., Any]
    step: Callable[..., Any]


# ----------------------------------------------------------------------------------------------
# Signals passed between components.  Shapes: n = number of joints.


class Reference(NamedTuple):
    """Desired trajectory at one instant: x_d, its first and second time derivative, each (n,)."""

    xd: jax.Array
    xd_dot: jax.Array
    xd_ddot: jax.Array


class ObserverInput(NamedTuple):
    y: jax.Array  # (n,) measured (possibly held) joint position
    tau: jax.Array  # (n,) model torque of the previous control step
    fresh: jax.Array  # () 1.0 when y is a new sample this step, else 0.0


class ObserverOutput(NamedTuple):
    q_hat: jax.Array  # (n,) position estimate x̂1
    qd_hat: jax.Array  # (n,) velocity estimate x̂2
    qdd_hat: jax.Array  # (n,) acceleration estimate x̂3
    d_hat: jax.Array  # (n,) lumped disturbance estimate, acceleration level (rad/s^2)
    f: jax.Array  # (n,) nominal-model acceleration M0^-1 (tau - C0 qd_hat - G0) used above


class ControllerInput(NamedTuple):
    t: jax.Array  # () the reference's time t_{k+lead}, rounded to the dtype (ref is already evaluated exactly)
    y: jax.Array  # (n,) latest measurement
    obs: ObserverOutput
    ref: Reference


class ActuatorOutput(NamedTuple):
    u: jax.Array  # (n,) command sent to the drive (after controller-side compensation)
    applied: jax.Array  # (n,) torque that reaches the joint
    model: jax.Array  # (n,) torque the controller believes is applied (fed to the observer)
    saturated: jax.Array  # (n,) 1.0 where the output limit is active
    excess: jax.Array  # (n,) how far the demanded torque exceeds the limit (>= 0), for penalties


class PlantInput(NamedTuple):
    tau: jax.Array  # (n,) applied joint torque, held over the step
    t: Any  # start time of the step: a timebase.Time in the loop (t + c works), or a float


class PlantOutput(NamedTuple):
    q: jax.Array  # (n,) position at the start of the step
    qd: jax.Array  # (n,) velocity at the start of the step
    qdd: jax.Array  # (n,) acceleration at the start of the step under the applied torque


# ----------------------------------------------------------------------------------------------
# The closed loop.


class LoopParams(NamedTuple):
    """Every number of one closed-loop scenario; a pytree, so it can be vmapped and differentiated."""

    plant: Any
    actuator: Any
    observer: Any
    controller: Any
    reference: Any
    constraint: jax.Array  # (n,) output constraint |q_i| < constraint_i (the barrier bound)
    noise_std: jax.Array  # () position measurement noise standard deviation (rad)


class Loop(NamedTuple):
    """The wired components and the run config; build with :func:`make_loop`."""

    config: LoopConfig
    plant: Component
    actuator: Component
    observer: Component
    controller: Component
    reference: Callable[[Any, jax.Array], Reference]


class Carry(NamedTuple):
    plant: Any
    actuator: Any
    observer: Any
    controller: Any
    y_held: jax.Array  # (n,) last sample (read only when sample_every > 1)
    tau_model: jax.Array  # (n,) model torque of the previous step (the observer's input)
    cmd_pending: jax.Array | None  # (n,) controller output of step k-1, applied at step k (delay = 1; else None)
    tau_prev: jax.Array  # (n,) previous command (metrics only)
    qdd_prev: jax.Array  # (n,) previous plant acceleration (metrics only)
    acc: metrics_lib.Accumulator


# Carry fields that only the metrics read: not states of the closed-loop dynamics (diffctrl.linear)
METRICS_ONLY = ("tau_prev", "qdd_prev", "acc")


class ExtraInput(NamedTuple):
    """Exogenous signals added inside one step (for linear analysis; None in a plain rollout)."""

    torque: jax.Array  # (n,) N·m added to the applied torque at the plant input
    xd: jax.Array  # (n,) rad added to x_d (its derivatives unchanged)


class StepRecord(NamedTuple):
    """One saved sample of a trajectory (trajectory mode)."""

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    qdd: jax.Array
    xd: jax.Array
    xd_dot: jax.Array
    q_hat: jax.Array
    qd_hat: jax.Array
    qdd_hat: jax.Array
    d_hat: jax.Array
    d_true: jax.Array
    tau_cmd: jax.Array
    tau_applied: jax.Array


class RolloutResult(NamedTuple):
    metrics: dict
    trajectory: StepRecord | None


def make_loop(config: LoopConfig, *, plant: Component, actuator: Component, observer: Component,
              controller: Component, reference: Callable[[Any, jax.Array], Reference]) -> Loop:
    """Wire components into a closed loop (reference -> observer -> controller -> actuator -> plant).

    ``config``: the static run settings (joints, control period ``dt`` in s, ``n_steps``, sampling,
    steady window, decimation, noise, unroll, remat).  ``plant``, ``actuator``, ``observer``,
    ``controller``: ``(init, step)`` pairs, the plant state with ``.q`` (rad) and ``.qd`` (rad/s);
    torques in N·m, angles in rad (the signal NamedTuples above).  ``reference(params, t) ->
    Reference``.  Pass the returned :class:`Loop` with a :class:`LoopParams` to :func:`rollout`.
    """
    return Loop(config, plant, actuator, observer, controller, reference)


def init_carry(loop: Loop, params: LoopParams) -> Carry:
    """The carry a rollout starts from (plant at q0, qd0; observer started at y0 = q0)."""
    n = loop.config.n_joints
    plant_state = loop.plant.init(params.plant)
    y0 = plant_state.q
    dtype = y0.dtype
    zeros = jnp.zeros((n,), dtype)
    return Carry(
        plant=plant_state,
        actuator=loop.actuator.init(params.actuator),
        observer=loop.observer.init(params.observer, y0),
        controller=loop.controller.init(params.controller),
        y_held=y0,
        tau_model=zeros,
        cmd_pending=zeros if loop.config.delay else None,
        tau_prev=zeros,
        qdd_prev=zeros,
        acc=metrics_lib.init(n, dtype),
    )


def step(loop: Loop, params: LoopParams, carry: Carry, k, *, key=None,
         extra: ExtraInput | None = None) -> tuple[Carry, StepRecord]:
    """One control step k from ``carry`` (the body of :func:`rollout`'s scan, steps 1-5 of the
    module docstring), with ``extra`` signals added (None: exactly the rollout's step)."""
    if key is None:
        key = jax.random.PRNGKey(0)
    return _step(loop, params, key, carry, k, extra)


def _step(loop: Loop, params: LoopParams, key, carry: Carry, k, extra=None) -> tuple[Carry, StepRecord]:
    cfg = loop.config
    dtype = carry.y_held.dtype
    time = timebase.at_step(k + cfg.k0, cfg.dt, dtype)  # exact t_k (integer step count)
    t = time.value

    # 1. measurement (zero-order-held every `sample_every` steps)
    q_true, qd_true = carry.plant.q, carry.plant.qd
    with jax.named_scope("measurement"):
        y = q_true
        if cfg.noise:
            y = y + params.noise_std * jax.random.normal(jax.random.fold_in(key, k), y.shape, dtype)
        if cfg.sample_every > 1:
            fresh = (k % cfg.sample_every == 0)
            y = jnp.where(fresh, y, carry.y_held)
            fresh = fresh.astype(dtype)
        else:
            fresh = jnp.ones((), dtype)

    # 2. observer, with the model torque of the previous step
    with jax.named_scope("observer"):
        obs_state, obs = loop.observer.step(params.observer, carry.observer,
                                            ObserverInput(y=y, tau=carry.tau_model, fresh=fresh))
    # 3. control: the estimate against x_d(t_{k + lead})
    with jax.named_scope("controller"):
        ref = loop.reference(params.reference, time)  # x_d(t_k): the metrics' error
        time_c = timebase.at_step(k + cfg.k0 + cfg.reference_lead, cfg.dt, dtype) if cfg.reference_lead else time
        ref_c = loop.reference(params.reference, time_c) if cfg.reference_lead else ref
        if extra is not None:
            ref, ref_c = (r._replace(xd=r.xd + extra.xd) for r in (ref, ref_c))
        ctrl_state, tau_cmd = loop.controller.step(params.controller, carry.controller,
                                                   ControllerInput(t=time_c.value, y=y, obs=obs, ref=ref_c))
    # 4. actuator chain, on the command that acts over [t_k, t_{k+1}]
    with jax.named_scope("actuator"):
        cmd = carry.cmd_pending if cfg.delay else tau_cmd
        act_state, act = loop.actuator.step(params.actuator, carry.actuator, cmd)
    # 5. plant over [t_k, t_k + dt]
    with jax.named_scope("plant"):
        tau_plant = act.applied if extra is None else act.applied + extra.torque
        plant_state, pout = loop.plant.step(params.plant, carry.plant, PlantInput(tau=tau_plant, t=time))

    # lumped disturbance actually felt at step k-1 (acceleration level), for the observer error
    d_true = carry.qdd_prev - obs.f
    e = q_true - ref.xd
    acc = metrics_lib.update(
        carry.acc, steady=k >= cfg.steady_step, e=e, q=q_true, constraint=params.constraint,
        qd_err=obs.qd_hat - qd_true, qdd_err=obs.qdd_hat - pout.qdd, d_err=obs.d_hat - d_true,
        tau_cmd=tau_cmd, tau_prev=carry.tau_prev, tau_applied=act.applied, saturated=act.saturated, excess=act.excess,
        first=(k == 0), k=k)
    new = Carry(plant=plant_state, actuator=act_state, observer=obs_state, controller=ctrl_state,
                y_held=y, tau_model=act.model, cmd_pending=tau_cmd if cfg.delay else None, tau_prev=tau_cmd, qdd_prev=pout.qdd, acc=acc)
    rec = StepRecord(t=t, q=q_true, qd=qd_true, qdd=pout.qdd, xd=ref.xd, xd_dot=ref.xd_dot,
                     q_hat=obs.q_hat, qd_hat=obs.qd_hat, qdd_hat=obs.qdd_hat, d_hat=obs.d_hat,
                     d_true=d_true, tau_cmd=tau_cmd, tau_applied=act.applied)
    return new, rec


def rollout(loop: Loop, params: LoopParams, key: jax.Array | None = None, *,
            trajectory: bool = False) -> RolloutResult:
    """Run one closed-loop rollout with ``lax.scan``; pure, so ``jit``/``vmap``/``grad`` apply.

    Parameters
    ----------
    loop : Loop
        From :func:`make_loop` or ``diffctrl.load_config(...).loop``.
    params : LoopParams
        Every number of the scenario (a pytree of float arrays: differentiate or vmap over it;
        :func:`diffctrl.param_builder` makes one from config fields).
    key : jax.Array, optional
        PRNG key for the measurement noise; required when ``loop.config.noise``.
    trajectory : bool
        Also record the trajectory (costs memory ∝ n_steps / save_every; remat is off then).

    Returns
    -------
    RolloutResult
        ``metrics``: a dict of arrays, per joint (n,) or scalar, units and the ``status`` codes
        (0 ok) in docs/metrics.md; ``trajectory``: a :class:`StepRecord` of arrays (n_steps /
        save_every, ...) with t in s, angles in rad, torques in N·m, or None.

    Raises
    ------
    ConfigError / ValueError: params that do not fit the loop / ``loop.config.noise`` without a ``key``.
    """
    check_rollout_args(loop, params, Loop, LoopParams, init_carry, _step)
    cfg = loop.config
    if trajectory:  # refuse a recording that cannot fit, at trace time: before compiling or allocating
        check_rollout_memory(cfg, jax.tree.leaves(params)[0].dtype)
    if key is None:
        if cfg.noise:
            raise ValueError("rollout: config.noise=True needs a PRNG key")
        key = jax.random.PRNGKey(0)
    carry = init_carry(loop, params)

    def body(c, k):
        return _step(loop, params, key, c, k)

    segmented = cfg.checkpoint and cfg.checkpoint_segment > 1 and not trajectory
    if cfg.checkpoint and not segmented:
        body = jax.checkpoint(body, prevent_cse=False)  # safe inside scan, and faster

    n_outer = cfg.n_steps // cfg.save_every
    ks = jnp.arange(cfg.n_steps, dtype=jnp.int32).reshape(n_outer, cfg.save_every)

    if trajectory:
        def outer(c, ks_inner):
            c, recs = jax.lax.scan(body, c, ks_inner, unroll=min(cfg.unroll, cfg.save_every))
            return c, jax.tree.map(lambda r: r[0], recs)

        carry, traj = jax.lax.scan(outer, carry, ks)
    else:
        def body_no_rec(c, k):
            c, _ = body(c, k)
            return c, None

        ks = ks.reshape(-1)
        if segmented:
            seg = cfg.checkpoint_segment
            n_seg = cfg.n_steps // seg

            @functools.partial(jax.checkpoint, prevent_cse=False)  # safe inside scan, and faster
            def segment(c, ks_seg):
                return jax.lax.scan(body_no_rec, c, ks_seg, unroll=cfg.unroll)[0], None

            carry, _ = jax.lax.scan(segment, carry, ks[:n_seg * seg].reshape(n_seg, seg))
            ks = ks[n_seg * seg:]  # the remainder, if seg does not divide n_steps
        carry, _ = jax.lax.scan(body_no_rec, carry, ks, unroll=cfg.unroll)
        traj = None
    m = metrics_lib.finalize(carry.acc, n_steps=cfg.n_steps, dt=cfg.dt, steady_start=cfg.steady_start,
                             constraint=params.constraint, track_fail_deg=cfg.track_fail_deg,
                             track_tol_deg=cfg.track_tol_deg)
    return RolloutResult(metrics=m, trajectory=traj)


assert len(StepRecord._fields) == RECORD_FIELDS, "update diffctrl.memory.RECORD_FIELDS"
