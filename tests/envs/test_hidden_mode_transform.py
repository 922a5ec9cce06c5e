"""Tests of HiddenModeTransform appended to a stock DMControlEnv, on real dm_control physics
(cartpole: cheap episodes)."""

import numpy as np
import pytest
import torch
from dm_control import suite
from torchrl.envs import DMControlEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_options.envs import ContinualSchedule, HiddenModeTransform, ModelDefaults, parse_mode

BALANCE = "cartpole-balance"
HEAVY = {
    "base": "cartpole-balance",
    "body_mass_scale": 3.0,
    "actuator_gear_scale": -1.0,
    "name": "heavy",
}
LOW_G = {"base": "cartpole-balance", "gravity": [0.0, 0.0, -2.0], "name": "low-g"}
ACTIONS = torch.linspace(-1, 1, 15).unsqueeze(-1).double()


def hidden_mode_env(modes, *, seed=None, frame_skip=1, **kwargs):
    """TransformedEnv(DMControlEnv(<first mode's task>), HiddenModeTransform(modes)), seeded."""
    first = parse_mode(modes[0])
    env = TransformedEnv(
        DMControlEnv(first.domain, first.task, frame_skip=frame_skip),
        HiddenModeTransform(modes, **kwargs),
    )
    if seed is not None:
        env.set_seed(seed)
    return env


def _model(env):
    """The MuJoCo model the base env steps now (the active task's)."""
    return env.base_env._env.physics.model


def _run(env, mode, seed=5, actions=ACTIONS):
    """Same seed, same action sequence, mode fixed: returns (positions, rewards)."""
    env.fix_mode(mode)
    env.set_seed(seed)
    td = env.reset()
    positions, rewards = [td["position"].clone()], []
    for action in actions:
        td["action"] = action
        td = env.step(td)
        positions.append(td["next", "position"].clone())
        rewards.append(td["next", "reward"].item())
        td = td["next"].clone()
    return torch.stack(positions), torch.tensor(rewards)


@pytest.mark.parametrize(
    "modes, kwargs",
    [
        (["cartpole-balance", "cartpole-swingup", "cartpole-balance_sparse"], {}),
        ([BALANCE, HEAVY, LOW_G], {}),
        ([BALANCE, "cartpole-balance_left"], {}),
        (
            [BALANCE, HEAVY, "cartpole-balance_left"],
            {"step_switch_prob": 0.5, "switch_at_reset": False},
        ),
        ([BALANCE, "cartpole-swingup"], {"observable_mode": True}),
        (["walker-walk", "walker-walk_backward", "walker-run"], {}),
    ],
    ids=["task", "physics", "reward", "step-switching", "observable", "walker"],
)
def test_check_env_specs_passes_for_each_mode_kind(modes, kwargs):
    env = hidden_mode_env(modes, seed=0, **kwargs)
    check_env_specs(env)
    td = env.rollout(4)
    assert td["mode"].dtype == torch.int64 and td["mode"].shape == (4,)
    assert ("mode_one_hot" in td.keys()) == kwargs.get("observable_mode", False)


def test_physics_mode_changes_dynamics_and_is_undone_when_left():
    env = hidden_mode_env([BALANCE, HEAVY, LOW_G], seed=0)
    default_positions, _ = _run(env, BALANCE)
    for mode in ("heavy", "low-g"):
        positions, _ = _run(env, mode)
        assert torch.equal(positions[0], default_positions[0])  # same initial state
        assert (positions - default_positions).abs().max() > 1e-3  # different trajectory
    again, _ = _run(env, BALANCE)
    assert torch.equal(again, default_positions)  # bit-exact: the defaults were written back
    fresh = suite.load("cartpole", "balance").physics.model
    model = _model(env)
    for name in ModelDefaults._FIELDS:
        np.testing.assert_array_equal(getattr(model, name), getattr(fresh, name), err_msg=name)


def test_reward_mode_changes_rewards_but_not_dynamics():
    env = hidden_mode_env([BALANCE, "cartpole-balance_left"], seed=0)
    positions, rewards = _run(env, BALANCE)
    positions_left, rewards_left = _run(env, "cartpole-balance_left")
    assert torch.equal(positions, positions_left)
    assert (rewards - rewards_left).abs().min() > 1e-3
    _, rewards_again = _run(env, BALANCE)
    assert torch.equal(rewards_again, rewards)  # the task's own reward is back


def test_task_mode_changes_the_task():
    env = hidden_mode_env([BALANCE, "cartpole-swingup"], seed=0)
    balance, balance_rewards = _run(env, BALANCE)
    swingup, swingup_rewards = _run(env, "cartpole-swingup")
    # position = (cart x, cos, sin) of the pole: balance starts upright, swingup hanging down.
    assert balance[0, 1] > 0.9 and swingup[0, 1] < -0.9
    assert balance_rewards.mean() > 0.5 > swingup_rewards.mean()


def test_modes_with_different_specs_or_of_different_domains_raise():
    with pytest.raises(ValueError, match="share observation and action specs.*cartpole-two_poles"):
        hidden_mode_env([BALANCE, "cartpole-two_poles"])
    with pytest.raises(ValueError, match=r"one dm_control domain .*\['hopper', 'walker'\]"):
        hidden_mode_env(["walker-walk", "hopper-hop"])


