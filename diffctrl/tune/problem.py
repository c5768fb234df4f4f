"""The tuning problem: the loops (tuning rollouts forward / checkpointed, evaluation), the
parametrisation, the scenario batches (train / val / eval) and the loss weights."""
from __future__ import annotations

import collections
import copy
import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import config as config_lib
from diffctrl import core, scenarios
from diffctrl.config import ConfigError
from diffctrl.tune.params import RESERVED, parametrise
from diffctrl.tune.settings import FORWARD_MAX_PARAMS, Settings, parse_settings


class Problem(NamedTuple):
    """Everything a tuner needs: the loops, the parametrisation, the scenario batches, the loss.

    Build it with :func:`make_problem`; every function here is pure and jit-able.
    """

    settings: Settings
    cfg: dict  # the evaluation config (validated, without the tune section)
    cfg_train: dict  # the tuning rollouts' config (tune.run overrides, smooth observer)
    loop_forward: core.Loop  # tuning rollouts, no checkpointing
    loop_reverse: core.Loop  # tuning rollouts, checkpointed scan
    loop_eval: core.Loop  # evaluation rollouts (exact observer as configured)
    shapes: dict  # path -> shape of θ[path]: (n,) per joint, () shared
    k_lo: dict  # path -> the barrier bound's floor max|x_d| + margin (k_a only)
    spec: scenarios.Spec
    sets: dict  # "train" | "val" | "eval" -> (scenario values (B, ...), rollout keys (B, 2))
    weights: dict
    grad_mode: str  # "forward" | "reverse" (auto resolved)
    dtype: Any
    maps: dict  # path -> params.FieldMap (θ <-> physical value)
    setters: dict  # "train" | "eval" -> config.FieldSetter of the scenario fields, the gains (and observer.eps)
    start: dict  # path -> the starting value (tune.init's, else the config's; physical, as the config holds it)

    @property
    def n_params(self) -> int:
        return sum(math.prod(s) for s in self.shapes.values())

    def gains(self, theta: dict) -> dict:
        """θ -> physical values {path: value} (traceable): within each field's bounds, and
        k_a > max|x_d| + margin (:mod:`diffctrl.tune.params`)."""
        return {p: self.maps[p].forward(theta[p]) for p in self.shapes}

    def theta(self, gains: dict) -> dict:
        """Physical values -> θ (the inverse of :meth:`gains`; host side)."""
        out = {}
        for p, shape in self.shapes.items():
            g = np.asarray(gains[p], np.float64)
            g = g if shape else g.reshape(-1)[0]
            out[p] = jnp.asarray(self.maps[p].inverse(g), self.dtype)
        return out

    def initial_theta(self) -> dict:
        """θ of the starting values (the start of every method): ``tune.init``'s, else the
        config's own values."""
        return self.theta(self.start)


