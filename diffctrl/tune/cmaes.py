"""CMA-ES as a :class:`~diffctrl.tune.base.Method`, from one of two libraries
(``tune.cmaes.library``): the ``cma`` package (ask / tell on the host, float64) or evosax's
``CMA_ES`` (ask and tell jitted, in the problem's dtype).

Each generation's ``popsize`` candidates (flat θ) are evaluated as ONE jitted vmapped batch of
popsize x batch training rollouts (forward only).  The state is plain data: every generation's
candidates and fitnesses.  The search's own state is never saved: it is rebuilt on resume by
deterministic replay (cma: the same seed and a sampler drawing from its own NumPy generator;
evosax: generation g's keys folded from the seed, and the same jitted ask / tell), so the
replayed ``ask`` gives the recorded candidates bit for bit; a mismatch is refused.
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
        raise ConfigError('tune.cmaes.library = "cma" needs the cma package (a dependency of diffctrl): '
                          'pip install cma') from None
    return cma


def _evosax_cma_es():
    try:
        from evosax.algorithms import CMA_ES
    except ImportError:
        raise ConfigError('tune.cmaes.library = "evosax" needs evosax (optional, not installed with diffctrl): '
                          'pip install evosax') from None
    return CMA_ES


class _CmaSearch:
    """The ``cma`` package's CMAEvolutionStrategy behind ask / tell / mean / sigma."""

    def __init__(self, x0, sigma0, popsize, seed, n_steps):
        cma = _cma()
        rng = np.random.default_rng(seed)
        # the sampler draws from its own generator (seed: nan = leave numpy's global state alone)
        opts = {"seed": np.nan, "popsize": popsize, "verbose": -9,
                "randn": lambda *shape: rng.standard_normal(shape), "maxiter": n_steps + 1,
                "tolfun": 0, "tolx": 0, "tolfunhist": 0, "tolstagnation": 10**9, "tolflatfitness": 10**9}
        self.es = cma.CMAEvolutionStrategy(x0, sigma0, opts)

    def ask(self) -> np.ndarray:
        return np.asarray(self.es.ask())

    def tell(self, X: np.ndarray, f: np.ndarray):
        self.es.tell(list(X), f.tolist())

    @property
    def mean(self):
        return np.asarray(self.es.mean)

    @property
    def sigma(self) -> float:
        return float(self.es.sigma)


class _EvosaxSearch:
    """evosax's CMA_ES (jitted ask and tell, its state a pytree) behind the same interface;
    generation g draws with the keys of ``fold_in(key(seed), g)``."""

    _jitted = {}  # (popsize, dim, dtype) -> (es, ask, tell): one compile per shape in a process

    def __init__(self, x0, sigma0, popsize, seed, dtype):
        x0 = jnp.asarray(x0, dtype)
        sig = (popsize, x0.size, jnp.dtype(dtype).name)
        if sig not in self._jitted:
            es = _evosax_cma_es()(population_size=popsize, solution=x0)
            self._jitted[sig] = (es, jax.jit(es.ask), jax.jit(es.tell))
        self._es, self._ask, self._tell = self._jitted[sig]
        self.params = self._es.default_params.replace(std_init=jnp.asarray(sigma0, dtype))
        self.key = jax.random.key(seed)
        self.state = self._es.init(self.key, x0, self.params)
        self.gen, self.dtype = 0, dtype

    def _keys(self):
        return jax.random.split(jax.random.fold_in(self.key, self.gen))

    def ask(self) -> np.ndarray:
        X, self.state = self._ask(self._keys()[0], self.state, self.params)
        return np.asarray(X, np.float64)

    def tell(self, X: np.ndarray, f: np.ndarray):
        self.state, _ = self._tell(self._keys()[1], jnp.asarray(X, self.dtype), jnp.asarray(f, self.dtype),
                                   self.state, self.params)
        self.gen += 1

    @property
    def mean(self):
        return np.asarray(self.state.mean, np.float64)

    @property
    def sigma(self) -> float:
        return float(self.state.std)


