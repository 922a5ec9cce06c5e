"""Gating networks for :class:`~torchrl_options.modules.MixtureOfExperts`.

Gates hold ``num_gates`` independent parameter sets (one per option or per component) so
that a single expert bank serves every gate (paper Fig. 1):

* :class:`SoftmaxGate` — dense softmax over all experts (Jacobs et al. 1991).
* :class:`NoisyTopKGate` — noisy top-k gating with the importance + load balancing loss
  (Shazeer et al. 2017, "Outrageously Large Neural Networks"). Its cost is linear in the number
  of experts (one logit per expert), fine up to a few hundred experts.
* :class:`~torchrl_options.modules.product_key_gate.ProductKeyTopKGate` (its own module) —
  the same noisy top-k gate over *product keys*
  (Lample et al. 2019, "Large Memory Layers with Product Keys"): experts are indexed by a pair
  ``(i, j)`` of sub-keys, the logit of expert ``(i, j)`` is ``s1_i + s2_j`` and the exact top-k
  over all ``K = n1 * n2`` experts is found from the top-k of each factor. Cost is
  ``O(sqrt(K))`` per sample, which is what lets a layer scale to thousands of experts.

Every gate returns a :class:`GateOutput`; sparse gates return the selected expert indices and
their weights, the dense gate returns weights for every expert.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from torchrl_options._specs import check_positive_int

__all__ = [
    "GateOutput",
    "SoftmaxGate",
    "NoisyTopKGate",
    "cv_squared",
    "smooth_load",
]


class GateOutput(NamedTuple):
    """What a gate returns for a flat batch of ``N`` samples.

    Attributes:
        indices: ``[N, k]`` int64 selected experts, or ``None`` for a dense gate.
        weights: ``[N, k]`` gate values of the selected experts (sum to one per row), or
            ``[N, num_experts]`` for a dense gate.
        balancing_loss: scalar importance + load loss of this batch (zero for dense gates).
    """

    indices: torch.Tensor | None
    weights: torch.Tensor
    balancing_loss: torch.Tensor


def cv_squared(values: torch.Tensor, eps: float = 1e-10) -> torch.Tensor:
    """Squared coefficient of variation ``var / mean**2`` over the last dim (Shazeer et al. eq. 6).

    Zero for perfectly uniform values; grows as the mass concentrates on fewer entries.
    """
    if values.shape[-1] <= 1:
        return values.new_zeros(values.shape[:-1])
    mean = values.mean(-1)
    return values.var(-1, unbiased=False) / (mean.pow(2) + eps)


def smooth_load(
    clean_logits: torch.Tensor,
    noisy_logits: torch.Tensor,
    noise_std: torch.Tensor,
    top_values: torch.Tensor,
    k: int,
) -> torch.Tensor:
    """Per-sample probability that each expert is in the noisy top-k (Shazeer et al. eq. 8-9).

    ``P(x, i) = Phi((clean_i - kth_excluding(noisy, k, i)) / noise_std_i)``, where the threshold
    is the k-th largest noisy logit when expert ``i`` is not in the top-k and the (k+1)-th when
    it is. Summed over the batch it is a differentiable estimate of each expert's load.

    Args:
        clean_logits, noisy_logits, noise_std: ``[N, E]``.
        top_values: ``[N, k + 1]`` the k+1 largest noisy logits, sorted descending.
        k: number of selected experts.
    """
    threshold_in = top_values[:, k : k + 1]  # (k+1)-th largest: threshold for experts in the top-k
    threshold_out = top_values[:, k - 1 : k]  # k-th largest: threshold for the others
    is_in = noisy_logits > threshold_in
    normal = torch.distributions.Normal(
        torch.zeros((), device=clean_logits.device, dtype=clean_logits.dtype),
        torch.ones((), device=clean_logits.device, dtype=clean_logits.dtype),
    )
    prob_in = normal.cdf((clean_logits - threshold_in) / noise_std)
    prob_out = normal.cdf((clean_logits - threshold_out) / noise_std)
    return torch.where(is_in, prob_in, prob_out)


def _importance_loss(
    indices: torch.Tensor,
    weights: torch.Tensor,
    gate_index: torch.Tensor,
    num_gates: int,
    num_experts: int,
) -> torch.Tensor:
    """cv² of the per-gate importance ``sum_n g_i(x_n)``, averaged over the gates in use.

    Built with ``index_add`` on the ``N * k`` selected entries, so it is ``O(N k + G K)``.
    """
    flat = gate_index.unsqueeze(-1) * num_experts + indices  # [N, k] into a [G * K] table
    importance = weights.new_zeros(num_gates * num_experts)
    importance = importance.index_add(0, flat.reshape(-1), weights.reshape(-1))
    importance = importance.view(num_gates, num_experts)
    return _mean_over_used_gates(cv_squared(importance), gate_index, num_gates)


def _mean_over_used_gates(
    per_gate: torch.Tensor, gate_index: torch.Tensor, num_gates: int
) -> torch.Tensor:
    if num_gates == 1:
        return per_gate.squeeze(0)
    used = torch.zeros(num_gates, dtype=per_gate.dtype, device=per_gate.device)
    used = used.index_fill(0, gate_index, 1.0)
    return (per_gate * used).sum() / used.sum().clamp_min(1.0)


def _per_gate_sum(values: torch.Tensor, gate_index: torch.Tensor, num_gates: int) -> torch.Tensor:
    """Sum ``[N, E]`` rows into ``[G, E]`` by gate index."""
    out = values.new_zeros(num_gates, values.shape[-1])
    return out.index_add(0, gate_index, values)


class _GateBase(nn.Module):
    """Validation shared by the gates."""

    def __init__(self, in_features: int, num_experts: int, num_gates: int) -> None:
        super().__init__()
        self.in_features = check_positive_int("in_features", in_features)
        self.num_experts = check_positive_int("num_experts", num_experts)
        self.num_gates = check_positive_int("num_gates", num_gates)

    def _per_sample_linear(
        self, x: torch.Tensor, weight: torch.Tensor, gate_index: torch.Tensor
    ) -> torch.Tensor:
        """``x[n] @ weight[gate_index[n]]`` for ``weight`` of shape ``[G, in, E]``.

        One gate: a plain matmul. At most ``G`` samples (e.g. one env stepping): each sample's
        weight is gathered and applied with one ``bmm``. More samples: all gates' outputs in one
        broadcast matmul, then the row of each sample's gate is gathered (``G`` is the number of
        options/components, small, so this beats copying ``N`` weights of size ``in * E``).
        ``torch.matmul`` rather than ``einsum``: same kernel, a third of the dispatch cost at
        batch 1.
        """
        if self.num_gates == 1:
            return x @ weight[0]
        if x.shape[0] <= self.num_gates:
            return torch.bmm(x.unsqueeze(1), weight.index_select(0, gate_index)).squeeze(1)
        all_gates = torch.matmul(x, weight)  # [G, N, E]
        index = gate_index.view(1, -1, 1).expand(1, -1, weight.shape[-1])
        return all_gates.gather(0, index).squeeze(0)

    def _add_noise(
        self,
        x: torch.Tensor,
        clean: torch.Tensor,
        noise_weight: torch.Tensor | None,
        gate_index: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Shazeer et al.'s noisy logits ``clean + eps * softplus(x W_noise)`` in training mode.

        Returns ``(noisy, noise_std)``, or ``(clean, None)`` without noise (eval mode, or a gate
        built with ``noisy_gating=False``, whose ``noise_weight`` is ``None``).
        """
        if noise_weight is None or not self.training:
            return clean, None
        noise_std = F.softplus(self._per_sample_linear(x, noise_weight, gate_index)) + 1e-2
        return torch.addcmul(clean, torch.randn_like(clean), noise_std), noise_std

    def _balance(self, per_sample: torch.Tensor, gate_index: torch.Tensor) -> torch.Tensor:
        """cv² over experts of ``per_sample [N, E]`` summed per gate, averaged over the gates in use."""
        per_gate = _per_gate_sum(per_sample, gate_index, self.num_gates)
        return _mean_over_used_gates(cv_squared(per_gate), gate_index, self.num_gates)


