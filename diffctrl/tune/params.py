"""The tuner's parametrisation: unconstrained θ -> positive gains (``log``: g = exp θ,
``softplus``) and a feasible barrier bound k_a = k_lo + positive(θ), k_lo = max_t |x_d(t)| +
``k_a_margin``, so the BLF feasibility condition |x_d| < k_a of Eq. (27) holds for every θ."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from diffctrl import config as config_lib, references
from diffctrl.config import ConfigError, Field
from diffctrl.tune.settings import Settings

RESERVED = ("observer.eps", "task.constraint")  # set by the tuner itself


def positive(transform: str, theta):
    return jnp.exp(theta) if transform == "log" else jax.nn.softplus(theta)


def positive_inverse(transform: str, g):
    g = np.asarray(g, np.float64)
    return np.log(g) if transform == "log" else g + np.log(-np.expm1(-g))


def lookup_schema(cfg: dict, path: str) -> Field:
    field = config_lib.field_schema(cfg, path)
    if path.partition(".")[0] not in ("observer", "controller") or field is None:
        raise ConfigError(f"tune.gains: {path!r} is not an observer.* or controller.* field")
    return field


def parametrise(base: dict, cfg_train: dict, settings: Settings, dtype) -> tuple[dict, dict]:
    """(shapes, k_lo): path -> shape of θ[path] ((n,) per joint, () shared), and the lower bound
    added to the positive part (k_a only), checked against the config's own values."""
    n = len(base["plant"]["q0"])
    horizon = max(base["run"]["horizon"], cfg_train["run"]["horizon"])
    xd_max = references.max_abs(config_lib._reference_params(base["reference"], np.float64), horizon)
    shapes, k_lo = {}, {}
    for path in settings.gains:
        if path in RESERVED:
            raise ConfigError(f"tune.gains: {path} is set by the tuner itself")
        field = lookup_schema(base, path)
        value = config_lib.get_field(base, path)
        if path != "controller.k_a" and not field.positive:
            raise ConfigError(f"tune.gains: {path} is not a positive gain")
        if path == "controller.k_a":
            k_lo[path] = jnp.asarray(xd_max + settings.k_a_margin, dtype)
            if np.any(np.asarray(value) <= np.asarray(k_lo[path])):
                raise ConfigError(f"controller.k_a = {value} must exceed max |x_d| + tune.k_a_margin = "
                                  f"{np.round(np.asarray(k_lo[path]), 4).tolist()} to be tuned")
        vec = isinstance(value, list)
        if vec and not settings.per_joint and len(set(value)) > 1:
            raise ConfigError(f"tune.per_joint = false needs one value for all joints of {path}, got {value}")
        shapes[path] = (n,) if (vec and settings.per_joint) else ()
        if path in k_lo and not shapes[path]:
            k_lo[path] = jnp.max(k_lo[path])  # one shared k_a above every joint's max |x_d|
    return shapes, k_lo
