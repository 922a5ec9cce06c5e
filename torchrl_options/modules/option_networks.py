"""Option-indexed networks: per-option dense MLPs and per-option-gated MoE (paper Fig. 1).

Both return the outputs of *every* option, ``[*B, num_options, out]``, or of one option per
sample when an ``option`` tensor ``[*B]`` is given. Options are handled with stacked weights
and ``gather``/batched matmuls, never with a Python loop over options, so that the networks
stay ``torch.vmap``-compatible (TorchRL's critic ensembles vmap them).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_options._indexing import gather_option
from torchrl_options._specs import check_num_options
from torchrl_options.modules.moe import MixtureOfExperts

__all__ = ["OptionwiseMLP", "OptionMoE"]


class OptionwiseMLP(nn.Module):
    """``num_options`` independent MLPs held as stacked weights (dense per-option heads).

    The ablation of the MoE trunk with no sharing between options: option ``w`` has its own
    weights ``W^l_w`` at every layer. All options are evaluated with one batched ``einsum``
    per layer (``n`` times the FLOPs of one MLP, but no loop and no data-dependent shapes).

    Args:
        in_features: input width.
        out_features: output width of each option's MLP.
        num_options: number of options ``n >= 1``.

    Keyword Args:
        num_cells: hidden width. Defaults to 256.
        depth: number of hidden layers. Defaults to 2.
        activation_class: hidden activation. Defaults to ``nn.ReLU``.

    Examples:
        >>> import torch
        >>> net = OptionwiseMLP(5, 3, num_options=4, num_cells=8, depth=1)
        >>> x = torch.randn(7, 5)
        >>> net(x).shape
        torch.Size([7, 4, 3])
        >>> net(x, torch.tensor([0, 1, 2, 3, 0, 1, 2])).shape
        torch.Size([7, 3])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        num_options: int,
        *,
        num_cells: int = 256,
        depth: int = 2,
        activation_class: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        self.num_options = check_num_options(num_options)
        if depth < 0:
            raise ValueError(f"depth must be >= 0, got {depth}.")
        self.in_features = in_features
        self.out_features = out_features
        widths = [in_features] + [num_cells] * depth + [out_features]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(widths[:-1], widths[1:]):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default init, option by option
            self.weights.append(
                nn.Parameter(torch.empty(num_options, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(
                nn.Parameter(torch.empty(num_options, fan_out).uniform_(-bound, bound))
            )
        self.activation = activation_class()

    def forward(self, x: torch.Tensor, option: torch.Tensor | None = None) -> torch.Tensor:
        """``x [*B, in]`` -> ``[*B, n, out]``, or ``[*B, out]`` for the given ``option [*B]``."""
        h = torch.einsum("...i,nio->...no", x, self.weights[0]) + self.biases[0]
        for weight, bias in zip(self.weights[1:], self.biases[1:]):
            h = torch.einsum("...ni,nio->...no", self.activation(h), weight) + bias
        return h if option is None else gather_option(h, option, dim=-2)


class OptionMoE(nn.Module):
    """A :class:`MixtureOfExperts` with one gate per option over experts shared by all options.

    Paper Fig. 1: each intra-option policy ``pi_w`` is one MoE network, ``y = sum_k g^w_k(x) e_k(x)``
    (eq. 5), the experts ``e_k`` are shared across options, the gate ``g^w`` belongs to option
    ``w``. With ``option`` given, each sample is routed by its own option's gate; without it
    every option's output is computed (the input is expanded to ``[*B, n, in]`` and routed
    through gate ``0 .. n-1``), which is what heads that output one value per option need.

    Args:
        in_features: input width.
        out_features: output width.
        num_options: number of options (= number of gates).

    Keyword Args:
        num_experts: number of shared experts ``K``. Defaults to 16.
        k: experts per sample (``None``: dense softmax gate). Defaults to 2.
        num_cells: hidden width of every expert. Defaults to 256.
        noisy_gating: Shazeer noisy top-k in training mode. Defaults to ``True``.
        **moe_kwargs: forwarded to :class:`MixtureOfExperts` (``gate``, ``dispatch``, ...).

    Examples:
        >>> import torch
        >>> net = OptionMoE(5, 3, num_options=4, num_experts=8, k=2, num_cells=16)
        >>> x = torch.randn(7, 5)
        >>> net(x).shape
        torch.Size([7, 4, 3])
        >>> net(x, torch.zeros(7, dtype=torch.long)).shape
        torch.Size([7, 3])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        num_options: int,
        *,
        num_experts: int = 16,
        k: int | None = 2,
        num_cells: int = 256,
        noisy_gating: bool = True,
        **moe_kwargs,
    ) -> None:
        super().__init__()
        self.num_options = check_num_options(num_options)
        self.in_features = in_features
        self.out_features = out_features
        self.moe = MixtureOfExperts(
            in_features,
            out_features,
            num_experts,
            k,
            hidden_features=num_cells,
            num_gates=num_options,
            noisy_gating=noisy_gating,
            **moe_kwargs,
        )

    def forward(self, x: torch.Tensor, option: torch.Tensor | None = None) -> torch.Tensor:
        """``x [*B, in]`` -> ``[*B, n, out]``, or ``[*B, out]`` for the given ``option [*B]``."""
        if option is not None:
            return self.moe(x, option)
        n = self.num_options
        x_all = x.unsqueeze(-2).expand(*x.shape[:-1], n, x.shape[-1])
        gate_index = torch.arange(n, device=x.device).expand(x_all.shape[:-1])
        return self.moe(x_all, gate_index)
