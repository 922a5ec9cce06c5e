"""Tests of reaching hidden-mode workers under transforms and batching: state, fixed mode."""

import torch

from torchrl_options.envs import (
    env_fixed_mode,
    env_mode_names,
    evaluate_modes,
    load_mode_state_dict,
    make_hidden_mode_env,
    mode_state_dict,
)

MODES = [
    "cartpole-balance",
    "cartpole-swingup",
    {"base": "cartpole-balance", "gravity": [0, 0, -2]},
]


def test_parallel_workers_switch_independently_reproducibly_and_resume_from_state():
    # One ParallelEnv for the whole test: spawning workers costs seconds on the CI machine.
    env = make_hidden_mode_env(MODES, num_workers=2, max_episode_steps=1, seed=7)
    try:
        first = env.rollout(40, break_when_any_done=False)["mode"]
        assert not torch.equal(first[0], first[1])  # independent chains per worker
        state = mode_state_dict(env)
        assert set(state) == {"worker0", "worker1"}
        continuation = env.rollout(20, break_when_any_done=False)["mode"]
        env.set_seed(7)
        assert torch.equal(env.rollout(40, break_when_any_done=False)["mode"], first)
        env.rollout(13, break_when_any_done=False)  # drift away, then resume
        load_mode_state_dict(env, state)
        assert torch.equal(env.rollout(20, break_when_any_done=False)["mode"], continuation)
        env.fix_mode("cartpole-swingup")  # dispatched to every worker
        assert env.rollout(3)["mode"].eq(1).all()
        assert env_mode_names(env)[:2] == ["cartpole-balance", "cartpole-swingup"]
        returns = evaluate_modes(None, env, num_episodes=2, max_steps=2)
        assert len(returns) == 3 and env_fixed_mode(env) == 1
    finally:
        env.close()


def test_serial_workers_state_dict_round_trip():
    env = make_hidden_mode_env(MODES, num_workers=2, serial=True, max_episode_steps=1, seed=3)
    env.rollout(10, break_when_any_done=False)
    state = mode_state_dict(env)
    continuation = env.rollout(10, break_when_any_done=False)["mode"]
    load_mode_state_dict(env, state)
    assert torch.equal(env.rollout(10, break_when_any_done=False)["mode"], continuation)


def test_mode_names_and_fixed_mode_through_the_transforms():
    env = make_hidden_mode_env(MODES, num_workers=2, serial=True, seed=0)
    assert env_mode_names(env)[:2] == ["cartpole-balance", "cartpole-swingup"]
    assert env_fixed_mode(env) is None
    env.fix_mode(2)
    assert env_fixed_mode(env) == 2
