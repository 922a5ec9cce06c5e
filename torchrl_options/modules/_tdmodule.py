"""A ``TensorDictModule`` with a direct path for the common call ``module(tensordict)``.

Why: at batch 1 (one env stepping in a ``Collector``) the bookkeeping around a small network
costs about as much as the network. Two parts of tensordict 0.14.3's ``TensorDictModule``
dominate it:

* ``_write_to_tensordict`` wraps every output in ``TensorDict.from_any``, which calls
  ``importlib.util.find_spec("pandas")`` for each plain tensor (pandas is not installed here,
  so the lookup scans ``sys.path`` every time): 0.05-0.2 ms per output on the CI machine;
* ``forward`` runs under the ``dispatch`` and ``skip_existing`` decorators and resolves every
  key through ``_unravel_key_to_tuple``.

:class:`FastWriteModule` reads its inputs with ``get``, calls the network and writes tensor
outputs with ``set``. Everything else (keyword calls, ``tensordict_out``, ``skip_existing``,
``method``/``get_kwargs``/``out_to_in_map`` options, missing inputs, non-tensor outputs) goes
through ``TensorDictModule`` unchanged, so the semantics are the parent's.
"""

from __future__ import annotations

from collections.abc import Iterable
from textwrap import indent

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, skip_existing
from tensordict.utils import NestedKey, unravel_key_list

__all__ = ["FastWriteModule", "is_direct_call", "call_parent_forward"]


def is_direct_call(tensordict, args: tuple, kwargs: dict) -> bool:
    """``True`` for the plain call ``module(td)`` outside ``skip_existing``: the only call the
    direct paths of this package take; anything else goes to tensordict's own ``forward``."""
    return (
        not args and not kwargs and isinstance(tensordict, TensorDictBase) and not skip_existing()
    )


def call_parent_forward(forward, tensordict, args: tuple, kwargs: dict):
    """Calls the parent's (decorated) ``forward``; keyword calls keep ``tensordict`` out so that
    tensordict's ``dispatch`` builds the input from the keywords."""
    if tensordict is None:
        return forward(*args, **kwargs)
    return forward(tensordict, *args, **kwargs)


class FastWriteModule(TensorDictModule):
    """``TensorDictModule`` with a direct ``get -> module -> set`` path (see the module docstring).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> module = FastWriteModule(torch.nn.Linear(3, 2), in_keys=["x"], out_keys=["y"])
        >>> module(TensorDict(x=torch.randn(4, 3), batch_size=[4]))["y"].shape
        torch.Size([4, 2])
        >>> module(x=torch.randn(4, 3)).shape  # keyword calls go through TensorDictModule
        torch.Size([4, 2])
    """

    def _direct(self) -> bool:
        # Options whose handling lives in TensorDictModule.forward: leave those calls to it.
        return (
            self._kwargs is None
            and self.method is None
            and not self.method_kwargs
            and not self._get_kwargs
            and self.inplace is True
        )

    def forward(self, tensordict: TensorDictBase | None = None, *args, **kwargs):
        if not (is_direct_call(tensordict, args, kwargs) and self._direct()):
            return call_parent_forward(super().forward, tensordict, args, kwargs)
        tensors = [tensordict.get(key, None) for key in self.in_keys]
        if any(tensor is None for tensor in tensors):
            return super().forward(tensordict)  # raises TensorDictModule's missing-key error
        try:
            out = self.module(*tensors)
        except Exception as err:
            keys = f"in_keys={self.in_keys}, out_keys={self.out_keys}"
            raise err from RuntimeError(
                f"FastWriteModule failed with operation\n{indent(str(self.module), '    ')}\n    {keys}."
            )
        if out is None:
            out = ()
        elif isinstance(out, (dict, TensorDictBase)) and all(key in out for key in self.out_keys):
            # a mapping from out_keys to values, as TensorDictModule accepts it
            if isinstance(out, dict):
                out = dict(zip(unravel_key_list(list(out.keys())), out.values()))
            out = tuple(out.get(key) for key in self.out_keys)
        elif not isinstance(out, tuple):
            out = (out,)
        return self._write_to_tensordict(tensordict, list(out))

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
