"""Reservoir sampling (Vitter's Algorithm R) as a TorchRL replay-buffer ``Writer``.

Meta-Experience Replay (Riemer et al. 2019, paper §2 and eq. 18) keeps a memory that is a
uniform sample of *everything seen so far*, so that tasks which never come back stay
represented. A FIFO (round-robin) buffer forgets old tasks; a reservoir does not.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import is_tensor_collection
from tensordict.utils import NestedKey, expand_as_right, is_tensorclass
from torch.utils._pytree import tree_leaves, tree_map
from torchrl.data.replay_buffers.storages import Storage
from torchrl.data.replay_buffers.writers import Writer

__all__ = ["ReservoirWriter"]


def _batch_size(data: Any) -> int:
    if is_tensor_collection(data) or isinstance(data, torch.Tensor | list):
        return len(data)
    return len(tree_leaves(data)[0])


def _select(data: Any, positions: torch.Tensor) -> Any:
    if is_tensor_collection(data) or isinstance(data, torch.Tensor):
        return data[positions]
    if isinstance(data, list):
        return [data[i] for i in positions.tolist()]
    return tree_map(lambda leaf: leaf[positions], data)


class _ClassBalance:
    """Bookkeeping of class-balanced reservoir sampling (CBRS, Chrysakis & Moens 2020).

    ``slots[c]`` lists the storage slots holding class ``c`` (order matters for the random
    choice, so it is what the state dict saves); ``full`` holds the classes that are or
    have been the largest in memory; ``seen[c]`` counts the class-``c`` items offered.
    """

    def __init__(self) -> None:
        self.seen: dict[int, int] = {}
        self.slots: dict[int, list[int]] = {}
        self.full: set[int] = set()
        self._owner: dict[int, tuple[int, int]] = {}  # slot -> (class, position in list)

    def _assign(self, slot: int, label: int) -> None:
        if slot in self._owner:  # swap-remove from the previous class's list: O(1)
            old, position = self._owner[slot]
            members = self.slots[old]
            last = members.pop()
            if last != slot:
                members[position] = last
                self._owner[last] = (old, position)
        members = self.slots.setdefault(label, [])
        self._owner[slot] = (label, len(members))
        members.append(slot)

    def _update_full(self) -> None:
        largest = max(len(members) for members in self.slots.values())
        self.full.update(c for c, members in self.slots.items() if len(members) == largest)

    def draw(self, labels: list[int], first: int, capacity: int, uniforms: list) -> list[int]:
        """Slots (``-1`` = dropped) for items labelled ``labels``, the first of which is the
        ``first``-th item of the stream; two uniforms per item."""
        out = []
        for offset, (label, (u_accept, u_slot)) in enumerate(zip(labels, uniforms)):
            self.seen[label] = self.seen.get(label, 0) + 1
            slot = -1
            if first + offset < capacity:  # filling: everything is kept
                slot = first + offset
            elif label not in self.full:  # replace a random instance of a largest class
                largest = max(len(members) for members in self.slots.values())
                candidates = [c for c in sorted(self.slots) if len(self.slots[c]) == largest]
                pick = min(int(u_slot * largest * len(candidates)), largest * len(candidates) - 1)
                slot = self.slots[candidates[pick // largest]][pick % largest]
            else:  # a full class replaces its own instances with probability m_c / n_c
                members = self.slots[label]
                if u_accept * self.seen[label] < len(members):
                    slot = members[min(int(u_slot * len(members)), len(members) - 1)]
            if slot >= 0:
                self._assign(slot, label)
                self._update_full()
            out.append(slot)
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            "seen": dict(self.seen),
            "slots": {c: list(m) for c, m in self.slots.items()},
            "full": sorted(self.full),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.seen = {int(c): int(n) for c, n in state["seen"].items()}
        self.slots = {int(c): [int(s) for s in m] for c, m in state["slots"].items()}
        self.full = {int(c) for c in state["full"]}
        self._owner = {
            slot: (c, position) for c, m in self.slots.items() for position, slot in enumerate(m)
        }


class ReservoirWriter(Writer):
    """A replay-buffer writer that keeps a uniform random sample of the whole stream.

    Implements Algorithm R (Vitter 1985), as used by Meta-Experience Replay (Riemer et al.
    2019): the ``t``-th item of the stream (0-based) goes to slot ``t`` while the storage is
    not full; afterwards it draws ``j ~ U{0, ..., t}`` and replaces slot ``j`` if
    ``j < capacity``, else it is dropped. After ``n`` items every item is in the storage
    with probability ``capacity / n``.

    A batched :meth:`extend` is exactly equivalent to calling :meth:`add` item by item: when
    several items of one call draw the same slot, only the last one (the one that would have
    survived the sequential algorithm) is written, so a single ``extend`` never writes a slot
    twice (duplicate indices in one indexed write have no defined winner in PyTorch).

    The returned index has one entry per input item: its slot, or ``-1`` for an item that
    was not stored (same convention as :class:`~torchrl.data.TensorDictMaxValueWriter`).

    Args:
        seed (int, optional): seed of the writer's own :class:`torch.Generator`. If ``None``
            a seed is drawn from torch's global generator at construction, so
            ``torch.manual_seed`` makes runs reproducible. A replay buffer built with
            ``generator=...`` (or :meth:`~torchrl.data.ReplayBuffer.set_rng`) hands the
            writer that generator instead, as for every TorchRL writer.

    Keyword Args:
        balance_key (NestedKey, optional): per-task balance. If set (e.g. ``"mode"`` or a
            task id key), each item's label is read from this key and the writer runs
            class-balanced reservoir sampling (CBRS, Chrysakis & Moens 2020) instead of
            Algorithm R: while a task is not (and never was) the largest in memory its items
            replace a random item of the largest task; otherwise an item of task ``c``
            replaces a random stored item of its own task with probability ``m_c / n_c``
            (stored / seen). Tasks of unequal length end up with equal shares, and the items
            kept of each task are a uniform sample of that task's stream. Needs TensorDict
            data; runs a Python loop over the items of each ``extend`` once memory is full.
            Labels must be integer (or bool) ids >= 0: a missing key raises ``KeyError``,
            float or negative labels ``ValueError``. Defaults to ``None`` (plain Algorithm R).

    Attributes:
        num_seen (int): number of items offered to the reservoir so far (``n`` in
            Algorithm R). ``rb.write_count`` reports the same number.

    .. note:: Only storages with one dimension (transitions, or whole trajectories stored
        one per slot) are supported; a storage with ``ndim > 1`` is refused when the buffer
        registers it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
        >>> from torchrl_options.data import ReservoirWriter
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(100),
        ...     writer=ReservoirWriter(seed=0),
        ...     sampler=RandomSampler(),
        ... )
        >>> for start in range(0, 1000, 250):
        ...     index = rb.extend(TensorDict({"obs": torch.arange(start, start + 250)}, [250]))
        >>> len(rb), rb.writer.num_seen
        (100, 1000)
        >>> bool((rb[:]["obs"] >= 250).any())  # old and new items are both kept
        True
        >>> rb.sample(8).shape
        torch.Size([8])
        >>> # per-task balance: 90 items of task 0, then 10 of task 1, share the memory equally
        >>> balanced = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(10), writer=ReservoirWriter(seed=0, balance_key="task"))
        >>> _ = balanced.extend(TensorDict({"task": torch.zeros(90, dtype=torch.long)}, [90]))
        >>> _ = balanced.extend(TensorDict({"task": torch.ones(10, dtype=torch.long)}, [10]))
        >>> balanced[:]["task"].bincount().tolist()
        [5, 5]
    """

    def __init__(self, seed: int | None = None, *, balance_key: NestedKey | None = None) -> None:
        super().__init__(compilable=False)
        if seed is not None and not isinstance(seed, int):
            raise TypeError(f"seed must be an int or None, got {type(seed).__name__}.")
        if balance_key is not None and not isinstance(balance_key, str | tuple):
            raise TypeError(
                f"balance_key must be a (nested) TensorDict key or None, got {balance_key!r}."
            )
        self.balance_key = balance_key
        self._balance = _ClassBalance() if balance_key is not None else None
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()).item())
        self._seed = seed
        self._rng = torch.Generator().manual_seed(seed)
        self._num_seen = 0
        self._num_stored_writes = 0

    # ------------------------------------------------------------------ bookkeeping
    @property
    def num_seen(self) -> int:
        return self._num_seen

    @property
    def _write_count(self) -> int:
        # ``ReplayBuffer.write_count`` reads this: for a reservoir the meaningful count
        # is the number of items offered, not the number of slots written.
        return self._num_seen

    @_write_count.setter
    def _write_count(self, value: int) -> None:
        self._num_seen = int(value)

    def _generator(self) -> torch.Generator:
        if self._rng is None:  # dropped by ``Writer.__getstate__`` (pickling)
            self._rng = torch.Generator().manual_seed(self._seed + self._num_seen)
        return self._rng

    def register_storage(self, storage: Storage) -> None:
        if storage.ndim > 1:
            raise ValueError(
                "ReservoirWriter needs a storage with ndim=1 (one transition or one "
                f"trajectory per slot); got a storage with ndim={storage.ndim}."
            )
        super().register_storage(storage)

    def _capacity(self, data: Any, batched: bool) -> int:
        if batched:
            return self._storage._max_size_along_dim0(batched_data=data)
        return self._storage._max_size_along_dim0(single_data=data)

    # ------------------------------------------------------------------ Algorithm R
    def _draw_slots(self, batch_size: int, capacity: int) -> torch.Tensor:
        """Algorithm R slots for the next ``batch_size`` stream items, ``-1`` = dropped."""
        stream_index = torch.arange(
            self._num_seen, self._num_seen + batch_size, dtype=torch.float64
        )
        # j ~ U{0..t}: floor(u * (t + 1)) with u in [0, 1); float64 is exact far beyond
        # any realistic stream length (2**53).
        uniform = torch.rand(batch_size, dtype=torch.float64, generator=self._generator())
        drawn = (uniform * (stream_index + 1)).floor().long()
        filling = stream_index < capacity
        slots = torch.where(filling, stream_index.long(), drawn)
        slots = torch.where(slots < capacity, slots, torch.full_like(slots, -1))
        return self._keep_last_per_slot(slots, capacity)

    @staticmethod
    def _keep_last_per_slot(slots: torch.Tensor, capacity: int) -> torch.Tensor:
        """Keeps the last item per slot: the one the sequential algorithm leaves there."""
        kept = slots >= 0
        if kept.any():
            positions = torch.arange(slots.numel())
            last = torch.full((capacity,), -1, dtype=torch.long)
            last.scatter_reduce_(0, slots[kept], positions[kept], reduce="amax")
            overwritten = kept.clone()
            overwritten[kept] = last[slots[kept]] != positions[kept]
            slots = torch.where(overwritten, torch.full_like(slots, -1), slots)
        return slots

    def _labels(self, data: Any, batched: bool) -> list[int]:
        if not is_tensor_collection(data):
            raise TypeError(
                f"ReservoirWriter(balance_key={self.balance_key!r}) needs TensorDict data, "
                f"got {type(data).__name__}."
            )
        labels = data.get(self.balance_key, None)
        if labels is None:
            raise KeyError(
                f"balance_key={self.balance_key!r} is not in the written data "
                f"(keys: {list(data.keys(True, True))})."
            )
        if labels.dtype.is_floating_point or labels.dtype.is_complex:
            raise ValueError(
                f"balance_key={self.balance_key!r} labels must be integers >= 0 (task ids), "
                f"got dtype={labels.dtype}."
            )
        if labels.numel() and int(labels.min()) < 0:
            raise ValueError(
                f"balance_key={self.balance_key!r} labels must be integers >= 0 (task ids), "
                f"got {int(labels.min())}."
            )
        labels = labels.reshape(-1) if not batched else labels.reshape(labels.shape[0], -1)
        # one label per stored item (a trajectory stored in one slot carries its first step's)
        return labels.reshape(-1)[:1].tolist() if not batched else labels[:, 0].tolist()

    def _slots(self, data: Any, batch_size: int, batched: bool) -> torch.Tensor:
        if self._storage is None:
            raise RuntimeError(
                f"{type(self).__name__} has no storage: use it in a replay buffer "
                "(ReplayBuffer(storage=..., writer=ReservoirWriter(...))) or call "
                "writer.register_storage(storage) before add/extend."
            )
        capacity = self._capacity(data, batched=batched)
        if self._balance is None:
            return self._draw_slots(batch_size, capacity)
        labels = [int(label) for label in self._labels(data, batched)]
        uniforms = torch.rand(batch_size, 2, dtype=torch.float64, generator=self._generator())
        slots = self._balance.draw(labels, self._num_seen, capacity, uniforms.tolist())
        return self._keep_last_per_slot(torch.tensor(slots, dtype=torch.long), capacity)

    def add(self, data: Any) -> int:
        """Offers one item to the reservoir; returns its slot or ``-1`` if it was dropped."""
        slot = int(self._slots(data, 1, batched=False)[0])
        self._num_seen += 1
        if slot < 0:
            return -1
        if is_tensor_collection(data) and not is_tensorclass(data):
            data.set("index", torch.as_tensor(slot, dtype=torch.long, device=data.device))
        self._storage.set(slot, data)
        self._num_stored_writes += 1
        self._mark_update_entities(slot)
        return slot

    def extend(self, data: Sequence) -> torch.Tensor:
        """Offers a batch of items (dim 0) to the reservoir, exactly as ``add`` one by one.

        Returns:
            ``int64`` tensor of shape ``[batch]``: the slot of each item, ``-1`` where an item
            was not stored.
        """
        batch_size = _batch_size(data)
        if batch_size == 0:
            raise RuntimeError(f"Expected at least one element in extend. Got {data=}")
        slots = self._slots(data, batch_size, batched=True)
        self._num_seen += batch_size
        device = getattr(data, "device", None) or torch.device("cpu")
        slots = slots.to(device)
        if is_tensor_collection(data) and not is_tensorclass(data):
            data.set("index", expand_as_right(slots, data))
        kept = (slots >= 0).nonzero().squeeze(-1)
        if kept.numel():
            write_index = slots[kept]
            self._storage.set(write_index, _select(data, kept))
            self._num_stored_writes += kept.numel()
            self._mark_update_entities(write_index)
        return slots

    def _mark_update_entities(self, index: int | torch.Tensor) -> None:
        for entity in self._storage._attached_entities_iter():
            entity.mark_update(index)

    def _empty(self, empty_write_count: bool = True) -> None:
        # The storage is emptied by the buffer; the stream restarts from item 0 either way
        # (a reservoir that is empty but believes it has seen n items would never refill).
        self._num_seen = 0
        self._num_stored_writes = 0
        if self._balance is not None:
            self._balance = _ClassBalance()

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        return {
            "num_seen": self._num_seen,
            "num_stored_writes": self._num_stored_writes,
            "seed": self._seed,
            "rng_state": self._generator().get_state().clone(),
            "balance": None if self._balance is None else self._balance.state_dict(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._num_seen = int(state_dict["num_seen"])
        self._num_stored_writes = int(state_dict.get("num_stored_writes", 0))
        self._seed = int(state_dict.get("seed", self._seed))
        self._generator().set_state(state_dict["rng_state"].clone())
        if self._balance is not None:
            self._balance.load_state_dict(state_dict["balance"])

    def dumps(self, path: str | Path) -> None:
        path = Path(path).absolute()
        path.mkdir(exist_ok=True, parents=True)
        with open(path / "metadata.json", "w") as file:
            json.dump(
                {
                    "num_seen": self._num_seen,
                    "num_stored_writes": self._num_stored_writes,
                    "seed": self._seed,
                    "balance": None if self._balance is None else self._balance.state_dict(),
                },
                file,
            )
        torch.save(self._generator().get_state(), path / "rng_state.pt")

    def loads(self, path: str | Path) -> None:
        path = Path(path).absolute()
        with open(path / "metadata.json") as file:
            metadata = json.load(file)
        self._num_seen = metadata["num_seen"]
        self._num_stored_writes = metadata["num_stored_writes"]
        self._seed = metadata["seed"]
        self._generator().set_state(torch.load(path / "rng_state.pt"))
        if self._balance is not None:
            self._balance.load_state_dict(metadata["balance"])

    def __repr__(self) -> str:
        capacity = None if self._storage is None else self._storage.max_size
        return f"{type(self).__name__}(num_seen={self._num_seen}, capacity={capacity})"
