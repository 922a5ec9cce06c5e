"""Polyak target updates in one foreach call: TorchRL's ``SoftUpdate`` without its per-network
TensorDict bookkeeping."""

from __future__ import annotations

import torch
from torchrl.objectives import SoftUpdate

__all__ = ["ForeachSoftUpdate"]


class ForeachSoftUpdate(SoftUpdate):
    r""":class:`torchrl.objectives.SoftUpdate` that moves every target tensor in one
    ``torch._foreach_lerp_``: :math:`\bar\theta \leftarrow \bar\theta + \tau(\theta - \bar\theta)`.

    TorchRL's ``step`` calls ``target.data.lerp_(source.data, tau)`` once per target network,
    on TensorDicts, and building those ``.data`` TensorDicts is most of its cost: 0.8–1.0 ms a
    step for the default ``soc_moe_mer`` agent's target networks on a CPU, about 10 s of a
    default run (one step per update), against 0.11–0.14 ms here (most of it the walk over the
    parameter TensorDicts that pairs the tensors; the foreach call itself is tens of
    microseconds). Everything else is TorchRL's: construction (``tau`` or ``eps``), the
    pairing of ``target_<name>`` with ``<name>``, ``init_``, ``state_dict``. The values are
    TorchRL's bit for bit: a foreach lerp runs the same lerp kernel on every tensor.

    Args:
        loss_module: a TorchRL ``LossModule`` with target networks (``delay_*=True``).

    Keyword Args:
        tau (float): the polyak rate, as for ``SoftUpdate``.
        eps (float): ``1 - tau`` (give one of them), as for ``SoftUpdate``.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.objectives import DQNLoss
        >>> net = TensorDictModule(torch.nn.Linear(3, 2), ["observation"], ["action_value"])
        >>> loss = DQNLoss(net, action_space="one_hot", delay_value=True)
        >>> updater = ForeachSoftUpdate(loss, tau=0.5)
        >>> with torch.no_grad():
        ...     _ = net.module.weight.add_(1.0)
        >>> before = loss.target_value_network_params["module", "weight"].clone()
        >>> updater.step()
        >>> moved = loss.target_value_network_params["module", "weight"] - before
        >>> torch.allclose(moved, 0.5 * (net.module.weight - before))
        True
    """

    def step(self) -> None:
        if not self.initialized:
            raise RuntimeError(
                f"{type(self).__name__} must be initialized (`{type(self).__name__}.init_()`) "
                "before calling step()"
            )
        for name in self._target_names:  # as TorchRL's step: the loss's target properties
            getattr(self.loss_module, name)
        sources, targets = [], []
        for key, source in self._sources.items():
            target = self._targets.get(f"target_{key}")
            for leaf, value in source.items(True, True):
                sources.append(value)
                targets.append(target.get(leaf))
        if any(target.requires_grad for target in targets):
            raise RuntimeError("the target parameter is part of a graph.")
        with torch.no_grad():
            torch._foreach_lerp_(targets, sources, 1 - self.eps)