def test_step_switching_across_tasks_and_schedule_with_chain_arguments_raise():
    with pytest.raises(ValueError, match="only physics and reward modes of one dm_control task"):
        hidden_mode_env([BALANCE, "cartpole-swingup"], step_switch_prob=0.1)
    with pytest.raises(ValueError, match="do not also pass"):
        hidden_mode_env([BALANCE, LOW_G], schedule=ContinualSchedule([(0, 5)]), prior=[1.0, 0.0])
    with pytest.raises(ValueError, match="not one of the env's modes"):
        hidden_mode_env([BALANCE, LOW_G], schedule=ContinualSchedule([("nope", 5)]))
    with pytest.raises(ValueError, match="transition_matrix must be square"):
        hidden_mode_env([BALANCE, LOW_G], transition_matrix=[[1.0, 0.0]])


def test_reset_transitions_of_the_real_env_match_transition_matrix():
    X = np.array([[0.1, 0.6, 0.3], [0.5, 0.0, 0.5], [0.3, 0.3, 0.4]])
    env = hidden_mode_env([BALANCE, HEAVY, LOW_G], transition_matrix=X, seed=1)
    modes = np.array([int(env.reset()["mode"]) for _ in range(1500)])
    counts = np.zeros((3, 3))
    np.add.at(counts, (modes[:-1], modes[1:]), 1)
    rows = counts.sum(1, keepdims=True)
    tolerance = 5 * np.sqrt(X * (1 - X) / rows) + 1e-9
    assert np.all(np.abs(counts / rows - X) <= tolerance), counts / rows
    # the physics of the reported mode is the physics in the model
    for _ in range(5):
        mode = int(env.reset()["mode"])
        expected = -2.0 if mode == 2 else -9.81
        assert _model(env).opt.gravity[2] == pytest.approx(expected)


def test_per_step_switching_applies_the_new_physics_mid_episode():
    cycle = [[0, 1, 0], [0, 0, 1], [1, 0, 0]]
    env = hidden_mode_env(
        [BALANCE, HEAVY, LOW_G],
        transition_matrix=cycle,
        prior=[1, 0, 0],
        switch_at_reset=False,
        step_switch_prob=1.0,
        seed=0,
    )
    td = env.rollout(6)
    assert td["mode"].tolist() == [0, 1, 2, 0, 1, 2]
    assert td["next", "mode"].tolist() == [1, 2, 0, 1, 2, 0]
    assert env.current_mode == 0 and _model(env).actuator_gear[0, 0] == 10.0


def test_schedule_switches_at_the_given_frames_in_order_once_with_truncation():
    schedule = ContinualSchedule([("cartpole-balance", 7), ("cartpole-swingup", 5), (2, 4)])
    env = hidden_mode_env(
        [BALANCE, "cartpole-swingup", "cartpole-balance_sparse"], schedule=schedule, seed=0
    )
    td = env.rollout(20, break_when_any_done=False)
    assert td["mode"].tolist() == [0] * 7 + [1] * 5 + [2] * 8
    truncated = td["next", "truncated"].squeeze(-1).nonzero().squeeze(-1).tolist()
    assert truncated == [6, 11]  # the last stage never ends the episode: it stays
    assert env.schedule.frames_done == 20 and env.schedule.finished


def test_fixed_mode_pauses_the_schedule_and_the_chain():
    env = hidden_mode_env([BALANCE, LOW_G], schedule=ContinualSchedule([(0, 3), (1, 3)]), seed=0)
    env.rollout(2)
    env.fix_mode("low-g")
    assert env.rollout(10)["mode"].eq(1).all()
    assert env.schedule.frames_done == 2
    env.fix_mode(None)
    assert env.rollout(4, break_when_any_done=False)["mode"].tolist() == [0, 1, 1, 1]
    with pytest.raises(ValueError, match="Unknown mode 'x'"):
        env.fix_mode("x")


def test_state_dict_resumes_switching_exactly():
    def make():
        return hidden_mode_env(
            [BALANCE, HEAVY, LOW_G], step_switch_prob=0.3, switch_at_reset=True, seed=3
        )

    env = make()
    env.rollout(30, break_when_any_done=False)
    state = env.state_dict()
    expected = [int(env.reset()["mode"]) for _ in range(10)]
    other = make()
    other.set_seed(1234)
    other.load_state_dict(state)
    assert [int(other.reset()["mode"]) for _ in range(10)] == expected


def test_same_seed_reproduces_and_other_seed_changes_the_mode_sequence():
    def modes(seed):
        env = hidden_mode_env([BALANCE, HEAVY, LOW_G], seed=seed)
        return [int(env.reset()["mode"]) for _ in range(30)]

    assert modes(0) == modes(0)
    assert modes(0) != modes(1)


def test_single_default_mode_steps_exactly_like_bare_dmcontrolenv_with_frame_skip():
    bare = DMControlEnv("cartpole", "balance", frame_skip=3)
    env = hidden_mode_env([BALANCE, LOW_G], frame_skip=3, seed=0)
    env.fix_mode(BALANCE)
    td_bare, td_env = bare.reset(), env.reset()
    env.base_env._env.physics.set_state(bare._env.physics.get_state())  # same initial state
    for action in ACTIONS[:6]:
        td_bare["action"], td_env["action"] = action, action.clone()
        td_bare, td_env = bare.step(td_bare), env.step(td_env)
        for key in ("position", "velocity", "reward"):
            assert torch.equal(td_bare["next", key], td_env["next", key]), key
        td_bare, td_env = td_bare["next"].clone(), td_env["next"].clone()


def test_mode_key_none_writes_no_mode_but_still_switches():
    env = hidden_mode_env(
        [BALANCE, LOW_G], transition_matrix=[[0, 1], [1, 0]], prior=[1, 0], mode_key=None, seed=0
    )
    check_env_specs(env)
    env.set_seed(0)  # restart the chain: the next reset uses the prior again
    assert "mode" not in env.reset().keys() and env.current_mode == 0
    env.reset()
    assert env.current_mode == 1 and _model(env).opt.gravity[2] == -2.0
