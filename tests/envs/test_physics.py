"""Tests of physics changes on the MuJoCo model: exact values and exact restoration."""

import numpy as np
import pytest
from dm_control import suite

from torchrl_options.envs import ModelDefaults, PhysicsChange


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"body_mass_scale": 0.0}, "body_mass_scale"),
        ({"geom_size_scale": -1.0}, "geom_size_scale"),
        ({"friction_scale": -0.1}, "friction_scale"),
        ({"gravity": (0.0, -9.8)}, "gravity"),
        ({"actuator_gear_scale": float("inf")}, "actuator_gear_scale"),
        ({"gravity": "abc"}, r"gravity must be 3 finite floats \(x, y, z\).*got 'abc'"),
        ({"gravity": 9.81}, r"gravity must be 3 finite floats \(x, y, z\).*got 9\.81"),
        ({"gravity": [0, 0, "down"]}, r"gravity must be 3 finite floats \(x, y, z\)"),
        ({"body_mass_scale": "heavy"}, r"body_mass_scale must be a finite float > 0, got 'heavy'"),
        ({"friction_scale": [1.0]}, r"friction_scale must be a finite float >= 0"),
        (
            {"actuator_gear_scale": "-1"},
            r"actuator_gear_scale must be a finite float or a sequence",
        ),
        ({"actuator_gear_scale": [1.0, "x"]}, r"actuator_gear_scale must be a finite float or a"),
    ],
)
def test_invalid_physics_values_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PhysicsChange(**kwargs)


def test_physics_change_writes_scaled_defaults_and_restore_is_exact():
    physics = suite.load("cartpole", "balance").physics
    model = physics.model
    fresh = suite.load("cartpole", "balance").physics.model
    defaults = ModelDefaults(model)
    change = PhysicsChange(
        gravity=(0.0, 0.0, -4.9),
        body_mass_scale=2.0,
        actuator_gear_scale=-0.5,
        friction_scale=0.5,
        geom_size_scale=1.5,
    )
    defaults.apply(model, change)
    defaults.apply(model, change)  # applying twice == once (scales act on the defaults)
    np.testing.assert_array_equal(model.opt.gravity, [0.0, 0.0, -4.9])
    np.testing.assert_allclose(model.body_mass, [0.0, 2.0, 0.2])
    np.testing.assert_allclose(model.body_inertia, 2.0 * fresh.body_inertia)
    np.testing.assert_allclose(model.actuator_gear[0, 0], -5.0)  # gear 10 * -0.5
    np.testing.assert_allclose(model.geom_friction, 0.5 * fresh.geom_friction)
    plane = fresh.geom_type == 0
    np.testing.assert_array_equal(model.geom_size[plane], fresh.geom_size[plane])
    np.testing.assert_allclose(model.geom_size[~plane], 1.5 * fresh.geom_size[~plane])
    defaults.restore(model)
    for name in ModelDefaults._FIELDS:
        np.testing.assert_array_equal(getattr(model, name), getattr(fresh, name), err_msg=name)
    np.testing.assert_array_equal(model.opt.gravity, fresh.opt.gravity)


def test_per_actuator_gear_scale_must_match_the_number_of_actuators():
    defaults = ModelDefaults(suite.load("cartpole", "balance").physics.model)
    with pytest.raises(ValueError, match="has 2 values but the model has 1 actuators"):
        defaults.check(PhysicsChange(actuator_gear_scale=(1.0, -1.0)), "m")
