"""Tests for ReservoirWriter: Algorithm R through real TorchRL buffers and storages."""

from __future__ import annotations

import copy

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.data import (
    LazyTensorStorage,
    RandomSampler,
    ReplayBuffer,
    TensorDictReplayBuffer,
)

from torchrl_options.data import ReservoirWriter


def _td_buffer(capacity: int, seed: int = 0) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity),
        writer=ReservoirWriter(seed=seed),
        sampler=RandomSampler(),
    )


def _items(start: int, stop: int) -> TensorDict:
    return TensorDict({"item": torch.arange(start, stop)}, [stop - start])


def _stored(rb: ReplayBuffer) -> torch.Tensor:
    return rb[:]["item"] if isinstance(rb, TensorDictReplayBuffer) else rb[:]


def _reference_algorithm_r(
    slots_before: list[int], num_seen: int, capacity: int, uniforms: torch.Tensor, items
) -> list[int]:
    """Item-by-item Algorithm R consuming the same uniforms as the writer."""
    memory = list(slots_before)
    for offset, (u, item) in enumerate(zip(uniforms.tolist(), items)):
        t = num_seen + offset
        if t < capacity:
            memory.append(item)
        else:
            j = int(u * (t + 1))
            if j < capacity:
                memory[j] = item
    return memory


def test_inclusion_frequency_is_uniform_over_10000_items_in_100_slots():
    capacity, stream, runs, batch = 100, 10_000, 500, 1000
    counts = torch.zeros(stream)
    for run in range(runs):
        rb = ReplayBuffer(storage=LazyTensorStorage(capacity), writer=ReservoirWriter(seed=run))
        for start in range(0, stream, batch):
            rb.extend(torch.arange(start, start + batch))
        stored = rb[:]
        assert stored.unique().numel() == capacity
        counts[stored] += 1
    expected = runs * capacity / stream  # 5 per item
    _, p_item = stats.chisquare(counts.numpy(), f_exp=[expected] * stream)
    # Binned by stream position: powerful against any old-vs-new bias.
    binned = counts.view(100, -1).sum(1).numpy()
    _, p_time = stats.chisquare(binned)
    assert p_item > 1e-3, p_item
    assert p_time > 1e-3, p_time
    # The test can fail: a FIFO buffer keeps only the last 100 items.
    fifo = torch.zeros(stream)
    fifo[-capacity:] = runs
    assert stats.chisquare(fifo.view(100, -1).sum(1).numpy())[1] < 1e-10


def test_batched_extend_equals_item_by_item_algorithm_r():
    capacity = 8
    rb = ReplayBuffer(storage=LazyTensorStorage(capacity), writer=ReservoirWriter(seed=3))
    memory: list[int] = []
    num_seen = 0
    for start, stop in [(0, 5), (5, 40), (40, 41), (41, 500)]:
        generator = copy.deepcopy(rb.writer._generator())
        uniforms = torch.rand(stop - start, dtype=torch.float64, generator=generator)
        memory = _reference_algorithm_r(
            memory, num_seen, capacity, uniforms, list(range(start, stop))
        )
        num_seen = stop
        rb.extend(torch.arange(start, stop))
        assert rb[:].tolist() == memory
    assert rb.writer.num_seen == rb.write_count == 500


def test_one_batched_extend_never_writes_a_slot_twice():
    capacity = 4
    rb = _td_buffer(capacity, seed=1)
    rb.extend(_items(0, 50))
    data = _items(50, 2050)  # 2000 items into 4 slots: many draws of each slot
    index = rb.extend(data)
    written = index[index >= 0]
    assert written.numel() == written.unique().numel()
    assert 1 <= written.numel() <= capacity
    # The stored item of each written slot is the one the returned index names.
    for slot in written.tolist():
        position = (index == slot).nonzero().item()
        assert _stored(rb)[slot] == data["item"][position]
        assert rb[slot]["index"] == slot


def test_fill_phase_writes_slots_in_order_and_keeps_everything():
    rb = _td_buffer(10)
    index = rb.extend(_items(0, 7))
    assert index.tolist() == list(range(7))
    assert rb.add(TensorDict({"item": torch.tensor(7)}, [])) == 7
    assert len(rb) == 8
    assert sorted(_stored(rb).tolist()) == list(range(8))


def test_state_dict_round_trip_continues_identically():
    rb = _td_buffer(16, seed=5)
    for start in range(0, 300, 30):
        rb.extend(_items(start, start + 30))
    state = copy.deepcopy(rb.state_dict())
    assert state["_writer"]["num_seen"] == 300

    restored = _td_buffer(16, seed=1234)  # another seed: the state must win
    restored.extend(_items(0, 3))
    restored.load_state_dict(state)
    assert restored.writer.num_seen == 300
    for start in range(300, 900, 30):
        index_a = rb.extend(_items(start, start + 30))
        index_b = restored.extend(_items(start, start + 30))
        assert torch.equal(index_a, index_b)
        assert torch.equal(_stored(rb), _stored(restored))
    # ...and the continuation depends on the restored RNG state, not only on num_seen.
    other = _td_buffer(16, seed=6)
    for start in range(0, 900, 30):
        other.extend(_items(start, start + 30))
    assert not torch.equal(_stored(other), _stored(rb))


def test_dumps_loads_round_trip_continues_identically(tmp_path):
    rb = _td_buffer(16, seed=2)
    rb.extend(_items(0, 100))
    rb.dumps(tmp_path / "rb")
    restored = _td_buffer(16, seed=99)
    restored.loads(tmp_path / "rb")
    for start in range(100, 400, 50):
        rb.extend(_items(start, start + 50))
        restored.extend(_items(start, start + 50))
    assert torch.equal(_stored(rb), _stored(restored))


