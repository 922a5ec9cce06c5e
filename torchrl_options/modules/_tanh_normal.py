"""Direct sampling of torchrl's ``TanhNormal`` for :class:`SquashedGaussianActor`'s common call.

Why: building a ``TanhNormal`` (a ``TransformedDistribution`` of an ``Independent(Normal)``
with ``SafeTanhTransform`` + ``AffineTransform``) and going through tensordict's sampling
dispatch costs ~150 us per call at batch 1 in a tight loop (more in a collector, where caches
are cold after each env step), more than the MoE network that produced ``loc``/``scale``; the
same sample and log-probability are ~20 tensor ops (~30 us). The formulas are
those of torchrl 0.14.1's ``TanhNormal`` (``safe_tanh=True``, ``tanh_loc=False``), with
``mid = (high + low) / 2`` and ``half = (high - low) / 2``:

* ``RANDOM``: ``u = loc + eps * scale`` with ``eps`` drawn as ``Normal.rsample`` draws it
  (``empty(shape).normal_()``: the same generator stream, so the same action bit for bit),
  ``action = mid + half * safetanh(u)``, scored at the pre-tanh draw ``u`` (as torchrl's
  ``SafeProbabilisticModule`` does through ``sample_and_log_prob``);
* ``DETERMINISTIC``: ``action = mid + half * safetanh(loc)`` (``deterministic_sample``), scored at
  ``u = safeatanh((action - mid) / half)``, the inverse ``dist.log_prob(action)`` takes.

``log pi(a) = sum_i [log N(u_i; loc_i, scale_i) - log(1 - tanh(u_i)^2) - log half_i]`` with
``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``.
"""

from __future__ import annotations

import math
from numbers import Number

import torch
import torch.distributions as D
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import InteractionType
from torch.nn.modules import module as _nn_module
from torchrl.modules import TanhNormal
from torchrl.modules.distributions.utils import safeatanh_noeps, safetanh_noeps

__all__ = ["DirectTanhNormal"]

# TanhNormal keyword arguments the direct path knows; their values are checked in _applies.
_KNOWN_KWARGS = {"low", "high", "upscale", "tanh_loc", "safe_tanh", "event_dims"}
_MODES = (InteractionType.RANDOM, InteractionType.DETERMINISTIC)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


class DirectTanhNormal:
    """Samples a ``SafeProbabilisticModule``'s ``TanhNormal`` in closed form, where it can.

    Calling it returns ``(action, log_prob)`` or ``None`` when the call needs torchrl's own
    path: another distribution, ``TanhNormal`` options other than ``low``/``high``,
    ``num_samples``, a generator, forward hooks (``safe=True`` projection is one, global hooks
    count), ``torch.distributions`` argument validation, another exploration mode than
    ``RANDOM``/``DETERMINISTIC``, ``loc``/``scale`` of different shapes, devices or dtypes, a
    0-dim ``loc``, bounds that are not numbers or ``[]``/``[action_dim]`` tensors of ``loc``'s
    dtype that need no gradient, or a call being traced by ``torch.compile``. ``mid``, ``half``
    and ``sum(log half)`` are cached and rebuilt whenever a bound's value, dtype or device
    differs from the cached copy (two ``torch.equal`` per call).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(NormalParamExtractor(), in_keys=["x"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"],
        ...     distribution_class=TanhNormal,
        ...     distribution_kwargs={"low": torch.tensor(-2.0), "high": torch.tensor(2.0)},
        ...     return_log_prob=True,
        ... )
        >>> sampler = DirectTanhNormal()
        >>> td = TensorDict(loc=torch.zeros(3, 2), scale=torch.ones(3, 2), batch_size=[3])
        >>> action, log_prob = sampler(actor.module[-1], td, InteractionType.DETERMINISTIC)
        >>> action.shape, log_prob.shape, float(action.abs().max())
        (torch.Size([3, 2]), torch.Size([3]), 0.0)
    """

    def __init__(self) -> None:
        self._bounds: tuple | None = None
        self._key: tuple | None = None
        self._affine: tuple | None = None

    def __call__(
        self, dist_module, tensordict: TensorDictBase, interaction: InteractionType | None
    ) -> tuple[torch.Tensor, torch.Tensor | None] | None:
        """``(action, log_prob)`` of ``dist_module``'s distribution at ``tensordict``, or ``None``.

        Args:
            dist_module: the actor's ``SafeProbabilisticModule`` (distribution class, keyword
                arguments, ``in_keys`` and ``return_log_prob``; ``log_prob`` is ``None``
                without ``return_log_prob``).
            tensordict: holds the Normal's ``loc`` and ``scale``, ``[*B, action_dim]``.
            interaction: the current exploration type.
        """
        if (
            # Compiled, torchrl's path traces into one graph; the cache checks here would not.
            torch.compiler.is_compiling()
            or interaction not in _MODES
            or getattr(dist_module, "distribution_class", None) is not TanhNormal
            or list(dist_module.dist_keys) != ["loc", "scale"]
            or len(dist_module.dist_sample_keys) != 1
        ):
            return None
        loc_key, scale_key = dist_module.in_keys
        loc, scale = tensordict.get(loc_key, None), tensordict.get(scale_key, None)
        if not _applies(dist_module, loc, scale):
            return None
        kwargs = dist_module.distribution_kwargs
        affine = self._affine_for(kwargs.get("low", -1.0), kwargs.get("high", 1.0), loc)
        if affine is None:
            return None
        return _sample(loc, scale, affine, interaction, dist_module.return_log_prob)

    def _affine_for(self, low, high, loc: torch.Tensor) -> tuple | None:
        for bound in (low, high):
            if isinstance(bound, torch.Tensor):
                if (
                    bound.dtype != loc.dtype
                    or bound.ndim > 1
                    or (bound.ndim == 1 and bound.shape[0] != loc.shape[-1])
                    or bound.requires_grad
                ):
                    return None
            elif isinstance(bound, Number) and not isinstance(bound, bool):
                if torch.get_default_dtype() != loc.dtype:  # TanhNormal's as_tensor dtype
                    return None
            else:
                return None
        # The cache is checked against value snapshots of the bounds, not their identity or
        # version counters: ``.data`` writes, ``.to(dtype)`` of a module holding them and
        # deepcopies (target networks) change a bound without bumping its version.
        key = (loc.device, loc.dtype, loc.shape[-1])
        if (
            self._key == key
            and _same_bound(self._bounds[0], low)
            and _same_bound(self._bounds[1], high)
        ):
            return self._affine
        # Built outside inference mode: inference tensors cannot be saved for backward, and a
        # cache filled while collecting under inference_mode is read again in training.
        with torch.inference_mode(False):
            affine = _affine(low, high, loc)
            bounds = tuple(
                b.detach().clone() if isinstance(b, torch.Tensor) else b for b in (low, high)
            )
        self._bounds, self._key, self._affine = bounds, key, affine
        return affine


