"""tune.fields: which config fields can be tuned (one-line errors naming tune.fields and the
value), and the θ <-> physical-value maps every method shares (round trip, bounds for any θ)."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from diffctrl import config
from diffctrl import tune as tuning
from diffctrl.tune.params import FieldMap

from test_tune import make

pytestmark = pytest.mark.usefixtures("x64_module")

K1 = 'tune.fields=[{field = "controller.k1", low = %s, high = %s}]'


@pytest.mark.parametrize("override, message", [
    ('tune.fields=["observer.nope"]', "tune.fields: 'observer.nope' is not a field of this config"),
    ('tune.fields=["controller.gamma"]', "'controller.gamma' is not a field of this config (plant kind 'two_link', "
                                         "controller kind 'blf')"),
    ('tune.fields=["run.dt"]', "tune.fields: 'run.dt' is static"),
    ('tune.fields=["observer.discretization"]', "tune.fields: 'observer.discretization' is static"),
    ('tune.fields=["task.constraint"]', "tune.fields: 'task.constraint' is reserved"),
    ('tune.fields=["plant.err_m1"]', "tune.fields: plant.err_m1 is varied by tune.vary"),
    ('tune.fields=["reference.offset", "controller.k_a"]', "tune.fields: reference.offset is tuned with "
                                                           "controller.k_a"),
    (K1 % (-1.0, 500.0), "tune.fields: controller.k1 low = -1 is outside the field's declared bounds (> 0)"),
    (K1 % (1.0, 50.0), "tune.fields: controller.k1 = [100, 100] must lie strictly between low = 1 and high = 50"),
    ('tune.fields=[{field = "plant.err_l1", scale = "log"}]', "tune.fields: plant.err_l1 = 0 on a log scale, "
                                                              "but it can be <= 0 (declared > -1)"),
    ('tune.fields=[{field = "controller.k1", scale = "linear"}]', "tune.fields: controller.k1 on a linear scale "
                                                                  "needs low and high"),
    ('tune.fields=[{field = "controller.k_a", low = 2.0, high = 500.0}]',
     "tune.fields: controller.k_a low = 2 must be >= max |x_d| + tune.k_a_margin"),
    ('tune.fields=[{field = "controller.k1", low = 1.0}]', "tune.fields: controller.k1 needs both low and high"),
    ('tune.fields=[{field = "controller.k1", step = 1.0}]', "tune.fields: unknown key 'step'"),
    ('tune.fields=[{field = "controller.k1", scale = "exp"}]', 'scale must be "log" or "linear", got \'exp\''),
    ('tune.fields=[{field = "controller.k1", low = 500.0, high = 5.0}]', "low = 500.0 must be below high = 5.0"),
    ('tune.fields=["controller.k1", "controller.k1"]', "tune.fields lists a field twice"),
    ("tune.fields=[3]", "tune.fields: each entry is a field name or"),
    ('tune.gains=["controller.k1"]', "tune.gains was renamed tune.fields"),
    ('tune.method="lbfgs"', "tune.method must be one of gradient, cmaes, population"),
    ("tune.cmaes.popsize=-1", "tune.cmaes.popsize must be in [0, 2147483648)"),
    ("tune.population.size=0", "tune.population.size must be > 0"),
    ("tune.budget=1", "tune.budget = 1 is below one step of tune.method = 'gradient' (2 training rollouts)"),
    ("tune.init=3", "tune.init must be a table of tuned field = starting value, got 3"),
    ('tune.init={"controller.gamma" = 1.0}', "tune.init.controller.gamma: not a tuned field (tune.fields: "),
    ('tune.init={"controller.k1" = "big"}', "tune.init.controller.k1 must be a finite number or a list of finite "
                                            "numbers, got 'big'"),
    ('tune.init={"controller.k1" = -3.0}', "tune.init.controller.k1 = -3 is outside the field's declared bounds (> 0)"),
    ('tune.init={"controller.k1" = [1.0, 2.0, 3.0]}', "tune.init.controller.k1 must be a number or a list of 2 "
                                                      "numbers, got [1, 2, 3]"),
    ('tune.init={"controller.K" = [4.0, 6.0]}', "tune.per_joint = false needs one value for all joints of "
                                                "controller.K, got [4.0, 6.0]"),
])
def test_field_and_method_errors_are_one_line(override, message):
    with pytest.raises(config.ConfigError) as exc:
        p = make(override)
        tuning.make_method(p, {k: 1.0 for k in p.weights})  # the budget is checked when the method is built
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_tune_init_is_the_start_and_the_config_stays_the_baseline():
    p = make('tune.init={"controller.k1" = 250.0, "observer.l2" = [40.0, 40.0]}')
    start = p.gains(p.initial_theta())
    np.testing.assert_allclose(float(start["controller.k1"]), 250.0, rtol=1e-12)
    np.testing.assert_allclose(float(start["observer.l2"]), 40.0, rtol=1e-12)
    np.testing.assert_allclose(float(start["controller.K"]), config.get_field(p.cfg, "controller.K")[0], rtol=1e-12)
    assert config.get_field(p.cfg, "controller.k1") == [100.0, 100.0]  # the evaluation config is untouched
    cands = tuning.make_method(p, {k: 1.0 for k in p.weights})
    state = cands.init(p.initial_theta())
    np.testing.assert_allclose(float(p.gains(cands.current(state))["controller.k1"]), 250.0, rtol=1e-12)


@pytest.mark.parametrize("fmap", [FieldMap("log"), FieldMap("softplus"), FieldMap("log", offset=3.1),
                                  FieldMap("linear", scale=0.7), FieldMap("linear_bounded", low=-2.0, high=5.0),
                                  FieldMap("log_bounded", low=0.5, high=2000.0)])
def test_maps_round_trip_and_bounded_maps_respect_their_bounds(fmap):
    theta = np.linspace(-8.0, 8.0, 33)
    g = np.asarray(fmap.forward(jnp.asarray(theta)))
    np.testing.assert_allclose(fmap.inverse(g), theta, rtol=1e-9, atol=1e-9)
    assert np.all(np.diff(g) > 0)  # monotone: no two θ give one value
    if fmap.kind.endswith("bounded"):
        extreme = np.asarray(fmap.forward(jnp.asarray([-1e3, -50.0, 0.0, 50.0, 1e3])))
        assert np.all(extreme >= fmap.low) and np.all(extreme <= fmap.high)
        assert extreme[2] == pytest.approx((fmap.low + fmap.high) / 2 if fmap.kind == "linear_bounded"
                                           else np.sqrt(fmap.low * fmap.high))
    elif fmap.kind in ("log", "softplus"):
        assert np.all(np.asarray(fmap.forward(jnp.asarray([-30.0, 0.0, 30.0]))) > fmap.offset)


def test_problem_maps_fields_of_any_section_within_their_bounds():
    """A bounded log gain, a bounded linear field, an unbounded linear field (q0 has no declared
    bound) and the feasible k_a: the config's values map to themselves, extreme θ stays inside."""
    p = make('tune.fields=[{field = "controller.k1", low = 10.0, high = 1000.0}, '
             '{field = "disturbance.amplitude", scale = "linear", low = 0.0, high = 20.0}, '
             '"plant.q0", "controller.k_a"]', "tune.per_joint=true", "tune.allow_plant=true", 'tune.vary={"disturbance.phase" = {dist = "uniform", low = 0.0, high = 6.0}}')
    kinds = {k: m.kind for k, m in p.maps.items()}
    assert kinds == {"controller.k1": "log_bounded", "disturbance.amplitude": "linear_bounded",
                     "plant.q0": "linear", "controller.k_a": "log"}
    g0 = p.gains(p.initial_theta())
    for k in p.shapes:
        np.testing.assert_allclose(np.broadcast_to(g0[k], np.shape(config.get_field(p.cfg, k))),
                                   config.get_field(p.cfg, k), rtol=1e-12)
    for big in (-60.0, 60.0):
        g = p.gains({k: jnp.full(s, big) for k, s in p.shapes.items()})
        assert np.all((np.asarray(g["controller.k1"]) >= 10.0) & (np.asarray(g["controller.k1"]) <= 1000.0))
        assert np.all((np.asarray(g["disturbance.amplitude"]) >= 0) & (np.asarray(g["disturbance.amplitude"]) <= 20))
        assert np.all(np.asarray(g["controller.k_a"]) > np.asarray(p.k_lo["controller.k_a"]) - 1e-12)
    gains = tuning.gains_report(p, {k: jnp.full(s, 3.0) for k, s in p.shapes.items()})
    cfg = tuning.tuned_config(p, gains)
    config.validate(cfg)  # the tuned values are valid config values
    # the tuned params hold the values tuned.toml writes: leaves read back, derived fields rebuilt
    params = tuning.tuned_params(p, gains)
    back = tuning.gains_from_params(p, params, gains)  # in the evaluation's dtype: the numbers it ran with
    assert back == {k: np.asarray(v, np.float32).astype(np.float64).tolist() for k, v in gains.items()}
    assert p.setters["eval"].leaf("controller.k1") and not p.setters["eval"].leaf("plant.q0")
    np.testing.assert_array_equal(params.controller.k1, np.float32(gains["controller.k1"]))
    np.testing.assert_array_equal(params.constraint, np.float32(gains["controller.k_a"]))  # task.follow_k_a
    np.testing.assert_array_equal(params.plant.q0, np.float32(gains["plant.q0"]))
    np.testing.assert_array_equal(params.reference.start[0], np.float32(gains["plant.q0"]))


