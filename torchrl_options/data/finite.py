"""Refusing non-finite transitions before they enter a replay buffer.

One NaN reward in one stored row is replayed for the rest of a run (a reservoir keeps it
forever) and, through a loss, makes every parameter NaN at once. The recipe filters each
collected batch with :func:`drop_non_finite` before any buffer sees it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["drop_non_finite"]


def drop_non_finite(tensordict: TensorDictBase) -> tuple[TensorDictBase, list[NestedKey]]:
    """The rows of a flat ``tensordict`` whose floating-point entries are all finite.

    Returns ``(kept_rows, keys)``: ``keys`` lists the entries that held a NaN or an infinity
    (empty when nothing was dropped, and then ``kept_rows`` is ``tensordict`` itself).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.zeros(3, 2),
        ...                  "next": {"reward": torch.tensor([[1.0], [float("nan")], [0.0]])}}, [3])
        >>> kept, keys = drop_non_finite(td)
        >>> kept.shape, keys
        (torch.Size([2]), [('next', 'reward')])
    """
    if tensordict.ndim != 1:
        raise ValueError(
            f"drop_non_finite expects a flat tensordict (ndim=1), got batch_size="
            f"{tensordict.batch_size}; use td.reshape(-1)."
        )
    keep = torch.ones(tensordict.shape, dtype=torch.bool, device=tensordict.device)
    keys = []
    for key, value in tensordict.items(True, True):
        if not torch.is_floating_point(value):
            continue
        finite = torch.isfinite(value).reshape(value.shape[0], -1).all(-1)
        if not bool(finite.all()):
            keys.append(key)
            keep &= finite.to(keep.device)
    if not keys:
        return tensordict, keys
    return tensordict[keep], keys
