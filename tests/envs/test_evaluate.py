"""Tests of evaluate_modes (deterministic per-mode returns) and episode_returns."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_options.envs import episode_returns, evaluate_modes, make_hidden_mode_env

MODES = ["cartpole-balance", "cartpole-swingup"]


class _ZeroAction(torch.nn.Module):
    """Deterministic zero force; records the exploration type it was called under."""

    def __init__(self):
        super().__init__()
        self.seen = set()

    def forward(self, observation):
        self.seen.add(exploration_type())
        return torch.zeros(*observation.shape[:-1], 1)


def test_episode_returns_sums_rewards_up_to_the_first_done_by_hand():
    reward = torch.tensor([[1.0, 2.0, 3.0, 4.0], [0.5, 0.5, 0.5, 0.5]]).unsqueeze(-1)
    done = torch.tensor([[False, True, False, True], [False, False, False, False]]).unsqueeze(-1)
    rollout = TensorDict({"next": {"reward": reward, "done": done}}, batch_size=[2, 4])
    # env 0: 1 + 2 (ends at t=1; what follows is the next episode); env 1: truncated, 2.0
    assert episode_returns(rollout).tolist() == [3.0, 2.0]


def test_returns_per_mode_under_deterministic_exploration_and_fixed_mode():
    env = make_hidden_mode_env(MODES, max_episode_steps=10, seed=0)
    policy = _ZeroAction()
    module = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    out = evaluate_modes(module, env, num_episodes=2, max_steps=10)
    assert list(out) == MODES
    assert policy.seen == {ExplorationType.DETERMINISTIC}
    # balance starts upright (reward ~1 per step), swingup hanging down (reward ~0)
    assert out["cartpole-balance"] > 8.0 and out["cartpole-swingup"] < 2.0
    assert env.fixed_mode is None  # the previous (absent) fixed mode is restored


def test_evaluation_runs_through_env_rollout_so_a_primer_carries_state():
    env = make_hidden_mode_env(MODES, max_episode_steps=6, seed=0)
    env.append_transform(TensorDictPrimer(option=Unbounded(shape=(), dtype=torch.int64)))
    seen = []

    def count(option, is_init):
        seen.append(int(option))
        option = torch.where(is_init.squeeze(-1), torch.zeros_like(option), option + 1)
        return torch.zeros(1), option

    module = TensorDictModule(count, in_keys=["option", "is_init"], out_keys=["action", "option"])
    evaluate_modes(module, env, modes=["cartpole-swingup"], num_episodes=1, max_steps=6)
    # the policy's option written at t reaches it again at t+1 through the primer
    assert seen == [0, 0, 1, 2, 3, 4]


def test_evaluation_does_not_advance_the_schedule_and_restores_its_fixed_mode():
    env = make_hidden_mode_env(
        MODES, schedule=[("cartpole-balance", 50), ("cartpole-swingup", 50)], seed=0
    )
    env.rollout(5)
    env.fix_mode("cartpole-swingup")
    evaluate_modes(None, env, num_episodes=1, max_steps=5)
    assert env.base_env.schedule.frames_done == 5
    assert env.fixed_mode == 1


def test_batched_env_factory_gives_num_episodes_and_is_closed():
    envs = []

    def factory():
        envs.append(make_hidden_mode_env(MODES, num_workers=2, serial=True, seed=1))
        return envs[-1]

    out = evaluate_modes(None, factory, modes=[1], num_episodes=3, max_steps=4)
    assert list(out) == ["cartpole-swingup"]
    assert envs[0].is_closed


def test_bad_arguments_raise():
    env = make_hidden_mode_env(MODES, seed=0)
    with pytest.raises(ValueError, match="num_episodes"):
        evaluate_modes(None, env, num_episodes=0)
    with pytest.raises(ValueError, match="max_steps"):
        evaluate_modes(None, env, max_steps=0)
    with pytest.raises(
        ValueError, match=r"Unknown mode 'cartpole-spin'. Accepted: \['cartpole-balance'"
    ):
        evaluate_modes(None, env, modes=["cartpole-spin"])
