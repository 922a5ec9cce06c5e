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


@pytest.mark.parametrize(
    "x, left, right",
    # gaussian tolerance, 0.1 at the margin (0.3) beyond a 0.03 radius: 0.1 ** ((d - 0.03) / 0.3) ** 2
    [(-0.15, 1.0, 0.1 ** (0.27 / 0.3) ** 2), (0.0, 0.1 ** (0.12 / 0.3) ** 2,
     0.1 ** (0.12 / 0.3) ** 2), (0.15, 0.1 ** (0.27 / 0.3) ** 2, 1.0)],
)  # fmt: skip
def test_point_mass_reach_modes_reward_their_own_target(x, left, right):
    physics = suite.load("point_mass", "easy").physics
    with physics.reset_context():
        physics.named.data.qpos["root_x"] = x
        physics.named.data.qpos["root_y"] = 0.0
    # zero control: small_control = (4 + 1) / 5 = 1
    assert REWARD_MODES["point_mass"]["reach_left"].function(physics) == pytest.approx(left)
    assert REWARD_MODES["point_mass"]["reach_right"].function(physics) == pytest.approx(right)


@pytest.mark.parametrize(
    "hinge, expected", [(0.0, 0.0), (3.141592653589793, 1.0), (1.5707963, 0.5)]
)
def test_cartpole_hang_rewards_the_pole_hanging_still(hinge, expected):
    physics = suite.load("cartpole", "balance").physics
    with physics.reset_context():
        physics.named.data.qpos["hinge_1"] = hinge
        physics.data.qvel[:] = 0.0
    reward = REWARD_MODES["cartpole"]["hang"].function(physics)
    assert reward == pytest.approx(expected, abs=1e-6)
