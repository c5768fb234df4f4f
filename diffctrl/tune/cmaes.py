"""CMA-ES (the ``cma`` package, optional extra ``cmaes``) as a :class:`~diffctrl.tune.base.Method`.

Each generation's ``popsize`` candidates (flat θ) are evaluated as ONE jitted vmapped batch of
popsize x batch training rollouts (forward only).  The state is plain data: every generation's
candidates and fitnesses.  The ``cma`` object itself is never saved: it is rebuilt on resume by
deterministic replay (the same seed, and a sampler drawing from its own NumPy generator, so the
replayed ``ask`` gives the recorded candidates bit for bit; a mismatch is refused).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from diffctrl.config import ConfigError
from diffctrl.errors import CheckpointError
from diffctrl.tune.base import Method, default_popsize, make_fitness
from diffctrl.tune.problem import Problem

# a candidate whose loss is not finite (cannot happen with the failure penalty, kept as a guard)
WORST = 1e30


def _cma():
    try:
        import cma
    except ImportError:
        raise ConfigError('tune.method = "cmaes" needs the cma package (a dependency of diffctrl): '
                          'pip install cma') from None
    return cma


class CMAES(Method):
    """CMA-ES on θ (``tune.cmaes``: ``popsize`` (0: 4 + 3 ln dim), ``sigma0``, ``seed``)."""

    name = "cmaes"

    @staticmethod
    def step_cost(problem: Problem) -> int:
        dim = ravel_pytree(problem.initial_theta())[0].size
        return (dict(problem.settings.cmaes)["popsize"] or default_popsize(dim)) * problem.settings.batch

    def __init__(self, problem: Problem, scales: dict, n_steps: int):
        super().__init__(problem, scales, n_steps)
        self.cma = _cma()
        self.opts = dict(problem.settings.cmaes)
        self.cost = self.step_cost(problem)
        self.popsize = self.cost // problem.settings.batch
        self.fitness, self.unravel = make_fitness(problem, self.scales)
        self.x0 = np.asarray(ravel_pytree(problem.initial_theta())[0], np.float64)
        self.dtype = problem.dtype
        self._es, self._gen = None, -1

    def _new_es(self):
        rng = np.random.default_rng(self.opts["seed"])
        # the sampler draws from its own generator (seed: nan = leave numpy's global state alone)
        opts = {"seed": np.nan, "popsize": self.popsize, "verbose": -9,
                "randn": lambda *shape: rng.standard_normal(shape), "maxiter": self.n_steps + 1,
                "tolfun": 0, "tolx": 0, "tolfunhist": 0, "tolstagnation": 10**9, "tolflatfitness": 10**9}
        return self.cma.CMAEvolutionStrategy(self.x0, self.opts["sigma0"], opts)

    def _sync(self, state: dict):
        """The ES after the state's generations: kept from the last step, or replayed."""
        G = state["X"].shape[0]
        if self._es is not None and self._gen == G:
            return self._es
        es = self._new_es()
        for g in range(G):
            X = np.asarray(es.ask())
            if not np.array_equal(X, state["X"][g]):
                raise CheckpointError(f"CMA-ES replay of generation {g + 1} does not give the recorded "
                                      f"candidates (another cma version?): use --fresh to start over")
            es.tell(list(X), state["f"][g].tolist())
        self._es, self._gen = es, G
        return es

    def init(self, theta0: dict) -> dict:
        dim = self.x0.size
        self._es, self._gen = None, -1
        return {"X": np.zeros((0, self.popsize, dim)), "f": np.zeros((0, self.popsize)),
                "n_ok": np.zeros((0, self.popsize), np.int64)}

    def step(self, state: dict):
        es = self._sync(state)
        X = np.asarray(es.ask())
        loss, n_ok = self.fitness(jnp.asarray(X, self.dtype))
        f = np.asarray(loss, np.float64)
        f = np.where(np.isfinite(f), f, WORST)
        es.tell(list(X), f.tolist())
        new = {"X": np.concatenate([state["X"], X[None]]), "f": np.concatenate([state["f"], f[None]]),
               "n_ok": np.concatenate([state["n_ok"], np.asarray(n_ok, np.int64)[None]])}
        self._es, self._gen = es, new["X"].shape[0]
        b = int(np.argmin(f))
        return new, dict(loss=float(f[b]), lr=float(es.sigma), grad_norm=float("nan"), n_ok=int(new["n_ok"][-1, b]),
                         eps=float(self.problem.settings.eps_end), skipped=0, backtracked=0)

    def _theta(self, x):
        return self.unravel(jnp.asarray(x, self.dtype))

    def _best(self, state):
        g, i = np.unravel_index(int(np.argmin(state["f"])), state["f"].shape)
        return state["X"][g, i]

    def candidates(self, state):
        """The distribution's mean and the best candidate so far (by training loss)."""
        es = self._sync(state)
        xs = np.stack([np.asarray(es.mean), self._best(state)]) if state["X"].shape[0] else self.x0[None]
        return self._theta_batch(xs)

    def _theta_batch(self, xs):
        return jax.vmap(self.unravel)(jnp.asarray(xs, self.dtype))

    def current(self, state):
        return self._theta(self._best(state) if state["X"].shape[0] else self.x0)

    def steps_done(self, state) -> int:
        return int(state["X"].shape[0])

    def to_arrays(self, state) -> dict:
        return {k: np.asarray(v) for k, v in state.items()}

    def from_arrays(self, arrays: dict) -> dict:
        X, f, n_ok = (np.asarray(arrays[k]) for k in ("X", "f", "n_ok"))
        if X.ndim != 3 or X.shape[1:] != (self.popsize, self.x0.size) or f.shape != X.shape[:2] or n_ok.shape != f.shape:
            raise ValueError(f"CMA-ES state of shape {X.shape}, expected (generations, {self.popsize}, {self.x0.size})")
        self._es, self._gen = None, -1
        return {"X": X.astype(np.float64), "f": f.astype(np.float64), "n_ok": n_ok.astype(np.int64)}
