"""CompiledPolicy: one compiled graph per exploration mode for every caller, eager's outputs.

Real dm_control cartpole, a real TorchRL Collector and real evaluation rollouts. ``backend=
"eager"`` runs dynamo's capture and guards (what decides how often a policy compiles) without
inductor's code generation; dynamo's cache entries for the compiled call are counted directly.
"""

from __future__ import annotations

import pickle

import pytest
import torch
from tensordict import TensorDict
from torch._dynamo.eval_frame import _debug_get_cache_entry_list
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs import DMControlEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_options.envs import make_option_env
from torchrl_options.modules import CompiledPolicy, make_option_agent

EAGER = {"backend": "eager"}


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def _entries() -> int:
    return len(_debug_get_cache_entry_list(CompiledPolicy._call.__code__))


def _agent(obs: int = 5, options: int = 2):
    torch.manual_seed(0)
    return make_option_agent(obs, Bounded(-1.0, 1.0, shape=(1,)), options, num_cells=16)


def _td(batch: int = 3, **extra) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        observation=torch.randn(batch, 5, generator=g),
        option=torch.tensor([0, 1, 0][:batch]),
        is_init=torch.tensor([[True], [False], [True]][:batch]),
        batch_size=[batch],
        **extra,
    )


def test_outputs_are_the_eager_policys_and_extra_keys_are_kept():
    agent = _agent()
    compiled = CompiledPolicy(agent.policy, compile=EAGER)
    assert compiled.in_keys == agent.policy.in_keys
    assert compiled.out_keys == agent.policy.out_keys
    assert compiled.spec is agent.policy.spec
    for mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        with set_exploration_type(mode), torch.no_grad():
            torch.manual_seed(2)
            eager = agent.policy(_td())
            torch.manual_seed(2)
            td = _td(index=torch.arange(3))
            out = compiled(td)
        assert out is td and torch.equal(td["index"], torch.arange(3))  # in place, kept
        for key in agent.policy.out_keys:
            torch.testing.assert_close(out[key], eager[key])
    assert _entries() == 2  # one graph per exploration mode


def test_one_graph_for_collection_and_one_for_evaluation():
    # TorchRL's Collector(compile_policy=...) compiles on its carrier, whose keys change over
    # the first steps: 4 graphs of this policy in the default recipe. CompiledPolicy: 1 + 1.
    env = make_option_env(DMControlEnv("cartpole", "balance"), 2, max_steps=8)
    agent = _agent()
    policy = CompiledPolicy(agent.policy, compile=EAGER)
    collector = Collector(env, policy, frames_per_batch=10, total_frames=30)
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 3 and batches[-1]["action"].abs().max() <= 1.0
    assert not collector.compiled_policy  # torchrl's own switch stays off
    assert _entries() == 1
    eval_env = make_option_env(DMControlEnv("cartpole", "balance"), 2, max_steps=8)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(2):
            rollout = eval_env.rollout(8, policy)
    assert rollout.shape == (8,)
    assert _entries() == 2


def test_pickles_before_and_after_its_first_call():
    agent = _agent()
    policy = CompiledPolicy(agent.policy, compile=EAGER)
    with torch.no_grad():
        policy(_td())
    assert policy._compiled is not None
    copy = pickle.loads(pickle.dumps(policy))  # a multi-process collector's worker gets this
    assert copy._compiled is None and policy._compiled is not None
    state, copied = policy.state_dict(), copy.state_dict()
    assert list(copied) == list(state) and all(k.startswith("policy.") for k in state)
    for key, value in state.items():
        torch.testing.assert_close(copied[key], value)
    with torch.no_grad():
        assert copy(_td())["action"].shape == (3, 1)


def test_parameters_are_the_policys():
    agent = _agent()
    policy = CompiledPolicy(agent.policy, compile=EAGER)
    assert [p for p in policy.parameters()] == [p for p in agent.policy.parameters()]


def test_bad_arguments_are_refused():
    agent = _agent()
    with pytest.raises(TypeError, match="policy must be a tensordict.nn.TensorDictModuleBase"):
        CompiledPolicy(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="compile=False"):
        CompiledPolicy(agent.policy, compile=False)
    with pytest.raises(ValueError, match="compile must be a bool or a dict"):
        CompiledPolicy(agent.policy, compile="yes")
