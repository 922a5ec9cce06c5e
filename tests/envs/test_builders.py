"""Tests of the env builders: key contract, oracle one-hot, time limits, collectors."""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from torchrl_options.envs import make_dm_control_env, make_hidden_mode_env

MODES = [
    "cartpole-balance",
    "cartpole-swingup",
    {"base": "cartpole-balance", "gravity": [0, 0, -2]},
]


def test_builder_follows_the_key_contract_and_keeps_the_mode_hidden():
    env = make_hidden_mode_env(MODES, max_episode_steps=4, seed=0)
    check_env_specs(env)
    td = env.rollout(10)
    assert td["observation"].dtype == torch.float32 and td["observation"].shape == (4, 5)
    assert td["mode"].dtype == torch.int64
    for key in ("position", "velocity", "mode_one_hot"):
        assert key not in td.keys()
    assert td["is_init"][0].all() and not td["is_init"][1:].any()
    assert td["next", "truncated"][-1].all()  # StepCounter's max_episode_steps


def test_observable_mode_appends_the_one_hot_to_the_observation():
    env = make_hidden_mode_env(MODES, observable_mode=True, max_episode_steps=3, seed=0)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["observation"].shape == (3, 5 + 3)
    one_hot = torch.nn.functional.one_hot(td["mode"], 3).float()
    assert torch.equal(td["observation"][:, -3:], one_hot)


def test_make_dm_control_env_and_unknown_names():
    env = make_dm_control_env("cartpole", "balance", max_episode_steps=5, seed=0)
    assert env.rollout(10)["observation"].shape == (5, 5)
    with pytest.raises(ValueError, match="Accepted: .*'cartpole'"):
        make_dm_control_env("cartpol", "balance")
    with pytest.raises(ValueError, match=r"Accepted: \['balance'"):
        make_dm_control_env("cartpole", "spin")


def test_collector_sees_the_schedule_switch_at_the_given_frames_on_serial_workers():
    env = make_hidden_mode_env(
        MODES[:2],
        schedule=[("cartpole-balance", 20), ("cartpole-swingup", 20)],
        num_workers=2,
        serial=True,
        max_episode_steps=50,
        seed=0,
    )
    collector = Collector(env, None, frames_per_batch=10, total_frames=40)
    batch_modes = [batch["mode"].unique().tolist() for batch in collector]
    collector.shutdown()
    assert batch_modes == [[0], [0], [1], [1]]


def test_dm_control_time_limit_truncates_episodes():
    # cartpole's control timestep is 0.01 s: a 0.05 s limit gives 5-step episodes.
    env = make_hidden_mode_env(MODES[:2], time_limit=0.05, seed=0)
    td = env.rollout(20)
    assert td.shape == (5,) and td["next", "truncated"][-1].all()
    assert not td["next", "terminated"].any()


BAD_ENV_ARGUMENTS = [
    ({"frame_skip": 0}, r"frame_skip must be an int >= 1, got 0\."),
    ({"frame_skip": -2}, r"frame_skip must be an int >= 1, got -2\."),
    ({"frame_skip": 2.0}, r"frame_skip must be an int >= 1, got 2\.0\."),
    ({"time_limit": -1.0}, r"time_limit must be None or a float > 0 .*got -1\.0\."),
    ({"time_limit": 0}, r"time_limit must be None or a float > 0 .*got 0\."),
    ({"time_limit": float("nan")}, r"time_limit must be None or a float > 0 .*got nan\."),
    ({"time_limit": "10"}, r"time_limit must be None or a float > 0 .*got '10'\."),
]


@pytest.mark.parametrize("kwargs, match", BAD_ENV_ARGUMENTS)
@pytest.mark.parametrize("num_workers", [1, 2])
def test_bad_frame_skip_or_time_limit_is_refused_at_construction(num_workers, kwargs, match):
    # refused in the calling process, before any (parallel) worker is started
    with pytest.raises(ValueError, match=match):
        make_hidden_mode_env(MODES[:1], num_workers=num_workers, **kwargs)


@pytest.mark.parametrize("frame_skip", [0, -1])
def test_make_dm_control_env_refuses_a_bad_frame_skip(frame_skip):
    with pytest.raises(ValueError, match=rf"frame_skip must be an int >= 1, got {frame_skip}\."):
        make_dm_control_env("cartpole", "balance", frame_skip=frame_skip)


def test_infinite_time_limit_is_accepted():
    env = make_hidden_mode_env(MODES[:1], time_limit=float("inf"), max_episode_steps=3, seed=0)
    assert env.rollout(5).shape == (3,)
