"""``torch.compile`` helpers shared by the compiled update steps and the compiled policy.

:func:`compile_kwargs` reads a ``compile`` switch (public as
``torchrl_options.objectives.compile_kwargs``). :func:`uniform_tensordict` makes inputs look
alike to ``torch.compile``: one compiled graph for every batch.

Dynamo guards on the Python structure of a tensordict argument: its number of keys, its
``device`` attribute, the type of its dim names. Batches that hold the same tensors but differ
there compile a function once per variant (each compile costs seconds to a minute on a CPU,
and every later call checks every cache entry). Where they come from in a TorchRL pipeline:

- keys: a replay buffer's sample carries ``index`` (and a priority's keys); a collector's
  carrier grows keys during its first steps (reset output, then the step's);
- device: a storage's sample says ``"cpu"``; a batch built by hand says ``None``;
- names: a collector's batch is named ``["time"]``; a storage's sample is not.

Private module; :func:`uniform_tensordict` serves
:class:`~torchrl_options.objectives.MetaExperienceReplay` and
:class:`~torchrl_options.modules.CompiledPolicy`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from tensordict import TensorDictBase

__all__ = ["compile_kwargs", "uniform_tensordict"]


def compile_kwargs(compile: bool | dict[str, Any], mode: str | None = None) -> dict | None:
    """``torch.compile`` keyword arguments from a ``compile`` switch, or ``None`` when off.

    ``compile`` is ``False`` (eager), ``True`` (``torch.compile`` defaults, inductor) or a dict
    of ``torch.compile`` keyword arguments (e.g. ``{"backend": "aot_eager"}``); ``mode`` is
    ``torch.compile``'s ``mode`` (``None``/``"default"``, ``"reduce-overhead"``,
    ``"max-autotune"``...).

    Examples:
        >>> compile_kwargs(False) is None
        True
        >>> compile_kwargs(True, mode="max-autotune")
        {'mode': 'max-autotune'}
    """
    if compile is False or compile is None:
        return None
    if compile is True:
        kwargs: dict[str, Any] = {}
    elif isinstance(compile, dict):
        kwargs = dict(compile)
    else:
        raise ValueError(
            f"compile must be a bool or a dict of torch.compile kwargs, got {compile!r}."
        )
    if mode not in (None, "default"):
        kwargs["mode"] = mode
    return kwargs


def uniform_tensordict(tensordict: TensorDictBase, keys: Sequence | None) -> TensorDictBase:
    """A shallow copy of ``tensordict`` with ``keys`` only (all when ``None``), no device, no names.

    No tensor is copied or moved; the tensordicts are new objects, so the caller's own keeps
    its keys, device and names. Modules that take their device from their parameters (TorchRL's
    losses and modules do) compute the same values on the copy.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(a=torch.zeros(3), index=torch.arange(3), batch_size=[3], device="cpu")
        >>> td.names = ["time"]
        >>> out = uniform_tensordict(td, ["a"])
        >>> list(out.keys()), out.device, out.names, td.names
        (['a'], None, [None], ['time'])
    """
    if keys is not None:
        tensordict = tensordict.select(*keys, strict=False)
    # copy(): select shares a nested tensordict that it keeps whole; ours are changed below
    tensordict = tensordict.copy().clear_device_()
    tensordict.names = None
    for value in tensordict.values(include_nested=True):
        if isinstance(value, TensorDictBase):
            value.names = None
    return tensordict