@pytest.mark.parametrize("path", ["plant.m1", "disturbance.amplitude", "actuator.tau_max", "actuator.b_r",
                                  "reference.offset", "plant.l1"])
def test_the_system_itself_is_tuned_only_when_asked(path):
    """Issue 25, defect 9: tune.fields = ["plant.m1"] would tune the true plant's mass; the tuner
    moves the controller's side (controller, observer, the compensator's nominal_b_r / nominal_b_l)
    unless tune.allow_plant = true."""
    entry = f'"{path}"' if path != "disturbance.amplitude" else f'{{field = "{path}", scale = "linear", low = 0.0, high = 20.0}}'
    with pytest.raises(config.ConfigError) as exc:
        make(f"tune.fields=[{entry}]")
    assert str(exc.value).startswith(f"tune.fields: {path} belongs to the system being controlled")
    assert "tune.allow_plant = true" in str(exc.value) and "\n" not in str(exc.value)
    assert list(make(f"tune.fields=[{entry}]", "tune.allow_plant=true").shapes) == [path]
    assert list(make('tune.fields=["actuator.nominal_b_r", "observer.l1"]').shapes) == ["actuator.nominal_b_r",
                                                                                         "observer.l1"]


def test_baseline_controller_fields_parse_with_their_declared_bounds():
    """pd_gravity's Kp, Kd are declared >= 0: a plain name is log scale (exp keeps it > 0), a
    bounded entry with low > 0 too; the JAKA-free part of any kind works the same way."""
    p = make("controller.kind=\"pd_gravity\"", "task.constraint=100.0", "controller.Kp=400.0", "controller.Kd=40.0",
             'tune.fields=["controller.Kp", {field = "controller.Kd", low = 1.0, high = 400.0}]')
    assert {k: m.kind for k, m in p.maps.items()} == {"controller.Kp": "log", "controller.Kd": "log_bounded"}
    with pytest.raises(config.ConfigError, match="controller.Kd = .*0.* on a log scale, but it can be <= 0"):
        make("controller.kind=\"pd_gravity\"", "task.constraint=100.0", "controller.Kd=0.0", 'tune.fields=["controller.Kd"]')