class _NoisyTopKBase(_GateBase):
    """Arguments shared by the two noisy top-k gates."""

    def __init__(
        self,
        in_features: int,
        num_experts: int,
        k: int,
        num_gates: int,
        noisy_gating: bool,
        importance_weight: float,
        load_weight: float,
    ) -> None:
        super().__init__(in_features, num_experts, num_gates)
        _check_k(k, num_experts)
        self.k = k
        self.noisy_gating = noisy_gating
        self.importance_weight = importance_weight
        self.load_weight = load_weight


class SoftmaxGate(_GateBase):
    """Dense softmax gate: ``g(x) = softmax(x W_g)`` over all experts, one ``W_g`` per gate.

    Examples:
        >>> import torch
        >>> gate = SoftmaxGate(in_features=3, num_experts=4, num_gates=2)
        >>> out = gate(torch.randn(5, 3), torch.tensor([0, 1, 1, 0, 1]))
        >>> out.weights.shape, bool(torch.allclose(out.weights.sum(-1), torch.ones(5)))
        (torch.Size([5, 4]), True)
    """

    def __init__(self, in_features: int, num_experts: int, num_gates: int = 1) -> None:
        super().__init__(in_features, num_experts, num_gates)
        self.weight = nn.Parameter(torch.empty(num_gates, in_features, num_experts))
        nn.init.normal_(self.weight, std=1.0 / math.sqrt(in_features))

    def forward(self, x: torch.Tensor, gate_index: torch.Tensor) -> GateOutput:
        logits = self._per_sample_linear(x, self.weight, gate_index)
        return GateOutput(None, logits.softmax(-1), x.new_zeros(()))


