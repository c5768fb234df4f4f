"""What every tuning method shares: the :class:`Method` base (problem, loss scales, step count,
plain-array state helpers), the batched fitness of flat θ, and small pytree helpers.  The
interface itself is described in :mod:`diffctrl.tune.methods`."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from diffctrl.tune.loss import limit_refs, metrics_program, set_loss_program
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

    @staticmethod
    def fitness_width(problem: Problem) -> int:
        """Candidates per forward training batch (CMA-ES: its population; LM: its trials; 1 for a
        method without one): the loss scales' pass runs at this width, compiling nothing new."""
        return 1

    @staticmethod
    def n_candidates(problem: Problem) -> int:
        """The most candidates the method hands the driver to validate at once."""
        return 1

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
    """(X (C, dim) flat θ) -> (training loss (C,), ok rollouts (C,)): C x batch rollouts as one
    vmapped batch of :func:`~diffctrl.tune.loss.metrics_program`, forward only, at the final
    smoothing (unused by the exact loop); traceable (it may run inside a jitted search)."""
    _, unravel = ravel_pytree(problem.initial_theta())
    eps = jnp.asarray(problem.settings.eps_end, problem.dtype)
    vals, keys = problem.sets["train"]
    refs = limit_refs(problem, scales, "train")
    program, set_loss = metrics_program(problem), set_loss_program(problem)

    def fitness(X):
        loss, ok = set_loss(program(X, eps, vals, keys), scales, refs)
        return loss, jnp.sum(ok, axis=1)

    return fitness, unravel


def scales_key(scales: dict) -> tuple:
    """The loss scales as a hashable key (a program that closes over them is kept per value)."""
    return tuple((k, np.asarray(v).tobytes()) for k, v in sorted(scales.items()))


def default_popsize(dim: int) -> int:
    """CMA-ES's default population, 4 + floor(3 ln dim)."""
    return 4 + int(math.floor(3 * math.log(dim)))
