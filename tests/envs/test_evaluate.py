"""Tests of evaluate_modes (deterministic per-mode returns) and episode_returns."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_options.envs import (
    episode_returns,
    evaluate_modes,
    make_hidden_mode_env,
    make_option_primer,
)
from torchrl_options.modules import make_option_agent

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


N_OPTIONS = 3


def _option_env(seed=0, max_episode_steps=20):
    env = make_hidden_mode_env(MODES, max_episode_steps=max_episode_steps, seed=seed)
    env.append_transform(make_option_primer(N_OPTIONS))
    return env


def _moe_agent(env):
    """Option agent whose actor is a noisy top-k MoE (gate noise on in train mode)."""
    torch.manual_seed(0)
    return make_option_agent(
        env.observation_spec["observation"],
        env.action_spec,
        N_OPTIONS,
        actor_backbone="moe",
        num_experts=8,
        k=2,
        num_cells=16,
        noisy_gating=True,
        env=env,
    )


def _flags(module):
    return {name: m.training for name, m in module.named_modules()}


def test_noisy_gated_moe_agent_evaluates_identically_on_identically_seeded_envs():
    agent = _moe_agent(_option_env())
    policy = agent.policy
    policy.train()  # as during collection: the noisy gate adds noise in train mode
    seen = []

    def record(module, args, out):
        seen.append(
            (
                out["option"].clone(),
                out["option_value"].argmax(-1),
                out["is_init"].reshape(out["option"].shape) | out["option_terminated"],
            )
        )

    handle = policy.selector.register_forward_hook(record)
    try:
        first = evaluate_modes(policy, _option_env(), num_episodes=2, max_steps=20)
        second = evaluate_modes(policy, _option_env(), num_episodes=2, max_steps=20)
    finally:
        handle.remove()
    assert first == second  # bit for bit: clean gate, greedy option, mean action
    # the option is (re-)selected greedily at an episode start or a termination, never at random
    reselected = [(opt[sel], greedy[sel]) for opt, greedy, sel in seen if sel.any()]
    assert reselected and all(torch.equal(opt, greedy) for opt, greedy in reselected)


@pytest.mark.parametrize("start", ["train", "eval", "mixed"])
def test_evaluation_runs_in_eval_mode_and_restores_every_training_flag(start):
    agent = _moe_agent(_option_env(max_episode_steps=5))
    policy = agent.policy
    policy.train(start == "train")
    if start == "mixed":  # each submodule gets its own flag back, not the root's
        policy.actor.eval()
        policy.termination.module.train()
    before = _flags(policy)
    during = []
    handle = policy.actor.register_forward_hook(lambda m, a, o: during.append(_flags(policy)))
    try:
        evaluate_modes(policy, _option_env(max_episode_steps=5), num_episodes=1, max_steps=5)
    finally:
        handle.remove()
    assert during and all(not any(flags.values()) for flags in during), during[0]
    assert _flags(policy) == before


def test_training_flags_are_restored_when_the_evaluation_raises():
    class _Broken(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.inner = torch.nn.Linear(1, 1)
            self.inner.eval()

        def forward(self, observation):
            raise RuntimeError("broken policy")

    policy = TensorDictModule(_Broken(), in_keys=["observation"], out_keys=["action"])
    policy.train()
    policy.module.inner.eval()
    before = _flags(policy)
    env = make_hidden_mode_env(MODES, max_episode_steps=5, seed=0)
    with pytest.raises(RuntimeError, match="broken policy"):
        evaluate_modes(policy, env, num_episodes=1, max_steps=5)
    assert _flags(policy) == before and policy.training and not policy.module.inner.training
    assert env.fixed_mode is None
