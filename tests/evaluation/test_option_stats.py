"""Option statistics from collected batches, hand-computed."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_options.evaluation import (
    expert_usage_per_option,
    mean_option_duration,
    option_log_dict,
    option_termination_rate,
    option_usage,
)
from torchrl_options.modules import make_intra_option_actor


def _batch():
    # 2 envs x 5 steps. env 0: runs [0,1,2] [3,4] (terminated at 3); env 1: [0] [1,2,3,4] (reset at 1)
    return TensorDict(
        option=torch.tensor([[1, 1, 1, 0, 0], [2, 3, 3, 3, 3]]),
        option_terminated=torch.tensor([[0, 0, 0, 1, 0], [0, 0, 0, 0, 0]]).bool(),
        is_init=torch.tensor([[1, 0, 0, 0, 0], [0, 1, 0, 0, 0]]).bool().unsqueeze(-1),
        batch_size=[2, 5],
    )


def test_option_usage_histogram():
    usage = option_usage(_batch(), 4)
    torch.testing.assert_close(usage, torch.tensor([2.0, 3.0, 1.0, 4.0]) / 10)


def test_termination_rate_over_non_initial_steps():
    # 8 non-initial steps, 1 termination
    assert option_termination_rate(_batch()) == pytest.approx(1 / 8)


def test_mean_duration_counts_runs_started_by_termination_reset_or_batch_start():
    # runs: 3, 2, 1, 4 -> 10 frames / 4 runs
    assert mean_option_duration(_batch()) == pytest.approx(2.5)
    flat = _batch().reshape(-1)  # one trajectory of 10 frames, starts at 0, 3, 6 -> 3 runs
    assert mean_option_duration(flat) == pytest.approx(10 / 3)


def test_option_log_dict_keys():
    out = option_log_dict(_batch(), 4, prefix="opt/")
    assert out["opt/usage_3"] == pytest.approx(0.4)
    assert out["opt/mean_duration"] == pytest.approx(2.5)
    assert set(out) == {f"opt/usage_{w}" for w in range(4)} | {
        "opt/termination_rate",
        "opt/mean_duration",
    }


def test_expert_usage_per_option_follows_each_options_gate():
    actor = make_intra_option_actor(
        5, Bounded(-1.0, 1.0, shape=(1,)), 2, num_experts=4, k=1, num_cells=8
    )
    actor.eval()
    gate = actor.module[0].module.backbone.moe.gate
    with (
        torch.no_grad()
    ):  # option 0 always picks expert 1, option 1 expert 3 (bias through a constant input)
        gate.weight.zero_()
        gate.weight[0, 0, 1] = 10.0
        gate.weight[1, 0, 3] = 10.0
    obs = torch.randn(20, 5)
    obs[:, 0] = 1.0
    td = TensorDict(observation=obs, option=torch.tensor([0] * 5 + [1] * 15), batch_size=[20])
    (usage,) = expert_usage_per_option(actor, td).values()
    torch.testing.assert_close(usage, torch.tensor([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]))
    assert "action" not in td.keys()  # the batch itself is not modified
