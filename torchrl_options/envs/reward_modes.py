"""Reward modes: rewards computed from a dm_control physics, in dm_control's own style.

A reward mode (paper §2: the HM-MDP modes may differ in the reward function R) keeps a
task's dynamics and initial states and replaces its reward, e.g. cheetah running backward.
Rewards use ``dm_control.utils.rewards.tolerance`` so that they stay in [0, 1] per physics
step like the suite's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from dm_control.utils import rewards

__all__ = ["REWARD_MODES", "RewardMode"]


@dataclass(frozen=True)
class RewardMode:
    """A reward function over a dm_control physics, applied on top of ``base_task``.

    Args:
        base_task (str): the dm_control task whose initial states and termination are used.
        function (Callable[[Physics], float]): reward of the current physics state, in [0, 1].
        description (str): one line for humans.
    """

    base_task: str
    function: Callable[[Any], float]
    description: str


def _cheetah_run_backward(physics: Any) -> float:
    # cheetah.Cheetah.get_reward with the speed negated (_RUN_SPEED = 10).
    return float(
        rewards.tolerance(
            -physics.speed(),
            bounds=(10.0, float("inf")),
            margin=10.0,
            value_at_margin=0,
            sigmoid="linear",
        )
    )


def _walker_backward(move_speed: float) -> Callable[[Any], float]:
    # walker.PlanarWalker.get_reward with the horizontal velocity negated.
    def reward(physics: Any) -> float:
        standing = rewards.tolerance(
            physics.torso_height(), bounds=(1.2, float("inf")), margin=1.2 / 2
        )
        upright = (1 + physics.torso_upright()) / 2
        stand_reward = (3 * standing + upright) / 4
        move_reward = rewards.tolerance(
            -physics.horizontal_velocity(),
            bounds=(move_speed, float("inf")),
            margin=move_speed / 2,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return float(stand_reward * (5 * move_reward + 1) / 6)

    return reward


def _hopper_hop_backward(physics: Any) -> float:
    # hopper.Hopper.get_reward (hopping) with the speed negated (_HOP_SPEED = 2).
    standing = rewards.tolerance(physics.height(), (0.6, 2))
    hopping = rewards.tolerance(
        -physics.speed(),
        bounds=(2.0, float("inf")),
        margin=1.0,
        value_at_margin=0.5,
        sigmoid="linear",
    )
    return float(standing * hopping)


def _cartpole_still(physics: Any) -> float:
    # cartpole.Balance._get_reward's small-control and small-velocity factors.
    small_control = rewards.tolerance(
        physics.control(), margin=1, value_at_margin=0, sigmoid="quadratic"
    )[0]
    small_control = (4 + small_control) / 5
    small_velocity = rewards.tolerance(physics.angular_vel(), margin=5).min()
    small_velocity = (1 + small_velocity) / 2
    return float(small_control * small_velocity)


def _cartpole_balanced(physics: Any) -> float:
    # cartpole.Balance._get_reward (smooth) without its centring term.
    upright = (physics.pole_angle_cosine() + 1) / 2
    return float(upright.mean() * _cartpole_still(physics))


def _cartpole_hanging(physics: Any) -> float:
    # _cartpole_balanced with the pole's target turned upside down: hanging still earns 1,
    # upright 0.
    hanging = (1 - physics.pole_angle_cosine()) / 2
    return float(hanging.mean() * _cartpole_still(physics))


def _cartpole_offset(target_position: float) -> Callable[[Any], float]:
    # cartpole.Balance._get_reward (smooth) with the cart centred on ``target_position``.
    def reward(physics: Any) -> float:
        centered = (1 + rewards.tolerance(physics.cart_position() - target_position, margin=2)) / 2
        return float(_cartpole_balanced(physics) * centered)

    return reward


def _cartpole_park(target_position: float) -> Callable[[Any], float]:
    # cartpole.Balance._get_reward (smooth) with the cart parked within 0.25 of
    # ``target_position`` (gaussian margin 0.5): unlike _cartpole_offset's (1 + tolerance) / 2,
    # the wrong side earns nothing (0.006 at -target), so parking left and parking right are
    # conflicting rewards, while the start state (x = 0) still earns 0.56 of the maximum.
    def reward(physics: Any) -> float:
        parked = rewards.tolerance(
            physics.cart_position() - target_position, bounds=(-0.25, 0.25), margin=0.5
        )
        return float(_cartpole_balanced(physics) * parked)

    return reward


def _point_mass_reach(target_x: float) -> Callable[[Any], float]:
    # point_mass.PointMass.get_reward with the target moved to (target_x, 0) and a wider margin
    # (gaussian, 0.1 at 0.3 beyond a 0.03 radius) so that the reward is dense: a mass resting on
    # the other target (0.3 away) earns 0.16, one halfway earns 0.69 -- conflicting rewards with
    # a compromise in between.
    def reward(physics: Any) -> float:
        position = physics.named.data.geom_xpos["pointmass", :2]
        distance = float(((position[0] - target_x) ** 2 + position[1] ** 2) ** 0.5)
        near_target = rewards.tolerance(distance, bounds=(0.0, 0.03), margin=0.3)
        control = rewards.tolerance(
            physics.control(), margin=1, value_at_margin=0, sigmoid="quadratic"
        ).mean()
        return float(near_target * (4 + control) / 5)

    return reward


#: ``{domain: {reward_mode_name: RewardMode}}``; a string ``"domain-name"`` selects one.
REWARD_MODES: dict[str, dict[str, RewardMode]] = {
    "cheetah": {
        "run_backward": RewardMode("run", _cheetah_run_backward, "run in -x at >= 10 m/s"),
    },
    "walker": {
        "walk_backward": RewardMode("walk", _walker_backward(1.0), "stand and walk in -x"),
        "run_backward": RewardMode("run", _walker_backward(8.0), "stand and run in -x"),
    },
    "hopper": {
        "hop_backward": RewardMode("hop", _hopper_hop_backward, "hop in -x at >= 2 m/s"),
    },
    "cartpole": {
        "hang": RewardMode("balance", _cartpole_hanging, "keep the pole hanging down, still"),
        "balance_left": RewardMode("balance", _cartpole_offset(-1.0), "balance at x = -1"),
        "balance_right": RewardMode("balance", _cartpole_offset(1.0), "balance at x = +1"),
        "park_left": RewardMode("balance", _cartpole_park(-0.5), "balance parked at x = -0.5"),
        "park_right": RewardMode("balance", _cartpole_park(0.5), "balance parked at x = +0.5"),
        "swingup_left": RewardMode("swingup", _cartpole_offset(-1.0), "swing up at x = -1"),
    },
    "point_mass": {
        "reach_left": RewardMode("easy", _point_mass_reach(-0.15), "reach (-0.15, 0)"),
        "reach_right": RewardMode("easy", _point_mass_reach(0.15), "reach (+0.15, 0)"),
    },
}
