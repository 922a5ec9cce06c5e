"""One bad number must not destroy a run: non-finite transitions are refused before any buffer,
and an update whose loss or gradient is non-finite is skipped (plain updates and MER)."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import Bounded, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from tests.objectives.soc_nets import make_batch, make_loss
from tests.objectives.test_update_step import _sac, _sac_batch
from torchrl_options.data import drop_non_finite
from torchrl_options.modules import (
    make_intra_option_actor,
    make_intra_option_critic,
    make_option_value_critic,
    make_termination_head,
)
from torchrl_options.objectives import MetaExperienceReplay, SoftOptionCriticLoss, UpdateStep

pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")

KEYS = ["observation", "action", ("next", "observation"), ("next", "reward")]


def _poison(td, key, row: int = 1, value: float = float("nan")):
    td = td.clone()
    td.get(key)[row] = value
    return td


def _state(loss):
    return {k: v.clone() for k, v in loss.state_dict().items()}


@pytest.mark.parametrize("key", KEYS)
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_rows_are_dropped_and_their_keys_named(key, value):
    td = _poison(_sac_batch(b=8), key, row=3, value=value)
    kept, keys = drop_non_finite(td)
    assert keys == [key] and kept.shape == (7,)
    assert torch.equal(
        kept["observation"], torch.cat([td["observation"][:3], td["observation"][4:]])
    )
    clean, none = drop_non_finite(_sac_batch(b=8))
    assert none == [] and clean.shape == (8,)


def _soc_moe() -> SoftOptionCriticLoss:
    spec = Bounded(-1.0, 1.0, (1,))
    loss = SoftOptionCriticLoss(
        make_intra_option_actor(2, spec, 2, backbone="moe", num_experts=4, k=2, num_cells=8),
        make_intra_option_critic(2, spec, 2, num_cells=8),
        make_option_value_critic(2, 2, num_cells=8),
        make_termination_head(2, 2, num_cells=8),
        num_options=2,
        epsilon=0.1,
    )
    loss.make_value_estimator(gamma=0.9)
    return loss


@pytest.mark.parametrize("key", KEYS)
@pytest.mark.parametrize("which, value", [("sac", float("nan")), ("sac", float("inf")),
                                          ("soc", float("nan")), ("soc_moe", float("inf"))])  # fmt: skip
def test_a_non_finite_update_is_skipped_and_counted(which, value, key):
    torch.manual_seed(0)
    if which == "sac":
        loss, batch = _sac(), _sac_batch(b=16)
    else:
        if which == "soc":
            loss = make_loss(hidden=8, epsilon=0.1)
            loss.make_value_estimator(gamma=0.9)
        else:
            loss = _soc_moe()
        batch = make_batch(batch=16)
    step = UpdateStep(
        loss, torch.optim.Adam(loss.parameters(), lr=1e-2), SoftUpdate(loss, tau=0.5),
        max_grad_norm=10.0,
    )  # fmt: skip
    before = _state(loss)
    out = step(_poison(batch, key, value=value))
    assert float(out["update_skipped"]) == 1.0 and step.num_skipped == 1
    after = _state(loss)
    for name, value in before.items():  # online and target parameters untouched
        assert torch.equal(after[name], value), name
    assert all(p.grad is None for p in loss.parameters())
    out = step(batch)  # a finite batch is applied and resets the run of skips
    assert float(out["update_skipped"]) == 0.0 and step.consecutive_skipped == 0
    assert all(torch.isfinite(p).all() for p in loss.parameters())
    assert any(not torch.equal(_state(loss)[k], v) for k, v in before.items())


def _mer(loss, memory_batch):
    memory = TensorDictReplayBuffer(storage=LazyTensorStorage(64), sampler=RandomSampler())
    memory.extend(memory_batch)
    return MetaExperienceReplay(
        loss, memory, inner_lr=1e-2, across_batch_meta_lr=0.5, memory_batch_size=16,
        max_grad_norm=10.0, extend_buffer=False, current_batch_position="first",
        meta_optimizer=None,
    )  # fmt: skip


@pytest.mark.parametrize("key", KEYS)
def test_mer_skips_a_non_finite_current_batch_and_keeps_the_parameters(key):
    torch.manual_seed(0)
    loss = make_loss(hidden=8, epsilon=0.1)
    loss.make_value_estimator(gamma=0.9)
    mer = _mer(loss, make_batch(batch=32, seed=5))
    before = [p.detach().clone() for p in mer.params]
    poisoned = make_batch(batch=16)
    poisoned.get(key)[:] = float("nan")  # every row: every step on it is non-finite
    out = mer.update(poisoned)
    assert float(out["skipped_inner_steps"]) == 1.0  # the current batch's step
    assert all(torch.isfinite(p).all() for p in mer.params)
    # the memory step was applied: only the poisoned step was dropped
    assert any(not torch.equal(a, b) for a, b in zip(before, mer.params))


def test_mer_with_only_non_finite_steps_leaves_the_parameters_unchanged():
    torch.manual_seed(0)
    loss = make_loss(hidden=8, epsilon=0.1)
    loss.make_value_estimator(gamma=0.9)
    poisoned = make_batch(batch=32, seed=5)
    poisoned["next", "reward"][:] = float("nan")
    mer = _mer(loss, poisoned)  # a poisoned memory too (as if it had been stored)
    before = [p.detach().clone() for p in mer.params]
    out = mer.update(_poison(make_batch(batch=16), ("next", "reward")))
    assert float(out["update_skipped"]) == 1.0
    for a, b in zip(before, mer.params):
        assert torch.equal(a, b)
