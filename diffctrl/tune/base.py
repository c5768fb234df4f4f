"""What every tuning method shares: the :class:`Method` base (problem, loss scales, step count,
plain-array state helpers), the batched fitness of flat θ, and small pytree helpers.  The
interface itself is described in :mod:`diffctrl.tune.methods`."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl.tune.loss import batch_loss
from diffctrl.tune.problem import Problem


def stack(thetas: list[dict]) -> dict:
    return jax.tree.map(lambda *x: jnp.stack(x), *thetas)


def take(theta: dict, i: int) -> dict:
    return jax.tree.map(lambda x: x[i], theta)


class Method:
    """Base: the problem, the loss scales (as arrays) and the step count; see the module doc."""

    name = ""
    cost = 0  # training rollouts per step
    _template = None  # a state pytree of the right structure (set by init), for from_arrays

    def __init__(self, problem: Problem, scales: dict, n_steps: int):
        self.problem, self.n_steps = problem, n_steps
        self.scales = {k: jnp.asarray(v, problem.dtype) for k, v in scales.items()}

    def rollouts_done(self, state) -> int:
        """Training rollouts spent so far (a method whose steps differ in cost overrides it)."""
        return self.steps_done(state) * self.cost

    def next_cost(self, state) -> int:
        """Training rollouts the next step will spend."""
        return self.cost

    def finished(self, state) -> bool:
        """True when further steps cannot improve (the driver then stops before the budget)."""
        return False

    def report(self, state) -> dict:
        """Method-specific counts for the result (e.g. the LM's Jacobians and tangent cost)."""
        return {}

    def to_arrays(self, state) -> dict:
        """The state as plain arrays (its pytree leaves, numbered)."""
        return {str(i): np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}

    def from_arrays(self, arrays: dict):
        """The inverse of :meth:`to_arrays` (after :meth:`init`), shapes checked."""
        leaves, treedef = jax.tree.flatten(self._template)
        if len(arrays) != len(leaves):
            raise ValueError(f"{len(arrays)} state entries, expected {len(leaves)}")
        out = []
        for i, x in enumerate(leaves):
            a = np.asarray(arrays[str(i)])
            if a.shape != np.shape(x):
                raise ValueError(f"a state entry has shape {a.shape}, expected {np.shape(x)}")
            out.append(jnp.asarray(a, x.dtype))
        return jax.tree.unflatten(treedef, out)


def make_fitness(problem: Problem, scales: dict):
    """Jitted (X (C, dim) flat θ) -> (training loss (C,), ok rollouts (C,)): C x batch rollouts
    as one vmapped batch, forward only, at the final smoothing (unused by the exact loop)."""
    from jax.flatten_util import ravel_pytree

    _, unravel = ravel_pytree(problem.initial_theta())
    eps = problem.settings.eps_end

    def one(x):
        loss, (ok, _) = batch_loss(problem, unravel(x), eps, scales, "train")
        return loss, jnp.sum(ok)

    return jax.jit(jax.vmap(one)), unravel


def default_popsize(dim: int) -> int:
    """CMA-ES's default population, 4 + floor(3 ln dim)."""
    return 4 + int(math.floor(3 * math.log(dim)))
