"""Trust-region Levenberg-Marquardt on the residual vector (``tune.method = "lm"``), and the
hybrid ``cmaes_lm`` (CMA-ES for a share of the budget, then LM from its best point).

The objective is the tuner's own (:mod:`diffctrl.tune.loss`, ``aggregate = "mean"``) plus a
prior that keeps directions the loss does not see near the start:

    L(θ) = mean over ok rollouts of ℓ_i(θ) + fail_penalty · (failed fraction) + ½ λ |θ − θ0|²,

written as a sum of squares around the current point θk.  The tracking terms are squared
errors of the steady window: mse_i ≈ |e_i|²/N with e_i the errors q − x_d every ``stride``
control steps, and rmse_i = sqrt(mse_i) is majorised at θk by mse_i / (2 a_i) + a_i / 2
(a_i = rmse_i(θk); the iteratively reweighted least squares of a sum of norms), so each rollout
gives the residuals c_i e_i with c_i² = (w_rmse / (s_rmse a_i) + 2 w_mse / s_mse) / (N B)
(``tune.normalize = "joint"``: the same per joint j, with rmse_ij, a_ij and the joint's scales,
the loss term being the joints' mean of rmse_ij / s_j);
every other loss term t_i (effort, chatter, a tune.limits hinge, ...) is one residual
sqrt(2 t_i / B).  The Jacobian of the residuals is DiffTune's sensitivity propagation: forward
mode (``jax.jacfwd``) through the scan, one tangent per entry of θ, for the whole training
batch in one vmapped, jitted call; only J'J and J'r (dim x dim, dim) leave the device.

One step of the method (host side, float64; dim is small):

1. at a new point, the Jacobian batch (``batch`` rollouts, each carrying dim tangents: the
   *tangent cost* reported in :meth:`LM.report`);
2. ``trials`` damped Gauss-Newton steps δ_j = −(J'J + μ_j D + λ I)⁻¹ (J'r + λ(θ − θ0)) with
   μ_j = μ · growth^j and D = diag(J'J) (Marquardt's scaling), each entry capped at a radius
   (``max_step`` at the start, doubled after an accepted capped step whose gain ratio exceeds
   0.75, halved when no trial is accepted, within [max_step / 4, 4 max_step]), restricted to the complement of the remembered cliff directions; all trials are
   evaluated as ONE forward batch (trials x batch rollouts, the tuner's batch loss);
3. the trial with the lowest L is accepted if it lowers L and keeps every ok rollout ok; μ then
   follows Nielsen's rule from the gain ratio ρ = actual / predicted reduction.  A trial that
   loses an ok rollout or raises L above ``LOSS_JUMP`` x L has crossed the start-up cliff (the
   loop stays finite but stops tracking): the direction of the least-damped such trial is
   remembered (the last ``memory`` of them) and later steps are taken orthogonal to them.  When
   no trial is accepted, μ grows by growth^trials and the next step reuses the Jacobian
   (costing only its trials).

Budget: a step costs ``batch`` rollouts for the Jacobian (when one is needed) plus
``trials x batch`` for its trials; the driver stops before a step would overrun
``tune.budget``.  The state is plain arrays (checkpoints, exact ``--resume``).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from diffctrl.config import ConfigError
from diffctrl.tune.base import Method, make_fitness, scales_key
from diffctrl.tune.loss import TRACKING, combine, limit_refs, rollout_residuals
from diffctrl.tune.problem import Problem, memo_jit
from diffctrl.tune.settings import LOSS_JUMP

MU_MAX = 1e10  # damping beyond which no step can make progress: the method has converged
RADIUS_GROWTH_MAX = 4.0  # the step radius moves within [max_step / 4, 4 max_step]: doubled after a good capped step, halved after a rejection
DIAG_FLOOR = 1e-9  # D = diag(J'J) + DIAG_FLOOR * max diag(J'J): a direction the data does not see still gets damped


def stride_loop(problem: Problem, stride: int):
    """The problem's forward tuning loop recording every ``stride`` steps (the residuals' sampling),
    without remat; a ConfigError when ``stride`` does not divide its steps or it has no steady window."""
    loop = problem.loop_forward
    cfg = loop.config
    if cfg.n_steps % stride:
        raise ConfigError(f"tune.lm.stride = {stride} must divide the tuning rollouts' {cfg.n_steps} control steps")
    if cfg.steady_step >= cfg.n_steps:
        raise ConfigError("tune.method = \"lm\" needs a steady window in the tuning rollouts (tune.run.steady_start "
                          "below tune.run.horizon)")
    return loop._replace(config=dataclasses.replace(cfg, save_every=stride, checkpoint=False))


def make_normal_equations(problem: Problem, scales: dict, stride: int):
    """Jitted x (flat θ) -> (J'J (d, d), J'r (d,), batch loss, n_ok) of the least-squares form
    above (the prior excluded), one forward-mode Jacobian per training rollout."""
    _, unravel = ravel_pytree(problem.initial_theta())
    loop = stride_loop(problem, stride)
    eps = problem.settings.eps_end
    vals, keys = problem.sets["train"]
    refs = limit_refs(problem, scales, "train")
    w = dict(problem.weights)
    w_r, w_m = w.get("rmse_steady", 0.0), w.get("mse_steady", 0.0)
    s_r, s_m = (scales[k] if k in scales else 1.0 for k in TRACKING)

    def pieces(x, v, k, r):
        def f(x):
            res, aux = rollout_residuals(problem, loop, unravel(x), eps, v, k, scales, r)
            return res, (res, aux)

        (J_e, J_t), ((e, t), aux) = jax.jacfwd(f, has_aux=True)(x)
        return J_e, J_t, e, t, aux

    def normal(x):
        J_e, J_t, e, t, (loss, ok, a) = jax.vmap(pieces, in_axes=(None, 0, 0, 0))(x, vals, keys, refs)
        fin = lambda z: jnp.all(jnp.isfinite(z.reshape(z.shape[0], -1)), axis=1)
        ok = ok & fin(J_e) & fin(J_t) & fin(e)
        n_ok = jnp.sum(ok)
        B = jnp.maximum(n_ok, 1).astype(e.dtype)
        N = e.shape[1]
        J_e = jnp.where(ok[:, None, None], J_e, 0.0)
        e = jnp.where(ok[:, None], e, 0.0)
        if a.ndim == 1:  # pooled over the joints (tune.normalize = "batch"): one weight per rollout
            a = jnp.where(ok & (a > 0), a, 1.0)
            c2 = jnp.where(ok, (w_r / (s_r * a) + 2.0 * w_m / s_m) / (N * B), 0.0)  # (B,)
            H = jnp.einsum("b,bnd,bne->de", c2, J_e, J_e)
            g = jnp.einsum("b,bnd,bn->d", c2, J_e, e)
        else:  # per joint ("joint"): a, s_r, s_m (joints,); e is time-major, entry t * joints + j
            a = jnp.where(ok[:, None] & (a > 0), a, 1.0)
            c2 = jnp.where(ok[:, None], (w_r / (s_r * a) + 2.0 * w_m / s_m) / (N * B), 0.0)  # (B, joints)
            c2 = jnp.tile(c2, (1, N // a.shape[1]))  # (B, N)
            H = jnp.einsum("bn,bnd,bne->de", c2, J_e, J_e)
            g = jnp.einsum("bn,bnd,bn->d", c2, J_e, e)
        if J_t.shape[1]:  # one residual sqrt(2 t / B) per other term: J'J = ∇t∇t' / (2 B t), J'r = ∇t / B
            okt = ok[:, None]
            tpos = jnp.where(okt & (t > 0), t, 1.0)
            J_t = jnp.where(okt[..., None] & (t > 0)[..., None], J_t, 0.0)
            H = H + jnp.einsum("bm,bmd,bme->de", 1.0 / (2.0 * B * tpos), J_t, J_t)
            g = g + jnp.einsum("bmd->d", J_t) / B
        return H, g, combine(problem, loss, ok), n_ok

    return jax.jit(normal)


class LM(Method):
    """Levenberg-Marquardt on θ (``tune.lm``: trials, mu0, growth, prior, max_step, stride, memory)."""

    name = "lm"

    @staticmethod
    def step_cost(problem: Problem) -> int:
        """The smallest step (trials only, Jacobian reused): what ``tune.budget`` is checked against."""
        return LM.fitness_width(problem) * problem.settings.batch

    @staticmethod
    def fitness_width(problem: Problem) -> int:
        return dict(problem.settings.lm)["trials"]

    def __init__(self, problem: Problem, scales: dict, n_steps: int):
        super().__init__(problem, scales, n_steps)
        o = dict(problem.settings.lm)
        self.opts = o
        self.batch = problem.settings.batch
        self.cost = self.step_cost(problem)
        self.normal = memo_jit(problem, ("lm", o["stride"], scales_key(self.scales)),
                               lambda: make_normal_equations(problem, self.scales, o["stride"]))
        self.fitness, self.unravel = make_fitness(problem, self.scales)
        self.x0 = np.asarray(ravel_pytree(problem.initial_theta())[0], np.float64)
        self.dim = self.x0.size
        self.dtype = problem.dtype

    # -- state: plain arrays ------------------------------------------------------------------
    def init(self, theta0: dict, x_start=None) -> dict:
        d, m = self.dim, self.opts["memory"]
        x = self.x0 if x_start is None else np.asarray(x_start, np.float64)
        x = np.asarray(jnp.asarray(x, self.dtype), np.float64)  # a point the loop can represent exactly
        self._template = {
            "x": x, "loss": np.asarray(np.inf), "L": np.asarray(np.inf), "n_ok": np.asarray(-1, np.int64),
            "H": np.zeros((d, d)), "g": np.zeros(d), "have_J": np.asarray(False),
            "mu": np.asarray(float(self.opts["mu0"])), "radius": np.asarray(float(self.opts["max_step"])),
            "dirs": np.zeros((m, d)), "n_dirs": np.asarray(0, np.int64),
            "steps": np.asarray(0, np.int64), "rollouts": np.asarray(0, np.int64),
            "jacobians": np.asarray(0, np.int64), "accepted": np.asarray(0, np.int64),
            "rejected": np.asarray(0, np.int64), "cliffs": np.asarray(0, np.int64),
        }
        return dict(self._template)

    def to_arrays(self, state) -> dict:
        return {k: np.asarray(v) for k, v in state.items()}

    def from_arrays(self, arrays: dict) -> dict:
        out = {}
        for k, v in self._template.items():
            if k not in arrays:
                raise ValueError(f"LM state has no entry {k!r}")
            a = np.asarray(arrays[k])
            if a.shape != np.shape(v):
                raise ValueError(f"LM state entry {k!r} has shape {a.shape}, expected {np.shape(v)}")
            out[k] = a.astype(np.asarray(v).dtype)
        return out

    def steps_done(self, state) -> int:
        return int(state["steps"])

    def rollouts_done(self, state) -> int:
        return int(state["rollouts"])

    def next_cost(self, state) -> int:
        return self.cost + (0 if bool(state["have_J"]) else self.batch)

    def finished(self, state) -> bool:
        return float(state["mu"]) > MU_MAX

    def report(self, state) -> dict:
        return {"jacobians": int(state["jacobians"]), "tangents_per_rollout": self.dim,
                "jacobian_rollouts": int(state["jacobians"]) * self.batch,
                "trial_rollouts": int(state["steps"]) * self.cost, "accepted": int(state["accepted"]),
                "rejected": int(state["rejected"]), "cliff_crossings": int(state["cliffs"]),
                "damping": float(state["mu"])}

    def candidates(self, state):
        return jax.tree.map(lambda x: x[None], self.current(state))

    def current(self, state):
        return self.unravel(jnp.asarray(state["x"], self.dtype))

    # -- one step ---------------------------------------------------------------------------
    def _prior(self, x):
        return 0.5 * self.opts["prior"] * float(np.sum((x - self.x0) ** 2))

    def _basis(self, state) -> np.ndarray:
        """An orthonormal basis (d, k) of the complement of the remembered cliff directions."""
        n = int(state["n_dirs"])
        if n == 0:
            return np.eye(self.dim)
        u, sv, _ = np.linalg.svd(np.asarray(state["dirs"][:n]).T, full_matrices=True)
        rank = int(np.sum(sv > 1e-8))
        return u[:, rank:] if rank < self.dim else np.zeros((self.dim, 0))

    def step(self, state: dict):
        s = dict(state)
        x = np.asarray(s["x"], np.float64)
        lam = self.opts["prior"]
        if not bool(s["have_J"]):
            H, g, loss, n_ok = jax.device_get(self.normal(jnp.asarray(x, self.dtype)))
            s.update(H=np.asarray(H, np.float64), g=np.asarray(g, np.float64), loss=np.asarray(float(loss)),
                     n_ok=np.asarray(int(n_ok), np.int64), have_J=np.asarray(True),
                     rollouts=s["rollouts"] + self.batch, jacobians=s["jacobians"] + 1)
            s["L"] = np.asarray(float(loss) + self._prior(x))
        H = s["H"] + lam * np.eye(self.dim)
        g = s["g"] + lam * (x - self.x0)
        L, n_ok = float(s["L"]), int(s["n_ok"])
        Z = self._basis(s)
        D = np.diag(s["H"]) + DIAG_FLOOR * max(float(np.max(np.diag(s["H"]))), 1e-30)
        radius = float(s["radius"])
        mus = float(s["mu"]) * self.opts["growth"] ** np.arange(self.opts["trials"])
        deltas, preds = [], []
        for mu in mus:
            A = Z.T @ (H + mu * np.diag(D)) @ Z
            d = Z @ np.linalg.lstsq(A, -(Z.T @ g), rcond=None)[0] if Z.shape[1] else np.zeros(self.dim)
            big = float(np.max(np.abs(d))) if d.size else 0.0
            if big > radius:
                d = d * (radius / big)
            deltas.append(d)
            preds.append(-(g @ d + 0.5 * d @ H @ d))
        X = np.asarray(jnp.asarray(x[None] + np.stack(deltas), self.dtype), np.float64)
        losses, oks = jax.device_get(self.fitness(jnp.asarray(X, self.dtype)))
        losses = np.asarray(losses, np.float64)
        oks = np.asarray(oks, np.int64)
        Ls = np.array([lo + self._prior(xt) if math.isfinite(lo) else np.inf for lo, xt in zip(losses, X)])
        s["rollouts"] = s["rollouts"] + self.cost
        s["steps"] = s["steps"] + 1
        crossed = (oks < n_ok) | ~np.isfinite(Ls) | (Ls > LOSS_JUMP * L)
        good = ~crossed & (Ls < L)
        if crossed[0] and self.opts["memory"] > 0:  # the least-damped trial crossed the cliff: remember its direction
            d0 = X[0] - x
            nrm = float(np.linalg.norm(d0))
            if nrm > 0:
                dirs = np.roll(s["dirs"], 1, axis=0)
                dirs[0] = d0 / nrm
                s.update(dirs=dirs, n_dirs=np.asarray(min(int(s["n_dirs"]) + 1, self.opts["memory"]), np.int64))
            s["cliffs"] = s["cliffs"] + 1
        j, rho = -1, math.nan
        if good.any():
            j = int(np.argmin(np.where(good, Ls, np.inf)))
            rho = (L - Ls[j]) / preds[j] if preds[j] > 0 else 0.0
            mu = mus[j] * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            capped = float(np.max(np.abs(deltas[j]))) >= radius * (1 - 1e-9)
            if capped and rho > 0.75:  # the model is good at the radius: let the next step go further
                radius = min(2.0 * radius, RADIUS_GROWTH_MAX * self.opts["max_step"])
            s.update(x=X[j], L=np.asarray(Ls[j]), loss=np.asarray(losses[j]), n_ok=np.asarray(int(oks[j]), np.int64),
                     radius=np.asarray(radius),
                     mu=np.asarray(max(mu, 1e-12)), have_J=np.asarray(False), accepted=s["accepted"] + 1)
        else:
            s.update(mu=np.asarray(mus[-1] * self.opts["growth"]), rejected=s["rejected"] + 1,
                     radius=np.asarray(max(0.5 * radius, self.opts["max_step"] / RADIUS_GROWTH_MAX)))
        info = dict(loss=float(s["loss"]), lr=float(s["mu"]), grad_norm=float(np.linalg.norm(g)),
                    n_ok=int(s["n_ok"]), eps=float(self.problem.settings.eps_end), skipped=0,
                    backtracked=int(s["rejected"]), rollouts=int(s["rollouts"]),
                    trial=j, gain_ratio=float(rho), step_max=float(np.max(np.abs(X[max(j, 0)] - x))),
                    crossed=int(np.sum(crossed)))
        return s, info


class CMAESLM(Method):
    """CMA-ES for ``tune.lm.global_budget`` of the budget (it reaches regions past the start-up
    cliff that no local step from the start does), then LM from CMA-ES's best training point
    (the prior still pulls toward the config's start).  The state holds both methods' states."""

    name = "cmaes_lm"

    @staticmethod
    def step_cost(problem: Problem) -> int:
        from diffctrl.tune.cmaes import CMAES
        return max(CMAES.step_cost(problem), LM.step_cost(problem))

    @staticmethod
    def fitness_width(problem: Problem) -> int:
        from diffctrl.tune.cmaes import CMAES
        return CMAES.fitness_width(problem)  # its share runs first

    @staticmethod
    def n_candidates(problem: Problem) -> int:
        return 2  # CMA-ES's mean and best, then LM's current point

    def __init__(self, problem: Problem, scales: dict, n_steps: int):
        from diffctrl.tune.cmaes import CMAES
        super().__init__(problem, scales, n_steps)
        budget = problem.settings.total_budget()
        share = dict(problem.settings.lm)["global_budget"]
        es_cost = CMAES.step_cost(problem)
        self.es = CMAES(problem, scales, max(int(share * budget) // es_cost, 1))
        rest = budget - self.es.n_steps * es_cost
        self.lm = LM(problem, scales, max(rest // LM.step_cost(problem), 1))
        if rest < self.lm.cost + self.lm.batch:
            raise ConfigError(f"tune.budget = {budget} leaves {rest} rollouts after CMA-ES's share "
                              f"(tune.lm.global_budget = {share}): below one LM step ({self.lm.cost + self.lm.batch})")
        self.n_steps = self.es.n_steps + self.lm.n_steps
        self.cost = self.es.cost

    def init(self, theta0: dict) -> dict:
        es, lm = self.es.init(theta0), self.lm.init(theta0)
        self._template = {"es": es, "lm": lm}
        return {"es": es, "lm": lm}

    def _stage(self, state) -> int:
        return 0 if self.es.steps_done(state["es"]) < self.es.n_steps else 1

    def step(self, state):
        if self._stage(state) == 0:
            es, info = self.es.step(state["es"])
            state = {"es": es, "lm": state["lm"]}
            if self._stage(state) == 1:  # CMA-ES's share is spent: LM starts from its best point
                state["lm"] = self.lm.init(None, x_start=self.es._best(es))
            return state, info
        lm, info = self.lm.step(state["lm"])
        return {"es": state["es"], "lm": lm}, info

    def steps_done(self, state) -> int:
        return self.es.steps_done(state["es"]) + self.lm.steps_done(state["lm"])

    def rollouts_done(self, state) -> int:
        return self.es.rollouts_done(state["es"]) + self.lm.rollouts_done(state["lm"])

    def next_cost(self, state) -> int:
        return self.es.cost if self._stage(state) == 0 else self.lm.next_cost(state["lm"])

    def finished(self, state) -> bool:
        return self._stage(state) == 1 and self.lm.finished(state["lm"])

    def report(self, state) -> dict:
        return {"cmaes_generations": self.es.steps_done(state["es"]), "cmaes_rollouts": self.es.rollouts_done(state["es"]),
                **self.lm.report(state["lm"])}

    def candidates(self, state):
        return self.es.candidates(state["es"]) if self._stage(state) == 0 else self.lm.candidates(state["lm"])

    def current(self, state):
        return self.es.current(state["es"]) if self._stage(state) == 0 else self.lm.current(state["lm"])

    def to_arrays(self, state) -> dict:
        return {**{f"es_{k}": v for k, v in self.es.to_arrays(state["es"]).items()},
                **{f"lm_{k}": v for k, v in self.lm.to_arrays(state["lm"]).items()}}

    def from_arrays(self, arrays: dict) -> dict:
        part = lambda p: {k[len(p):]: v for k, v in arrays.items() if k.startswith(p)}
        return {"es": self.es.from_arrays(part("es_")), "lm": self.lm.from_arrays(part("lm_"))}
