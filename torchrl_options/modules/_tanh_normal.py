"""Direct sampling of torchrl's ``TanhNormal`` for :class:`SquashedGaussianActor`'s common call.

Why: building a ``TanhNormal`` (a ``TransformedDistribution`` of an ``Independent(Normal)``
with ``SafeTanhTransform`` + ``AffineTransform``) and going through tensordict's sampling
dispatch costs ~300 us per call at batch 1, more than the MoE network that produced
``loc``/``scale``; the same sample and log-probability are ~20 tensor ops. The formulas below
are those of torchrl 0.14.1's ``TanhNormal`` (``safe_tanh=True``, ``tanh_loc=False``):

* ``RANDOM``: ``u = loc + eps * scale`` with ``eps ~ N(0, 1)`` drawn like ``Normal.rsample``
  (same generator stream, so the same action bit for bit), ``action = mid + half * safetanh(u)``
  and the log-probability scored at the pre-tanh draw ``u`` (as ``SafeProbabilisticModule``
  does through ``sample_and_log_prob``);
* ``DETERMINISTIC``: ``action = mid + half * safetanh(loc)`` (``TanhNormal.deterministic_sample``)
  scored at ``atanh`` of the clamped squashed value (as ``dist.log_prob(action)`` does).

``log pi(a) = sum_i [log N(u_i; loc_i, scale_i) - log(1 - tanh(u_i)^2) - log half_i]`` with
``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``.
"""

from __future__ import annotations

import math
from numbers import Number

import torch
import torch.distributions as D
import torch.nn.functional as F
from tensordict.nn import InteractionType
from torchrl.modules import TanhNormal
from torchrl.modules.distributions.utils import safeatanh_noeps, safetanh_noeps

__all__ = ["direct_tanh_normal_bounds", "sample_tanh_normal"]

# TanhNormal keyword arguments that the direct path reproduces, with the values it supports.
_SUPPORTED_KWARGS = {"low", "high", "upscale", "tanh_loc", "safe_tanh", "event_dims"}
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


def direct_tanh_normal_bounds(dist_module) -> tuple | None:
    """``(low, high)`` when ``dist_module`` samples a ``TanhNormal`` the direct path reproduces.

    ``None`` (use the distribution) for any other distribution class or keyword, multiple
    samples, generators, hooks on the module (``safe=True`` projection is one), or when
    ``torch.distributions`` argument validation is switched on.
    """
    if getattr(dist_module, "distribution_class", None) is not TanhNormal:
        return None
    kwargs = dict(dist_module.distribution_kwargs)
    if (
        not set(kwargs) <= _SUPPORTED_KWARGS
        or kwargs.get("tanh_loc", False)
        or not kwargs.get("safe_tanh", True)
        or kwargs.get("event_dims", None) not in (None, 1)
        or getattr(dist_module, "num_samples", None) is not None
        or getattr(dist_module, "_generator", None) is not None
        or getattr(dist_module, "_generator_key", None) is not None
        or dist_module._forward_hooks
        or dist_module._forward_pre_hooks
        or list(dist_module.dist_keys) != ["loc", "scale"]
        or len(dist_module.dist_sample_keys) != 1
        or D.Distribution._validate_args
    ):
        return None
    return kwargs.get("low", -1.0), kwargs.get("high", 1.0)


class AffineCache:
    """``mid = (high + low) / 2``, ``half = (high - low) / 2`` and ``-sum(log half)`` per device/dtype.

    Rebuilt when ``low``/``high`` are replaced or modified in place (tensor version counters).
    """

    def __init__(self) -> None:
        self._key = None
        self._value = None

    def get(self, low, high, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float, bool]:
        key = (
            id(low),
            id(high),
            getattr(low, "_version", None),
            getattr(high, "_version", None),
            like.device,
            like.dtype,
            like.shape[-1],
        )
        if key != self._key:
            low_t = _as_tensor(low, like)
            high_t = _as_tensor(high, like)
            if not bool((high_t > low_t).all()):
                raise RuntimeError(
                    "TanhNormal high values must be strictly greater than low values"
                )
            mid, half = (high_t + low_t) / 2, (high_t - low_t) / 2
            # TanhNormal skips the affine map when the bounds are [-1, 1]; it is the identity.
            trivial = bool((high_t == 1.0).all() and (low_t == -1.0).all())
            log_half = float(torch.log(half).expand(like.shape[-1:]).sum())
            self._value = (mid, half, -log_half, trivial)
            self._key = key
        return self._value


def _as_tensor(value, like: torch.Tensor) -> torch.Tensor:
    if isinstance(value, Number):
        return torch.tensor(float(value), device=like.device, dtype=like.dtype)
    return value.to(device=like.device, dtype=like.dtype)


def sample_tanh_normal(
    loc: torch.Tensor,
    scale: torch.Tensor,
    bounds: tuple[torch.Tensor, torch.Tensor, float, bool],
    interaction: InteractionType,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(action, log_prob)`` of ``TanhNormal(loc, scale, low, high)`` (see the module docstring).

    ``bounds`` is :meth:`AffineCache.get`'s value; ``interaction`` is ``RANDOM`` or
    ``DETERMINISTIC``. Differentiable in ``loc`` and ``scale`` (reparametrised in ``RANDOM``).
    """
    mid, half, neg_log_half, trivial = bounds
    differentiable = torch.is_grad_enabled() and (loc.requires_grad or scale.requires_grad)
    if interaction is InteractionType.RANDOM:
        eps = torch.randn_like(loc)
        pre_tanh = loc + eps * scale  # as Normal.rsample: the same rounding, the same action
        squashed = _safe_tanh(pre_tanh, differentiable)
    else:
        squashed = _safe_tanh(loc, differentiable)
        # dist.log_prob(action) scores atanh of the clamped squashed value, not loc itself.
        pre_tanh = safeatanh_noeps(squashed) if differentiable else squashed.atanh()
        eps = (pre_tanh - loc) / scale
    action = squashed if trivial else mid + half * squashed
    # log N(u; loc, scale) - log(1 - tanh(u)^2), summed over the action dims.
    per_dim = 2.0 * (pre_tanh + F.softplus(-2.0 * pre_tanh)) - scale.log()
    per_dim = torch.addcmul(per_dim, eps, eps, value=-0.5)
    constant = neg_log_half - loc.shape[-1] * (_HALF_LOG_2PI + 2.0 * _LOG_2)
    return action, per_dim.sum(-1) + constant


def _safe_tanh(x: torch.Tensor, differentiable: bool) -> torch.Tensor:
    if differentiable:  # torchrl's autograd function: the gradient passes the clamp
        return safetanh_noeps(x)
    lim = 1.0 - torch.finfo(x.dtype).resolution
    return x.tanh().clamp_(-lim, lim)
