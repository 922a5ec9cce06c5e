"""A ``TensorDictModule`` that writes plain tensor outputs with ``set``.

Why: tensordict 0.14.3's ``TensorDictModule._write_to_tensordict`` wraps every output in
``TensorDict.from_any``, which calls ``importlib.util.find_spec("pandas")`` for each plain tensor
(pandas is not installed here, so the lookup scans ``sys.path`` every time). On the shared CI
machine that was 0.05-0.2 ms per output, about half of a collector step of a SAC actor. The
override keeps ``TensorDictModule``'s semantics (``out_keys``, ``inplace``, ``"_"`` placeholders)
and defers to the parent for anything that is not a tensor.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

__all__ = ["FastWriteModule"]


class FastWriteModule(TensorDictModule):
    """``TensorDictModule`` with a direct ``set`` for tensor outputs (see the module docstring)."""

    def _write_to_tensordict(
        self,
        tensordict: TensorDictBase,
        tensors: list[torch.Tensor],
        tensordict_out: TensorDictBase | None = None,
        out_keys: Iterable[NestedKey] | None = None,
    ) -> TensorDictBase:
        if not all(isinstance(t, torch.Tensor) for t in tensors):
            return super()._write_to_tensordict(tensordict, tensors, tensordict_out, out_keys)
        out_keys = list(self.out_keys_source if out_keys is None else out_keys)
        if len(tensors) != len(out_keys):
            raise RuntimeError(f"{len(tensors)} output tensors for out_keys={out_keys}.")
        if tensordict_out is None:
            if self.inplace is True:
                tensordict_out = tensordict
            elif self.inplace == "empty":
                tensordict_out = tensordict.empty()
            else:
                tensordict_out = TensorDict()
        for key, tensor in zip(out_keys, tensors):
            if key != "_":
                tensordict_out.set(key, tensor)
        return tensordict_out