def make_problem(cfg: dict, settings: Settings | None = None) -> Problem:
    """Build the tuning problem from a validated config whose ``tune`` table holds the settings."""
    settings = parse_settings(cfg.get("tune")) if settings is None else settings
    base = {k: v for k, v in cfg.items() if k != "tune"}
    train_raw = copy.deepcopy(base)
    train_raw["run"].update(dict(settings.run))
    train_raw["observer"]["smooth"] = base["observer"]["discretization"] == "explicit"  # implicit: exact loop
    try:
        cfg_train = config_lib.validate(train_raw)
    except ConfigError as exc:
        raise ConfigError(f"tune.run: {exc}") from None
    dtype = config_lib.run_dtype(cfg_train)  # raises a ConfigError for float64 without x64

    spec = scenarios.parse(base, settings.vary, where="tune.vary")
    reserved = set(RESERVED)
    for path in spec.paths:
        if path in settings.paths:
            raise ConfigError(f"tune.fields: {path} is varied by tune.vary too: a field is tuned or drawn, "
                              f"not both (it cannot be varied)")
        if path in reserved:
            raise ConfigError(f"tune.vary.{path!r}: a tuner-controlled field cannot be varied")
        if path.startswith("reference.") and "controller.k_a" in settings.paths:
            raise ConfigError(f"tune.vary.{path!r}: k_a cannot be kept feasible when the reference varies")
    tuned_ref = [p for p in settings.paths if p.startswith("reference.")]
    if tuned_ref and "controller.k_a" in settings.paths:
        raise ConfigError(f"tune.fields: {tuned_ref[0]} is tuned with controller.k_a, which is kept feasible "
                          f"against the config's reference: tune one of them")
    shapes, maps, k_lo, start = parametrise(base, cfg_train, settings, dtype)

    # static loops that cover every draw (actuator.inverse_span raised to the widest tau_max)
    loop_f = config_lib.build_loop(scenarios.static_config(cfg_train, spec))
    seg = settings.segment or max(int(round(math.sqrt(loop_f.config.n_steps))), 1)
    loop_r = loop_f._replace(config=dataclasses.replace(loop_f.config, checkpoint=True,
                                                        checkpoint_segment=seg))
    loop_e = config_lib.build_loop(scenarios.static_config(base, spec))

    draw = jax.vmap(scenarios.make_sampler(spec, dtype), in_axes=(None, 0))
    root = jax.random.PRNGKey(base["run"]["seed"])
    sets = {}
    for i, (name, size) in enumerate((("train", settings.batch), ("val", settings.val_batch),
                                      ("eval", settings.eval_batch))):
        k = jax.random.fold_in(root, i)
        idx = jnp.arange(size)
        vals = draw(jax.random.fold_in(k, 0), idx) if spec.fields else {}
        keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(jax.random.fold_in(k, 1), idx)
        sets[name] = (vals, keys)

    n_params = sum(math.prod(s) for s in shapes.values())
    mode = settings.grad_mode
    if mode == "auto":
        mode = "forward" if n_params <= FORWARD_MAX_PARAMS else "reverse"
    fields = list(spec.paths) + list(shapes)
    setters = {"train": config_lib.FieldSetter(cfg_train, fields + ["observer.eps"], where="tune"),
               "eval": config_lib.FieldSetter(base, fields, where="tune")}
    return Problem(settings=settings, cfg=base, cfg_train=cfg_train, loop_forward=loop_f,
                   loop_reverse=loop_r, loop_eval=loop_e, shapes=shapes, k_lo=k_lo,
                   spec=spec, sets=sets, weights=dict(settings.weights), grad_mode=mode, dtype=dtype, maps=maps,
                   setters=setters, start=start)


# The programs jitted for a problem object (and the evaluation rows they gave), kept for the last
# MEMO_PROBLEMS problems: a tuning run traces and compiles each of its loops once, a second run of
# the same problem object (a resume, a notebook cell run again, compare --tuned) none.  Keyed by the
# object (a problem ``_replace``d into another is another problem).
MEMO_PROBLEMS = 4
_MEMO: collections.OrderedDict = collections.OrderedDict()


def memo(problem: Problem) -> dict:
    """The memo (a dict) of this problem object: :mod:`diffctrl.tune.loss` and
    :mod:`diffctrl.tune.evaluate` keep their jitted programs there."""
    key = id(problem)
    hit = _MEMO.get(key)
    if hit is None or hit[0] is not problem:
        hit = _MEMO[key] = (problem, {})
        while len(_MEMO) > MEMO_PROBLEMS:
            _MEMO.popitem(last=False)
    _MEMO.move_to_end(key)
    return hit[1]


def memo_jit(problem: Problem, key: tuple, make):
    """The function ``make()`` (a jitted program) of this problem object under ``key``, made once:
    a second run of the same problem, a resume, traces nothing again."""
    store = memo(problem)
    if key not in store:
        store[key] = make()
    return store[key]
