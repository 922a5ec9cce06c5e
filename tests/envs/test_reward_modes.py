"""Tests of reward modes: hand-computed tolerance values and mirror symmetry."""

import pytest
from dm_control import suite

from torchrl_options.envs import REWARD_MODES


def _set_forward_velocity(physics, velocity):
    with physics.reset_context():
        physics.data.qvel[:] = 0.0
        physics.named.data.qvel["rootx"] = velocity  # slide joint: the whole body moves in x


@pytest.mark.parametrize("velocity, expected", [(-10.0, 1.0), (-5.0, 0.5), (0.0, 0.0), (5.0, 0.0)])
def test_cheetah_run_backward_reward_is_linear_tolerance_of_negated_speed(velocity, expected):
    physics = suite.load("cheetah", "run").physics
    _set_forward_velocity(physics, velocity)
    reward = REWARD_MODES["cheetah"]["run_backward"].function(physics)
    assert reward == pytest.approx(expected, abs=1e-6)


def test_walker_walk_backward_equals_the_forward_reward_of_the_mirrored_velocity():
    env = suite.load("walker", "walk")
    physics = env.physics
    backward = REWARD_MODES["walker"]["walk_backward"].function
    env.reset()
    with physics.reset_context():
        physics.named.data.qvel["rootx"] = -0.7
    r_back = backward(physics)
    with physics.reset_context():
        physics.named.data.qvel["rootx"] = 0.7
    r_forward = env.task.get_reward(physics)
    assert r_back == pytest.approx(r_forward, rel=1e-6)
    assert backward(physics) < r_back  # moving forward scores less in the backward mode