def _same_bound(snapshot, bound) -> bool:
    # dtypes need no check: bounds must have loc's dtype, and loc's dtype is in the cache key.
    if isinstance(bound, torch.Tensor):
        return (
            isinstance(snapshot, torch.Tensor)
            and snapshot.device == bound.device  # torch.equal raises across devices
            and snapshot.shape == bound.shape
            and torch.equal(snapshot, bound)
        )
    return type(snapshot) is type(bound) and snapshot == bound


def _applies(dist_module, loc, scale) -> bool:
    kwargs = dist_module.distribution_kwargs
    return not (
        not set(kwargs.keys()) <= _KNOWN_KWARGS
        or kwargs.get("tanh_loc", False)
        or not kwargs.get("safe_tanh", True)
        or kwargs.get("event_dims", None) not in (None, 1)
        or getattr(dist_module, "num_samples", None) is not None
        or getattr(dist_module, "_generator", None) is not None
        or getattr(dist_module, "_generator_key", None) is not None
        or dist_module._forward_hooks
        or dist_module._forward_pre_hooks
        or _nn_module._global_forward_hooks
        or _nn_module._global_forward_pre_hooks
        or D.Distribution._validate_args
        or not isinstance(loc, torch.Tensor)
        or not isinstance(scale, torch.Tensor)
        or loc.ndim == 0
        or loc.shape != scale.shape
        or loc.dtype != scale.dtype
        or loc.device != scale.device
        or not loc.is_floating_point()
    )


def _affine(low, high, loc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float, bool]:
    """``(mid, half, -sum(log half), trivial)`` computed as ``TanhNormal`` does, in the bounds' dtype."""
    low = torch.as_tensor(low, device=loc.device)
    high = torch.as_tensor(high, device=loc.device)
    if not bool((high > low).all()):
        raise RuntimeError("TanhNormal high values must be strictly greater than low values")
    # TanhNormal skips the affine map when the bounds are [-1, 1]; it is the identity then.
    trivial = not bool((high != 1.0).any() or (low != -1.0).any())
    mid, half = (high + low) / 2, (high - low) / 2
    neg_log_half = -float(torch.log(half).expand(loc.shape[-1:]).sum())
    return mid, half, neg_log_half, trivial


def _sample(loc, scale, affine, interaction, return_log_prob):
    mid, half, neg_log_half, trivial = affine
    differentiable = torch.is_grad_enabled() and (loc.requires_grad or scale.requires_grad)
    sampled = interaction is InteractionType.RANDOM
    if sampled:
        # Normal.rsample: empty(shape).normal_(), then loc + eps * scale (same rounding).
        eps = torch.empty(loc.shape, dtype=loc.dtype, device=loc.device).normal_()
        pre_tanh = loc + eps * scale
        squashed = _safe_tanh(pre_tanh, differentiable)
    else:
        squashed = _safe_tanh(loc, differentiable)
    action = squashed if trivial else mid + half * squashed
    if not return_log_prob:
        return action, None
    if not sampled:
        # dist.log_prob(action) scores the clamped atanh of the un-scaled action, not loc.
        pre_tanh = _safe_atanh(squashed if trivial else (action - mid) / half, differentiable)
        eps = (pre_tanh - loc) / scale
    # log N(u; loc, scale) - log(1 - tanh(u)^2), summed over the action dims.
    per_dim = 2.0 * (pre_tanh + F.softplus(-2.0 * pre_tanh)) - scale.log()
    per_dim = torch.addcmul(per_dim, eps, eps, value=-0.5)
    constant = neg_log_half - loc.shape[-1] * (_HALF_LOG_2PI + 2.0 * _LOG_2)
    return action, per_dim.sum(-1) + constant


# Without gradients, torchrl's safetanh_noeps / safeatanh_noeps (autograd Functions) are the
# same tanh/atanh and clamp, but their Function.apply costs ~15 us per call at batch 1.
def _safe_tanh(x: torch.Tensor, differentiable: bool) -> torch.Tensor:
    if differentiable:  # torchrl's autograd function: the gradient passes the clamp
        return safetanh_noeps(x)
    lim = 1.0 - torch.finfo(x.dtype).resolution
    return x.tanh().clamp_(-lim, lim)


def _safe_atanh(y: torch.Tensor, differentiable: bool) -> torch.Tensor:
    if differentiable:
        return safeatanh_noeps(y)
    lim = 1.0 - torch.finfo(y.dtype).resolution
    return y.clamp(-lim, lim).atanh()