def test_same_seed_same_reservoir_different_seed_different_reservoir():
    def fill(seed: int) -> torch.Tensor:
        rb = _td_buffer(20, seed=seed)
        for start in range(0, 1000, 100):
            rb.extend(_items(start, start + 100))
        return _stored(rb)

    assert torch.equal(fill(0), fill(0))
    assert not torch.equal(fill(0), fill(1))


def test_empty_restarts_the_stream():
    rb = _td_buffer(5)
    rb.extend(_items(0, 50))
    rb.empty()
    assert rb.writer.num_seen == 0 and len(rb) == 0
    assert rb.extend(_items(0, 5)).tolist() == list(range(5))


def test_bad_arguments_raise_naming_them():
    with pytest.raises(TypeError, match="seed"):
        ReservoirWriter(seed=0.5)
    with pytest.raises(ValueError, match="ndim"):
        rb = ReplayBuffer(storage=LazyTensorStorage(10, ndim=2), writer=ReservoirWriter())
        rb.extend(torch.zeros(2, 3))


# ---------------------------------------------------------------------------- per-task balance
def _task_items(start: int, stop: int, task: int) -> TensorDict:
    n = stop - start
    return TensorDict({"item": torch.arange(start, stop), "task": torch.full((n,), task)}, [n])


def _stream_two_tasks(rb, lengths=(9000, 1000), batch=500) -> None:
    start = 0
    for task, length in enumerate(lengths):
        for offset in range(0, length, batch):
            rb.extend(_task_items(start + offset, start + offset + batch, task))
        start += length


def test_balanced_reservoir_gives_unequal_tasks_equal_shares():
    balanced = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), writer=ReservoirWriter(seed=0, balance_key="task")
    )
    plain = _td_buffer(100)
    _stream_two_tasks(balanced)
    _stream_two_tasks(plain)
    assert torch.bincount(balanced[:]["task"], minlength=2).tolist() == [50, 50]
    assert torch.bincount(plain[:]["task"], minlength=2)[1] < 25  # ~10 expected
    assert balanced.writer.num_seen == 10_000
    assert balanced[:]["item"].unique().numel() == 100


def test_balanced_reservoir_keeps_a_uniform_sample_within_each_task():
    runs, capacity, lengths = 60, 40, (1000, 200)
    counts = torch.zeros(sum(lengths))
    for run in range(runs):
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(capacity),
            writer=ReservoirWriter(seed=run, balance_key="task"),
        )
        _stream_two_tasks(rb, lengths, batch=100)
        counts[rb[:]["item"]] += 1
    first_task = counts[: lengths[0]].view(10, -1).sum(1).numpy()
    second_task = counts[lengths[0] :].view(10, -1).sum(1).numpy()
    assert first_task.sum() == second_task.sum() == runs * capacity / 2
    assert stats.chisquare(first_task)[1] > 1e-3
    assert stats.chisquare(second_task)[1] > 1e-3


def test_balanced_state_dict_round_trip_continues_identically():
    def make(seed):
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(30), writer=ReservoirWriter(seed=seed, balance_key="task")
        )

    rb = make(0)
    for start in range(0, 600, 60):
        rb.extend(_task_items(start, start + 60, task=start // 200))
    restored = make(1)
    restored.load_state_dict(copy.deepcopy(rb.state_dict()))
    for start in range(600, 1200, 60):
        task = torch.tensor(start // 150 % 3)
        index_a = rb.extend(_task_items(start, start + 60, task=task))
        index_b = restored.extend(_task_items(start, start + 60, task=task))
        assert torch.equal(index_a, index_b)
    assert torch.equal(_stored(rb), _stored(restored))


def test_balance_key_bad_type_and_non_tensordict_data_raise():
    with pytest.raises(TypeError, match="balance_key"):
        ReservoirWriter(balance_key=3)
    rb = ReplayBuffer(storage=LazyTensorStorage(5), writer=ReservoirWriter(balance_key="task"))
    with pytest.raises(TypeError, match="TensorDict"):
        rb.extend(torch.arange(3))


@pytest.mark.parametrize(
    "data, error, match",
    [
        (
            TensorDict({"item": torch.arange(3)}, [3]),
            KeyError,
            r"balance_key='task' is not in the written data \(keys: \['item'\]\)",
        ),
        (
            TensorDict({"task": torch.tensor([0.5, 1.0, 2.0])}, [3]),
            ValueError,
            r"labels must be integers >= 0 \(task ids\), got dtype=torch.float32",
        ),
        (
            TensorDict({"task": torch.tensor([0, -1, 1])}, [3]),
            ValueError,
            r"labels must be integers >= 0 \(task ids\), got -1",
        ),
    ],
    ids=["absent-key", "float-labels", "negative-labels"],
)
def test_bad_balance_labels_are_refused_naming_balance_key(data, error, match):
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(5), writer=ReservoirWriter(seed=0, balance_key="task")
    )
    with pytest.raises(error, match=match):
        rb.extend(data)
    with pytest.raises(error, match=match):
        rb.add(data[1])
    assert len(rb) == 0 and rb.writer.num_seen == 0  # nothing was written or counted


@pytest.mark.parametrize("balance_key", [None, "task"])
def test_writer_without_storage_says_so(balance_key):
    writer = ReservoirWriter(seed=0, balance_key=balance_key)
    data = TensorDict({"task": torch.zeros(3, dtype=torch.long)}, [3])
    with pytest.raises(RuntimeError, match="ReservoirWriter has no storage"):
        writer.extend(data)
    with pytest.raises(RuntimeError, match="ReservoirWriter has no storage"):
        writer.add(data[0])
