"""Linear analysis of the closed loop: the Jacobian of the step map along a rollout.

The loop of :mod:`diffctrl.core` is a discrete map x_{k+1} = F_k(x_k, w_k), e_k = H_k(x_k, w_k):
x the float states of the carry, w exogenous signals added inside the step
(:class:`diffctrl.core.ExtraInput`: a torque at the plant input, an offset on x_d) and e the
tracking error q(t_k) − x_d(t_k).  Because the step is pure and differentiable (the implicit
observer makes it so in float32 too), its linearisation

    δx_{k+1} = A_k δx_k + B_k δw_k,   δe_k = C_k δx_k + D_k δw_k,
    A_k = ∂F_k/∂x,  B_k = ∂F_k/∂w,  C_k = ∂H_k/∂x,  D_k = ∂H_k/∂w,

is one ``jax.jacfwd`` of :func:`diffctrl.core.step` (forward mode over the state dimension d).

**The state vector** (:func:`layout`) is every float leaf of the carry in pytree order, each
raveled, minus what is not a state of the dynamics:

* carry fields only the metrics read (``core.METRICS_ONLY``: the previous command, the previous
  acceleration, the metrics accumulator) and ``y_held`` at single-rate sampling (overwritten by
  the new sample before it is read);
* clocks a component declares (a state type's ``CLOCKS``, e.g. the implicit observer's time
  since the last sample);
* leaves the step hands back unchanged (found by tracing the step: the output leaf *is* the
  input leaf), i.e. constants of the rollout such as the deadzone inverse's hump table, or the
  hysteresis state when hysteresis is off.  Each would add an exact multiplier 1.

For the paper's 2-DOF case (implicit observer) the order is plant.q, plant.qd,
actuator.u_prev, observer.levant.{z0, z1, z2, z0c, a}, observer.ndo.{oa, ob}, tau_model:
d = 22, names like ``"observer.levant.z0[1]"`` (:attr:`StateLayout.names`).

Spectra of these Jacobians (Floquet multipliers, equilibria, margins): :mod:`diffctrl.stability`.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import core

INPUTS = ("torque", "reference")  # ExtraInput.torque (N·m), ExtraInput.xd (rad); n each


@dataclasses.dataclass(frozen=True)
class StateLayout:
    """Which carry leaves form the state vector x, and the name of each entry."""

    treedef: object  # of the whole carry
    index: tuple[int, ...]  # positions of the state leaves among the carry's leaves
    shapes: tuple[tuple[int, ...], ...]
    names: tuple[str, ...]  # (d,)
    excluded: tuple[tuple[str, str], ...]  # (leaf path, reason) of the carry leaves left out

    @property
    def dim(self) -> int:
        return len(self.names)

    def pack(self, carry) -> jax.Array:
        """The state vector x (d,) of a carry."""
        leaves = jax.tree.leaves(carry)
        return jnp.concatenate([jnp.ravel(leaves[i]) for i in self.index])

    def unpack(self, x, carry):
        """``carry`` with its state leaves replaced by the entries of x (d,)."""
        leaves = list(jax.tree.leaves(carry))
        pos = 0
        for i, shape in zip(self.index, self.shapes):
            size = int(np.prod(shape, dtype=int))
            leaves[i] = x[pos:pos + size].reshape(shape).astype(leaves[i].dtype)
            pos += size
        return jax.tree.unflatten(self.treedef, leaves)


def _path_name(path) -> str:
    return jax.tree_util.keystr(path, simple=True, separator=".")


def _is_clock(carry, path) -> bool:
    node = carry
    for entry in path:
        name = getattr(entry, "name", None)
        if name is not None and name in getattr(type(node), "CLOCKS", ()):
            return True
        node = getattr(node, name) if name is not None else node[getattr(entry, "idx", getattr(entry, "key", 0))]
    return False


def layout(loop: core.Loop, params: core.LoopParams) -> StateLayout:
    """The state vector of ``loop`` (module docstring): its leaves, names and what is left out."""
    carry = core.init_carry(loop, params)
    paths, treedef = jax.tree_util.tree_flatten_with_path(carry)
    unchanged = []

    def probe(c):  # at trace time: which leaves does the step hand back as they came in?
        new, _ = core.step(loop, params, c, jnp.int32(0))
        unchanged.extend(a is b for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(c)))
        return new

    jax.eval_shape(probe, carry)
    index, shapes, names, excluded = [], [], [], []
    for i, (path, leaf) in enumerate(paths):
        name = _path_name(path)
        top = path[0].name
        if top in core.METRICS_ONLY:
            reason = "read by the metrics only"
        elif top == "y_held" and loop.config.sample_every == 1:
            reason = "overwritten by the sample before it is read (sample_every = 1)"
        elif not jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            reason = "not a float (a counter)"
        elif _is_clock(carry, path):
            reason = "a clock (the state type's CLOCKS)"
        elif unchanged[i]:
            reason = "constant: the step hands it back unchanged"
        else:
            reason = None
        if reason is not None:
            excluded.append((name, reason))
            continue
        shape = tuple(jnp.shape(leaf))
        index.append(i)
        shapes.append(shape)
        size = int(np.prod(shape, dtype=int))
        names.extend([name] if shape == () else [f"{name}[{j}]" for j in range(size)])
    return StateLayout(treedef=treedef, index=tuple(index), shapes=tuple(shapes), names=tuple(names),
                       excluded=tuple(excluded))


def check_inputs(inputs: Sequence[str]) -> tuple[str, ...]:
    """``inputs`` as a tuple of names of :data:`INPUTS`, each at most once (else a ValueError)."""
    inputs = tuple(inputs)
    bad = [i for i in inputs if i not in INPUTS]
    if bad or len(set(inputs)) != len(inputs):
        raise ValueError(f"linearize: inputs = {list(inputs)}; each of {list(INPUTS)} at most once")
    return inputs


def step_map(loop: core.Loop, params: core.LoopParams, lay: StateLayout, inputs: Sequence[str] = ("torque",),
             key=None):
    """``f(carry, k, x, w) -> (x_next (d,), e (n,))``: one step as a function of the state vector
    x and the input vector w (the ``inputs`` stacked, n each); ``carry`` supplies the leaves
    outside x (constants, clocks)."""
    inputs = check_inputs(inputs)
    n = loop.config.n_joints

    def f(carry, k, x, w):
        zero = jnp.zeros((n,), x.dtype)
        parts = {name: w[j * n:(j + 1) * n] for j, name in enumerate(inputs)}
        extra = core.ExtraInput(torque=parts.get("torque", zero), xd=parts.get("reference", zero))
        new, rec = core.step(loop, params, lay.unpack(x, carry), k, key=key, extra=extra)
        return lay.pack(new), rec.q - rec.xd

    return f


def run_to(loop: core.Loop, params: core.LoopParams, k_end: int, carry=None, k_start: int = 0, key=None):
    """The carry after the steps k_start .. k_end − 1 of the loop (from ``carry``, default the
    initial one); a plain ``lax.scan`` of :func:`diffctrl.core.step`."""
    carry = core.init_carry(loop, params) if carry is None else carry
    ks = jnp.arange(k_start, k_end, dtype=jnp.int32)
    return jax.lax.scan(lambda c, k: (core.step(loop, params, c, k, key=key)[0], None), carry, ks)[0]


@dataclasses.dataclass(frozen=True)
class Linearization:
    """A_k, B_k, C_k, D_k at the instants k (module docstring); arrays with a leading axis m."""

    k: np.ndarray  # (m,) step indices
    t: np.ndarray  # (m,) s
    x: np.ndarray  # (m, d) the state at each instant
    A: np.ndarray  # (m, d, d)
    B: np.ndarray  # (m, d, p), p = n x len(inputs)
    C: np.ndarray  # (m, n, d) of the tracking error e = q − x_d (rad)
    D: np.ndarray  # (m, n, p)
    names: tuple[str, ...]  # (d,) the state entries
    inputs: tuple[str, ...]  # (p,) e.g. "torque[0]"


def linearize(loop: core.Loop, params: core.LoopParams, steps: Sequence[int] | None = None, *,
              inputs: Sequence[str] = ("torque",), key=None) -> Linearization:
    """The Jacobians of the closed-loop step along a rollout from the initial carry.

    Parameters
    ----------
    loop, params : the loop and its params (``diffctrl.load_config(...)``'s ``.loop``, ``.params``).
    steps : step indices k (< n_steps) to linearise at; default every step of the run.
    inputs : which :data:`INPUTS` form w: "torque" (N·m added at the plant input), "reference"
        (rad added to x_d).  () gives B and D with p = 0 columns.
    key : PRNG key of the measurement noise (loops with ``noise``).

    Returns
    -------
    Linearization
        A (m, d, d), B (m, d, p), C (m, n, d), D (m, n, p) as NumPy arrays, with the state
        names of :func:`layout` and the input names.
    """
    inputs = check_inputs(inputs)
    n_steps = loop.config.n_steps
    ks = np.arange(n_steps) if steps is None else np.asarray(steps, dtype=np.int64).reshape(-1)
    if ks.size == 0 or ks.min() < 0 or ks.max() >= n_steps:
        raise ValueError(f"linearize: steps must lie in [0, n_steps = {n_steps}), got {ks.tolist()[:8]}")
    lay = layout(loop, params)
    out = _linearize_jit(loop, lay, inputs, int(ks.max()) + 1)(params, jnp.asarray(ks, jnp.int32), key)
    n = loop.config.n_joints
    t = ks * loop.config.dt + loop.config.k0 * loop.config.dt
    names_w = tuple(f"{name}[{j}]" for name in inputs for j in range(n))
    return Linearization(k=ks, t=t, x=np.asarray(out[0]), A=np.asarray(out[1]), B=np.asarray(out[2]),
                         C=np.asarray(out[3]), D=np.asarray(out[4]), names=lay.names, inputs=names_w)


@functools.lru_cache(maxsize=16)
def _linearize_jit(loop, lay, inputs, k_end):
    def run(params, ks, key):
        f = step_map(loop, params, lay, inputs, key)
        carry0 = core.init_carry(loop, params)

        def body(c, k):  # record the carry (without the metrics) before each step
            new, _ = core.step(loop, params, c, k, key=key)
            return new, c._replace(acc=None)

        _, carries = jax.lax.scan(body, carry0, jnp.arange(k_end, dtype=jnp.int32))

        def at(k):
            c = jax.tree.map(lambda a: a[k], carries)._replace(acc=carry0.acc)
            x = lay.pack(c)
            w = jnp.zeros((len(inputs) * loop.config.n_joints,), x.dtype)
            (A, B), (C, D) = jax.jacfwd(lambda x_, w_: f(c, k, x_, w_), argnums=(0, 1))(x, w)
            return x, A, B, C, D

        return jax.vmap(at)(ks)

    return jax.jit(run)
