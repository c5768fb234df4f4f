"""The tuners behind one small interface, all on the same objective (the training-batch loss of
:mod:`diffctrl.tune.loss` on the exact loop), the same θ (:mod:`diffctrl.tune.params`) and the
same accounting (training rollouts; :attr:`Method.cost` per step).

A method is built for a problem, its loss normalisation and its number of steps, and has

* ``init(theta0) -> state`` and ``step(state) -> (state, info)``: ``info`` holds the step's
  training loss (the best of the step's candidates), ``lr``, ``grad_norm``, ``n_ok``, ``eps``,
  ``skipped`` and ``backtracked`` (NaN / 0 where they do not apply);
* ``candidates(state)``: the points the driver validates (a θ pytree with a leading axis),
  ``current(state)``: the method's own choice, by training loss;
* ``to_arrays(state)`` / ``from_arrays(arrays)``: the state as plain NumPy arrays (checkpoints,
  no pickle), and ``steps_done(state)``.

Methods: :class:`Gradient` (optax, :func:`~diffctrl.tune.optim.train_step`), :class:`Population`
(P such descents from perturbed starts, one jitted vmapped step for all) and
:class:`~diffctrl.tune.cmaes.CMAES` (the ``cma`` package, each generation one batch).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl.config import ConfigError
from diffctrl.tune.base import Method, default_popsize, make_fitness, scales_key, stack, take  # noqa: F401 (re-exported)
from diffctrl.tune.cmaes import CMAES
from diffctrl.tune.lm import LM, CMAESLM
from diffctrl.tune.optim import TuneState, init_state, make_optimizer, train_step
from diffctrl.tune.problem import Problem, memo_jit


def _descent(problem: Problem, n_steps: int):
    """(problem whose schedules span n_steps, its optax chain): what every gradient method runs."""
    p_eff = problem._replace(settings=dataclasses.replace(problem.settings, steps=n_steps))
    return p_eff, make_optimizer(p_eff.settings)


class Gradient(Method):
    """Gradient descent (the optax chain of :func:`~diffctrl.tune.optim.make_optimizer`, with
    backtracking at stability boundaries) on the training batch: ``batch`` rollouts per step,
    each with its gradient; the learning-rate and smoothing schedules span the run's steps."""

    name = "gradient"

    @staticmethod
    def step_cost(problem: Problem) -> int:
        return problem.settings.batch

    def __init__(self, problem: Problem, scales: dict, n_steps: int):
        super().__init__(problem, scales, n_steps)
        self.cost = self.step_cost(problem)
        self.p_eff, self.opt = _descent(problem, n_steps)  # the schedules (lr, eps) span the budget's steps
        self._step = memo_jit(problem, ("gradient", n_steps, scales_key(self.scales)),
                              lambda: jax.jit(functools.partial(train_step, self.p_eff, self.opt, self.scales)))

    def init(self, theta0: dict):
        self._template = init_state(self.opt, theta0)
        return self._template

    def step(self, state: TuneState):
        new, info = self._step(state)
        info = jax.device_get(info)
        return new, dict(loss=float(info.loss), lr=float(info.lr), grad_norm=float(info.grad_norm),
                         n_ok=int(info.n_ok), eps=float(info.eps), skipped=int(new.skipped),
                         backtracked=int(new.backtracked))

    def candidates(self, state):
        return jax.tree.map(lambda x: x[None], state.theta)

    def current(self, state):
        return state.theta

    def steps_done(self, state) -> int:
        return int(state.step)


class Population(Method):
    """P gradient descents side by side (``tune.population``: ``size``, ``spread``, ``seed``):
    member 0 starts at the config's values, the others at θ0 + spread·N(0, 1); one jitted,
    vmapped step moves all (P x batch rollouts); the driver validates every member."""

    name = "population"

    @staticmethod
    def step_cost(problem: Problem) -> int:
        return dict(problem.settings.population)["size"] * problem.settings.batch

    @staticmethod
    def n_candidates(problem: Problem) -> int:
        return dict(problem.settings.population)["size"]  # every member

    def __init__(self, problem: Problem, scales: dict, n_steps: int):
        super().__init__(problem, scales, n_steps)
        self.opts = dict(problem.settings.population)
        self.size = self.opts["size"]
        self.cost = self.step_cost(problem)
        self.p_eff, self.opt = _descent(problem, n_steps)
        self._step = memo_jit(problem, ("population", n_steps, scales_key(self.scales)),
                              lambda: jax.jit(jax.vmap(functools.partial(train_step, self.p_eff, self.opt, self.scales))))

    def init(self, theta0: dict):
        rng = np.random.default_rng(self.opts["seed"])
        starts = []
        for i in range(self.size):
            d = 0.0 if i == 0 else self.opts["spread"]
            starts.append({p: jnp.asarray(np.asarray(v, np.float64) + d * rng.standard_normal(np.shape(v)), v.dtype)
                           for p, v in theta0.items()})
        th = stack(starts)
        st = jax.vmap(lambda t: init_state(self.opt, t))(th)
        self._template = {"tune": st, "loss": jnp.full((self.size,), jnp.inf, self.problem.dtype)}
        return self._template

    def step(self, state):
        new, info = self._step(state["tune"])
        info = jax.device_get(info)
        loss = np.where(np.isfinite(info.loss), info.loss, np.inf)
        b = int(np.argmin(loss))
        return {"tune": new, "loss": jnp.asarray(info.loss)}, dict(
            loss=float(info.loss[b]), lr=float(info.lr[b]), grad_norm=float(info.grad_norm[b]),
            n_ok=int(info.n_ok[b]), eps=float(info.eps[b]), skipped=int(np.sum(new.skipped)),
            backtracked=int(np.sum(new.backtracked)))

    def candidates(self, state):
        return state["tune"].theta

    def current(self, state):
        loss = np.asarray(state["loss"], np.float64)
        loss = np.where(np.isfinite(loss), loss, np.inf)
        return take(state["tune"].theta, int(np.argmin(loss)))

    def steps_done(self, state) -> int:
        return int(np.asarray(state["tune"].step)[0])


def method_class(name: str) -> type:
    """The class of ``tune.method = name``."""
    return {"gradient": Gradient, "population": Population, "cmaes": CMAES, "lm": LM, "cmaes_lm": CMAESLM}[name]


def make_method(problem: Problem, scales: dict) -> Method:
    """The method of ``tune.method``, with the steps that ``tune.budget`` allows (a method takes
    a step only while its cost still fits: each uses budget - (budget mod cost) rollouts)."""
    s = problem.settings
    cls = method_class(s.method)
    cost = cls.step_cost(problem)
    budget = s.total_budget()
    n_steps = budget // cost
    if n_steps < 1:
        raise ConfigError(f"tune.budget = {budget} is below one step of tune.method = {s.method!r} "
                          f"({cost} training rollouts)")
    return cls(problem, scales, n_steps)