class NoisyTopKGate(_NoisyTopKBase):
    """Noisy top-k gating (Shazeer et al. 2017, eqs. 3-9), one parameter set per gate.

    ``H(x)_i = (x W_g)_i + eps * softplus((x W_noise)_i)`` during training (no noise in eval
    mode), ``G(x) = softmax(KeepTopK(H(x), k))``. The balancing loss is
    ``w_importance * cv²(importance) + w_load * cv²(load)`` with the smooth load estimator.

    Args:
        in_features: gate input width.
        num_experts: number of experts ``K``.
        k: experts selected per sample, ``1 <= k <= K``.

    Keyword Args:
        num_gates: independent gates (e.g. one per option).
        noisy_gating: add learned Gaussian noise in training mode.
        importance_weight, load_weight: weights of the two balancing terms.

    Examples:
        >>> import torch
        >>> gate = NoisyTopKGate(in_features=3, num_experts=8, k=2)
        >>> out = gate(torch.randn(5, 3), torch.zeros(5, dtype=torch.long))
        >>> out.indices.shape, out.weights.shape
        (torch.Size([5, 2]), torch.Size([5, 2]))
    """

    def __init__(
        self,
        in_features: int,
        num_experts: int,
        k: int,
        *,
        num_gates: int = 1,
        noisy_gating: bool = True,
        importance_weight: float = 1.0,
        load_weight: float = 1.0,
    ) -> None:
        super().__init__(
            in_features, num_experts, k, num_gates, noisy_gating, importance_weight, load_weight
        )
        # Shazeer et al. initialise the gate at zero: uniform routing at the start.
        self.weight = nn.Parameter(torch.zeros(num_gates, in_features, num_experts))
        if noisy_gating:
            self.noise_weight = nn.Parameter(torch.zeros(num_gates, in_features, num_experts))
        else:
            self.register_parameter("noise_weight", None)

    def forward(self, x: torch.Tensor, gate_index: torch.Tensor) -> GateOutput:
        clean = self._per_sample_linear(x, self.weight, gate_index)
        noisy, noise_std = self._add_noise(x, clean, self.noise_weight, gate_index)
        if not torch.is_grad_enabled():
            # Nothing to train (e.g. collection): no load estimate, so no (k+1)-th value.
            top_values, indices = noisy.topk(self.k, dim=-1)
            return GateOutput(indices, top_values.softmax(-1), clean.new_zeros(()))
        top_count = min(self.k + 1, self.num_experts)
        top_values, top_indices = noisy.topk(top_count, dim=-1)
        indices = top_indices[:, : self.k]
        weights = top_values[:, : self.k].softmax(-1)
        loss = self._balancing_loss(
            clean, noisy, noise_std, top_values, indices, weights, gate_index
        )
        return GateOutput(indices, weights, loss)

    def _balancing_loss(
        self, clean, noisy, noise_std, top_values, indices, weights, gate_index
    ) -> torch.Tensor:
        importance = _importance_loss(
            indices, weights, gate_index, self.num_gates, self.num_experts
        )
        if noise_std is not None and self.k < self.num_experts:
            load = smooth_load(clean, noisy, noise_std, top_values, self.k)
        else:
            # Without noise the load is a count and has no gradient; Shazeer et al. then use
            # the count as a non-differentiable diagnostic only. Here it still enters as a value.
            load = torch.zeros_like(clean).scatter(-1, indices, 1.0)
        load_loss = self._balance(load, gate_index)
        return self.importance_weight * importance + self.load_weight * load_loss


def _check_k(k: int, num_experts: int) -> None:
    if not isinstance(k, int) or isinstance(k, bool):
        raise TypeError(f"k must be an int in [1, num_experts={num_experts}], got {k!r}.")
    if not 1 <= k <= num_experts:
        raise ValueError(f"k must be in [1, num_experts={num_experts}], got k={k}.")
