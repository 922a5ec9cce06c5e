"""The TorchRL private helpers our losses need, wrapped once in one place.

TorchRL's own losses (``SACLoss``, ``REDQLoss``, ...) build their vmapped critic ensembles with
``torchrl.objectives.utils._vmap_func`` (cached detached parameters: ``_cache_values``) and draw reparametrised samples with
``torchrl.modules.distributions.utils.rsample_and_log_prob``. Neither is public API, but
re-implementing them would drift from TorchRL's behaviour (the functional parameter swap,
``pseudo_vmap`` for ``deactivate_vmap``, the randomness error message, composite log-prob
aggregation). Every use in ``torchrl_options`` goes through this module, so a TorchRL change
breaks one file, not every loss.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torchrl.objectives.utils as _rl_utils
from tensordict import TensorDictBase
from tensordict.nn import set_composite_lp_aggregate
from torch import distributions as d
from torch import nn
from torchrl.modules.distributions.utils import rsample_and_log_prob
from torchrl.objectives.utils import _cache_values, _vmap_func

__all__ = ["cache_values", "vmap_module", "rsample_with_log_prob", "module_is_random"]

# Caches a property per loss instance (erased by ``LossModule._apply``), skipped under dynamo.
cache_values = _cache_values


def vmap_module(
    module: nn.Module,
    in_dims: tuple[int | None, ...],
    *,
    randomness: str,
    pseudo_vmap: bool = False,
) -> Callable[..., TensorDictBase]:
    """``f(tensordict, params)``: ``module`` called functionally with each member of ``params``.

    ``in_dims=(None, 0)`` shares the input between the members of a stacked parameter
    TensorDict; ``(0, 0)`` gives each member its own input. See ``SACLoss._make_vmap``.
    """
    return _vmap_func(module, in_dims, randomness=randomness, pseudo_vmap=pseudo_vmap)


def rsample_with_log_prob(dist: d.Distribution) -> tuple[torch.Tensor, torch.Tensor]:
    """One reparametrised draw and its log-probability (TanhNormal: the same draw is scored)."""
    with set_composite_lp_aggregate(True):
        return rsample_and_log_prob(dist)


def module_is_random(module: nn.Module) -> bool:
    """Whether ``module`` draws random numbers in its forward (TorchRL's list, e.g. dropout,
    plus noisy MoE gates), so that ``torch.vmap`` over it needs ``randomness="different"``."""
    for sub in module.modules():
        if isinstance(sub, _rl_utils.RANDOM_MODULE_LIST):  # read live: add_random_module extends it
            return True
        if getattr(sub, "noisy_gating", False):
            return True
    return False
