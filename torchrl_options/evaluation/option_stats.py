"""Option statistics from a collected batch: usage histogram, durations, terminations, expert usage.

Pure functions of a collector batch (``[*B, T]`` or flat) written by :func:`make_option_policy`
(``option``, ``option_terminated``, ``is_init``). Named ``option_stats`` rather than
``logging`` so that it never shadows the standard-library module.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_options.modules.moe import MixtureOfExperts

__all__ = [
    "option_usage",
    "option_termination_rate",
    "mean_option_duration",
    "expert_usage_per_option",
    "option_log_dict",
]


def _flag(data: TensorDictBase, key: NestedKey, like: torch.Tensor) -> torch.Tensor:
    return data.get(key).reshape(like.shape).bool()


def option_usage(
    data: TensorDictBase, num_options: int, *, option_key: NestedKey = "option"
) -> torch.Tensor:
    """Fraction of frames spent in each option, ``[num_options]`` (sums to one).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> option_usage(TensorDict(option=torch.tensor([0, 0, 2, 1]), batch_size=[4]), 3)
        tensor([0.5000, 0.2500, 0.2500])
    """
    option = data.get(option_key).reshape(-1).long()
    counts = torch.bincount(option, minlength=num_options).float()
    return counts / counts.sum().clamp_min(1.0)


def option_termination_rate(
    data: TensorDictBase,
    *,
    terminated_key: NestedKey = "option_terminated",
    is_init_key: NestedKey = "is_init",
) -> float:
    """Fraction of non-initial steps at which the running option terminated (beta sampled 1).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(option_terminated=torch.tensor([False, True, False, False]),
        ...                 is_init=torch.tensor([True, False, False, False]), batch_size=[4])
        >>> round(option_termination_rate(td), 4)
        0.3333
    """
    terminated = data.get(terminated_key).reshape(-1).bool()
    is_init = _flag(data, is_init_key, terminated)
    valid = ~is_init
    if not valid.any():
        return 0.0
    return float(terminated[valid].float().mean())


def mean_option_duration(
    data: TensorDictBase,
    *,
    terminated_key: NestedKey = "option_terminated",
    is_init_key: NestedKey = "is_init",
) -> float:
    """Mean number of steps an option runs before a new one is selected.

    A run starts where ``option_terminated | is_init`` and, for each trajectory, at the first
    step of the batch (the time dimension is the last batch dimension, as in a TorchRL
    collector batch; a flat batch is one trajectory). Runs cut by the batch boundaries count
    as the shorter runs they are, so the value is a lower bound of the true mean.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(option_terminated=torch.tensor([[False, False, True, False]]),
        ...                 is_init=torch.tensor([[True, False, False, False]]), batch_size=[1, 4])
        >>> mean_option_duration(td)  # runs of 2 and 2 steps
        2.0
    """
    terminated = data.get(terminated_key)
    terminated = terminated.reshape(data.batch_size if data.batch_dims else terminated.shape).bool()
    starts = terminated | _flag(data, is_init_key, terminated)
    if starts.ndim == 0 or starts.numel() == 0:
        return float(starts.numel())
    starts = starts.clone()
    starts[..., 0] = True
    return starts.numel() / float(starts.sum())


@torch.no_grad()
def expert_usage_per_option(
    actor: nn.Module,
    data: TensorDictBase,
) -> dict[str, torch.Tensor]:
    """Routing frequencies ``[num_gates, num_experts]`` of every MoE layer of ``actor`` on ``data``.

    Runs ``actor`` on a copy of ``data`` (each sample routed by its own option's gate) and reads
    :meth:`MixtureOfExperts.expert_usage`; row ``w`` is option ``w``'s share of routing slots
    per expert (for a modular network, rows are the (component, option) gates). Noisy gates
    add noise only in training mode: call ``actor.eval()`` first for the clean routing.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_options.modules import make_intra_option_actor
        >>> actor = make_intra_option_actor(5, Bounded(-1.0, 1.0, shape=(1,)), 4, num_experts=8, num_cells=16)
        >>> td = TensorDict(observation=torch.randn(32, 5), option=torch.randint(4, (32,)), batch_size=[32])
        >>> usage = expert_usage_per_option(actor, td)
        >>> [tuple(u.shape) for u in usage.values()]
        [(4, 8)]
    """
    actor(data.copy())
    return {
        name: module.expert_usage().clone()
        for name, module in actor.named_modules()
        if isinstance(module, MixtureOfExperts)
    }


def option_log_dict(
    data: TensorDictBase,
    num_options: int,
    *,
    prefix: str = "options/",
    option_key: NestedKey = "option",
    terminated_key: NestedKey = "option_terminated",
    is_init_key: NestedKey = "is_init",
) -> dict[str, float]:
    """Scalars for a logger: per-option usage, termination rate, mean duration.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict(option=torch.tensor([1, 1]), option_terminated=torch.tensor([False, False]),
        ...                 is_init=torch.tensor([True, False]), batch_size=[2])
        >>> option_log_dict(td, 2)
        {'options/usage_0': 0.0, 'options/usage_1': 1.0, 'options/termination_rate': 0.0, 'options/mean_duration': 2.0}
    """
    usage = option_usage(data, num_options, option_key=option_key)
    out = {f"{prefix}usage_{w}": float(u) for w, u in enumerate(usage)}
    out[f"{prefix}termination_rate"] = option_termination_rate(
        data, terminated_key=terminated_key, is_init_key=is_init_key
    )
    out[f"{prefix}mean_duration"] = mean_option_duration(
        data, terminated_key=terminated_key, is_init_key=is_init_key
    )
    return out
