"""ForeachSoftUpdate: TorchRL's SoftUpdate values, bit for bit, in one foreach call."""

from __future__ import annotations

import copy

import pytest
import torch
from torchrl.objectives import SoftUpdate

from tests.objectives.soc_nets import make_loss
from tests.objectives.test_update_step import _sac, target_network_state
from torchrl_options.objectives import ForeachSoftUpdate


def _perturb(loss, seed: int) -> None:
    # the online parameters move (as an optimizer would); the targets stay where they were
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in loss.parameters():
            param.add_(0.1 * torch.randn(param.shape, generator=g))


@pytest.mark.parametrize("make", [lambda: make_loss(hidden=8), lambda: _sac(width=8)])
def test_moves_every_target_as_torchrl_soft_update_does_bit_for_bit(make):
    torch.manual_seed(0)
    reference = make()
    loss = copy.deepcopy(reference)
    updaters = SoftUpdate(reference, tau=0.3), ForeachSoftUpdate(loss, tau=0.3)
    before = target_network_state(loss)
    assert before  # the losses have target networks
    for seed in range(3):
        for each, updater in zip((reference, loss), updaters):
            _perturb(each, seed)
            updater.step()
    moved, expected = target_network_state(loss), target_network_state(reference)
    assert moved.keys() == expected.keys() == before.keys()
    for key, value in moved.items():
        assert torch.equal(value, expected[key]), key
        assert not torch.equal(value, before[key]), key  # every target tensor moved


def test_one_step_is_the_polyak_average_by_hand():
    torch.manual_seed(0)
    loss = make_loss()
    updater = ForeachSoftUpdate(loss, eps=0.75)  # tau = 0.25
    target = loss.target_inter_qvalue_network_params
    source = loss.inter_qvalue_network_params
    key = next(iter(source.keys(True, True)))
    _perturb(loss, 0)
    old, online = target.get(key).clone(), source.get(key).detach().clone()
    updater.step()
    torch.testing.assert_close(target.get(key), old + 0.25 * (online - old))


def test_refuses_to_step_before_init_and_targets_in_a_graph():
    loss = make_loss()
    updater = ForeachSoftUpdate(loss, tau=0.1)
    updater.initialized = False
    with pytest.raises(
        RuntimeError, match=r"must be initialized \(`ForeachSoftUpdate.init_\(\)`\)"
    ):
        updater.step()
    updater.initialized = True
    target = loss.target_inter_qvalue_network_params
    key = next(iter(target.keys(True, True)))
    target.get(key).requires_grad_(True)
    with pytest.raises(RuntimeError, match="the target parameter is part of a graph"):
        updater.step()
