"""diffctrl.config.setter: setting a field is a replace of its leaves of the params pytree, or a
rebuild from the field values for the fields the build derives from; either way the params equal
those of the config with that value, bit for bit."""
import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config
from diffctrl.config import setter as setter_mod
from diffctrl.errors import ConfigError

OVERRIDES = ["run.horizon=0.2", "run.steady_start=0.1"]


def _cfg(*extra):
    return config.load(overrides=OVERRIDES + list(extra)).config


def _with(cfg, values):
    """The config's own params after writing ``values`` into a copy of the config."""
    c = copy.deepcopy(cfg)
    for path, v in values.items():
        sec, _, key = path.partition(".")
        c[sec][key] = np.asarray(v).tolist()
    return config.build_params(c)


def _same(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(np.asarray(x), np.asarray(y)), (x, y)


def _differing(a, b):
    flat_a = jax.tree_util.tree_flatten_with_path(a)[0]
    flat_b = jax.tree.leaves(b)
    return {jax.tree_util.keystr(p) for (p, x), y in zip(flat_a, flat_b) if not np.array_equal(x, y)}


@pytest.mark.parametrize("controller", ["blf", "pd_gravity", "nn_adaptive", "fuzzy_adaptive", "robust_adaptive"])
def test_a_leaf_field_is_a_replace_of_its_leaves_and_equals_the_config_with_that_value(controller):
    cfg = _cfg(f"controller.kind={controller!r}")
    base = config.build_params(cfg)
    fields = [p for p in config.tunable_fields(cfg)] + ["noise.position_std"] * cfg["noise"]["enabled"]
    s = config.FieldSetter(cfg, fields)
    assert all(s.leaf(p) for p in fields), [p for p in fields if not s.leaf(p)]
    for path in fields:
        v = np.asarray(config.get_field(cfg, path), np.float64) * 1.25
        got = s(base, {path: v})
        _same(got, _with(cfg, {path: v}))
        sec, _, key = path.partition(".")
        paths = config.field_schema(cfg, path).paths(key)
        changed = _differing(got, base)
        want = {f".{sec}" + "".join(f".{q}" for q in p.split(".")) for p in paths}
        if path == "controller.k_a" and cfg["task"]["follow_k_a"]:
            want.add(".constraint")
        assert changed == want, (path, changed, want)
        np.testing.assert_array_equal(s.get(got, path), np.broadcast_to(v.astype(np.float32), np.shape(s.get(got, path))))


def test_leaf_fields_never_rebuild_the_params(monkeypatch):
    cfg = _cfg()
    s = config.FieldSetter(cfg, ["controller.k1", "observer.l1", "controller.k_a"])
    base = s.config_params()
    calls = []
    monkeypatch.setattr(setter_mod, "params_from_values", lambda *a: calls.append(a))
    out = jax.jit(lambda k: s(base, {"controller.k1": k, "observer.l1": 2 * k, "controller.k_a": 3 * k}))(jnp.float32(5.0))
    assert not calls
    np.testing.assert_array_equal(out.controller.k1, [5.0, 5.0])
    np.testing.assert_array_equal(out.constraint, [15.0, 15.0])  # follows k_a


@pytest.mark.parametrize("path,extra", [("plant.err_m2", ()), ("plant.m2", ()), ("disturbance.amplitude", ()),
                                        ("plant.q0", ("reference.blend_time=0.1",)), ("plant.viscous", ())])
def test_a_derived_field_rebuilds_and_keeps_the_leaf_fields_params_holds(path, extra):
    cfg = _cfg(*extra)
    s = config.FieldSetter(cfg, [path, "controller.k1"])
    assert not s.leaf(path) and s.leaf("controller.k1")
    v = np.asarray(config.get_field(cfg, path), np.float64) + 0.3
    _same(s.params({path: v}), _with(cfg, {path: v}))
    k1 = np.asarray(cfg["controller"]["k1"], np.float64) * 2
    tuned = s.params({"controller.k1": k1})
    _same(s(tuned, {path: v}), _with(cfg, {path: v, "controller.k1": k1}))  # k1 survives the rebuild
    if path == "plant.q0":  # the blended reference starts at the drawn initial state
        np.testing.assert_array_equal(s.params({path: v}).reference.start[0], v.astype(np.float32))
    with pytest.raises(ConfigError, match=f"{path} is not a leaf of the params"):
        s.get(tuned, path)


def test_the_setter_under_vmap_matches_a_loop():
    cfg = _cfg()
    s = config.FieldSetter(cfg, ["plant.err_m2", "controller.k1"])
    vals = {"plant.err_m2": jnp.asarray([-0.2, 0.0, 0.3]), "controller.k1": jnp.asarray([[5.0, 6.0], [7.0, 8.0],
                                                                                          [9.0, 1.0]])}
    batched = jax.vmap(s.params)(vals)
    for i in range(3):
        _same(jax.tree.map(lambda x: x[i], batched), s.params({p: v[i] for p, v in vals.items()}))


def test_bad_values_and_fields_are_one_line_errors():
    cfg = _cfg()
    s = config.FieldSetter(cfg, ["controller.k1"], where="sweep")
    with pytest.raises(ConfigError, match=r"^sweep: 'controller.k2' was not declared$"):
        s.params({"controller.k2": 1.0})
    with pytest.raises(ConfigError, match=r"^sweep: controller.k1 must be a real number or an array of shape \(2,\)"):
        s.params({"controller.k1": "big"})
    with pytest.raises(ConfigError, match="run.dt is static"):
        config.FieldSetter(cfg, ["run.dt"])
