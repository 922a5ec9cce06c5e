"""Product-key top-k gate: exact noisy top-k over ``K = n1 * n2`` experts in ``O(sqrt(K))``.

Lample et al. 2019, "Large Memory Layers with Product Keys", applied as a gate of
:class:`~torchrl_options.modules.MixtureOfExperts` with Shazeer et al.'s (2017) noise and
balancing losses per factor; what lets a layer scale to thousands of experts (paper §4.3).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_options.modules.gates import (
    GateOutput,
    _importance_loss,
    _NoisyTopKBase,
    smooth_load,
)

__all__ = ["ProductKeyTopKGate"]


def _factor(num_experts: int) -> tuple[int, int]:
    """``K = n1 * n2`` with ``n1`` the largest divisor of ``K`` not above ``sqrt(K)``."""
    n1 = int(math.isqrt(num_experts))
    while num_experts % n1:
        n1 -= 1
    return n1, num_experts // n1


class ProductKeyTopKGate(_NoisyTopKBase):
    """Noisy top-k gate over product keys: ``O(sqrt(K))`` per sample (Lample et al. 2019).

    The experts are laid on an ``n1 x n2`` grid (``K = n1 * n2``, ``n1`` the largest divisor of
    ``K`` not above ``sqrt(K)``). For each gate, a query ``q = x W_q`` is split in two halves,
    each scored against its own set of sub-keys: ``s1 = q1 K1^T`` (``n1`` scores) and
    ``s2 = q2 K2^T`` (``n2`` scores). The logit of expert ``(i, j)`` is ``s1_i + s2_j``; since it
    is a sum, the exact top-k over all ``K`` experts lies among the ``k x k`` pairs of each
    factor's top-k, so the gate never builds a ``K``-wide vector. Noise (training mode) is
    added per factor as in Shazeer et al., and the balancing loss is the importance cv² over the
    selected experts plus, per factor, the importance and smooth-load cv² of the factor scores.

    Args:
        in_features: gate input width.
        num_experts: number of experts ``K``.
        k: experts selected per sample.

    Keyword Args:
        num_gates: independent gates (one per option/component), each with its own query
            projection and sub-keys.
        key_dim: query width (split in two halves).
        noisy_gating, importance_weight, load_weight: as in :class:`NoisyTopKGate`.

    Examples:
        >>> import torch
        >>> gate = ProductKeyTopKGate(in_features=16, num_experts=4096, k=2, num_gates=3)
        >>> out = gate(torch.randn(5, 16), torch.tensor([0, 1, 2, 0, 1]))
        >>> out.indices.shape, int(out.indices.max()) < 4096
        (torch.Size([5, 2]), True)
    """

    def __init__(
        self,
        in_features: int,
        num_experts: int,
        k: int,
        *,
        num_gates: int = 1,
        key_dim: int = 32,
        noisy_gating: bool = True,
        importance_weight: float = 1.0,
        load_weight: float = 1.0,
    ) -> None:
        super().__init__(
            in_features, num_experts, k, num_gates, noisy_gating, importance_weight, load_weight
        )
        if key_dim < 2 or key_dim % 2:
            raise ValueError(f"key_dim must be an even int >= 2, got {key_dim}.")
        self.grid = _factor(num_experts)
        half = key_dim // 2
        self.query = nn.Parameter(torch.empty(num_gates, in_features, key_dim))
        nn.init.normal_(self.query, std=1.0 / math.sqrt(in_features))
        self.keys1 = nn.Parameter(torch.randn(num_gates, half, self.grid[0]) / math.sqrt(half))
        self.keys2 = nn.Parameter(torch.randn(num_gates, half, self.grid[1]) / math.sqrt(half))
        if noisy_gating:
            self.noise1 = nn.Parameter(torch.zeros(num_gates, in_features, self.grid[0]))
            self.noise2 = nn.Parameter(torch.zeros(num_gates, in_features, self.grid[1]))
        else:
            self.register_parameter("noise1", None)
            self.register_parameter("noise2", None)

    def _factor_scores(self, x, q, keys, noise_weight, gate_index):
        clean = self._per_sample_linear(q, keys, gate_index)
        noisy, std = self._add_noise(x, clean, noise_weight, gate_index)
        return clean, noisy, std

    def forward(self, x: torch.Tensor, gate_index: torch.Tensor) -> GateOutput:
        q = self._per_sample_linear(x, self.query, gate_index)
        q1, q2 = q.chunk(2, dim=-1)
        clean1, noisy1, std1 = self._factor_scores(x, q1, self.keys1, self.noise1, gate_index)
        clean2, noisy2, std2 = self._factor_scores(x, q2, self.keys2, self.noise2, gate_index)
        n1, n2 = self.grid
        k1, k2 = min(self.k, n1), min(self.k, n2)
        top1, idx1 = noisy1.topk(min(k1 + 1, n1), dim=-1)
        top2, idx2 = noisy2.topk(min(k2 + 1, n2), dim=-1)
        pair_scores = (top1[:, :k1, None] + top2[:, None, :k2]).flatten(1)  # [N, k1 * k2]
        best, flat = pair_scores.topk(self.k, dim=-1)
        row = idx1.gather(1, flat // k2)
        col = idx2.gather(1, flat % k2)
        indices = row * n2 + col
        weights = best.softmax(-1)
        if not torch.is_grad_enabled():  # nothing to train (e.g. collection)
            return GateOutput(indices, weights, q.new_zeros(()))
        loss = self.importance_weight * _importance_loss(
            indices, weights, gate_index, self.num_gates, self.num_experts
        )
        for clean, noisy, std, top, kf, nf in (
            (clean1, noisy1, std1, top1, k1, n1),
            (clean2, noisy2, std2, top2, k2, n2),
        ):
            if nf == 1:
                continue
            # Factor-level importance keeps every row/column of the grid in use.
            loss = loss + self.importance_weight * self._balance(clean.softmax(-1), gate_index)
            if std is not None and kf < nf:
                load = smooth_load(clean, noisy, std, top, kf)
                loss = loss + self.load_weight * self._balance(load, gate_index)
        return GateOutput(indices, weights, loss)