class CMAES(Method):
    """CMA-ES on θ (``tune.cmaes``: ``library``, ``popsize`` (0: 4 + 3 ln dim), ``sigma0``, ``seed``)."""

    name = "cmaes"

    @staticmethod
    def step_cost(problem: Problem) -> int:
        return CMAES.fitness_width(problem) * problem.settings.batch

    @staticmethod
    def fitness_width(problem: Problem) -> int:
        dim = ravel_pytree(problem.initial_theta())[0].size
        return dict(problem.settings.cmaes)["popsize"] or default_popsize(dim)

    @staticmethod
    def n_candidates(problem: Problem) -> int:
        return 2  # the mean and the best so far

    def __init__(self, problem: Problem, scales: dict, n_steps: int):
        super().__init__(problem, scales, n_steps)
        self.opts = dict(problem.settings.cmaes)
        (_evosax_cma_es if self.opts["library"] == "evosax" else _cma)()  # a missing library: one line now
        self.cost = self.step_cost(problem)
        self.popsize = self.cost // problem.settings.batch
        self.fitness, self.unravel = make_fitness(problem, self.scales)
        self.x0 = np.asarray(ravel_pytree(problem.initial_theta())[0], np.float64)
        self.dtype = problem.dtype
        self._es, self._gen = None, -1

    def _new_es(self):
        o = self.opts
        if o["library"] == "evosax":
            return _EvosaxSearch(self.x0, o["sigma0"], self.popsize, o["seed"], self.dtype)
        return _CmaSearch(self.x0, o["sigma0"], self.popsize, o["seed"], self.n_steps)

    def _sync(self, state: dict):
        """The ES after the state's generations: kept from the last step, or replayed."""
        G = state["X"].shape[0]
        if self._es is not None and self._gen == G:
            return self._es
        es = self._new_es()
        for g in range(G):
            X = es.ask()
            if not np.array_equal(X, state["X"][g]):
                raise CheckpointError(f"CMA-ES replay of generation {g + 1} does not give the recorded "
                                      f"candidates (another {self.opts['library']} version?): use --fresh to start over")
            es.tell(X, state["f"][g])
        self._es, self._gen = es, G
        return es

    def init(self, theta0: dict) -> dict:
        dim = self.x0.size
        self._es, self._gen = None, -1
        return {"X": np.zeros((0, self.popsize, dim)), "f": np.zeros((0, self.popsize)),
                "n_ok": np.zeros((0, self.popsize), np.int64)}

    def step(self, state: dict):
        es = self._sync(state)
        X = es.ask()
        loss, n_ok = self.fitness(jnp.asarray(X, self.dtype))
        f = np.asarray(loss, np.float64)
        f = np.where(np.isfinite(f), f, WORST)
        es.tell(X, f)
        new = {"X": np.concatenate([state["X"], X[None]]), "f": np.concatenate([state["f"], f[None]]),
               "n_ok": np.concatenate([state["n_ok"], np.asarray(n_ok, np.int64)[None]])}
        self._es, self._gen = es, new["X"].shape[0]
        b = int(np.argmin(f))
        return new, dict(loss=float(f[b]), lr=es.sigma, grad_norm=float("nan"), n_ok=int(new["n_ok"][-1, b]),
                         eps=float(self.problem.settings.eps_end), skipped=0, backtracked=0)

    def _theta(self, x):
        return self.unravel(jnp.asarray(x, self.dtype))

    def _best(self, state):
        g, i = np.unravel_index(int(np.argmin(state["f"])), state["f"].shape)
        return state["X"][g, i]

    def candidates(self, state):
        """The distribution's mean and the best candidate so far (by training loss)."""
        es = self._sync(state)
        xs = np.stack([es.mean, self._best(state)]) if state["X"].shape[0] else self.x0[None]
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
