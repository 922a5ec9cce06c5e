"""A bank of two-layer MLP experts held as stacked parameters (paper §4.3).

The experts are not a ``ModuleList``: their weights are four stacked tensors so that any subset
of experts runs as one batched matmul, with no Python loop over experts.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_options._specs import check_positive_int

__all__ = ["ExpertBank"]


class _SparseRowGather(torch.autograd.Function):
    """``param.index_select(0, index)`` whose backward is a sparse COO gradient.

    ``F.embedding(sparse=True)`` does the same for 2-D weights only; the experts' weights are
    3-D (``[K, in, hidden]``), so the gradient is built as a hybrid sparse tensor here: one
    sparse dimension (the expert) and dense trailing dimensions. ``O(N k)`` memory, not ``O(K)``.
    """

    @staticmethod
    def forward(param: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return param.index_select(0, index)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        param, index = inputs
        ctx.save_for_backward(index)
        ctx.param_shape = param.shape

    @staticmethod
    def backward(ctx, grad_output: torch.Tensor):
        (index,) = ctx.saved_tensors
        grad = torch.sparse_coo_tensor(
            index.unsqueeze(0), grad_output, ctx.param_shape, check_invariants=False
        )
        return grad, None


class ExpertBank(nn.Module):
    """``K`` experts ``e_i(x) = W2_i act(W1_i x + b1_i) + b2_i`` with stacked weights.

    Args:
        in_features: expert input width.
        out_features: expert output width.
        num_experts: number of experts ``K``.

    Keyword Args:
        hidden_features: hidden width of every expert.
        activation_class: hidden non-linearity.
        sparse_grad: when ``True``, :meth:`forward_selected` gathers the selected experts'
            weights with ``F.embedding(..., sparse=True)``, so backward produces sparse
            gradients of size ``O(N k)`` instead of dense ``[K, ...]`` ones. This is what makes a
            training step independent of ``K`` for thousands of experts; such parameters need an
            optimizer that accepts sparse gradients (``torch.optim.SGD``,
            ``torch.optim.SparseAdam``). With the default ``False`` any optimizer works.

    Examples:
        >>> import torch
        >>> bank = ExpertBank(3, 2, num_experts=4, hidden_features=5)
        >>> x = torch.randn(6, 3)
        >>> bank.forward_all(x).shape
        torch.Size([6, 4, 2])
        >>> bank.forward_selected(x, torch.tensor([[0, 3]] * 6)).shape
        torch.Size([6, 2, 2])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        num_experts: int,
        *,
        hidden_features: int = 64,
        activation_class: type[nn.Module] = nn.ReLU,
        sparse_grad: bool = False,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        for name, value in (
            ("in_features", in_features),
            ("out_features", out_features),
            ("num_experts", num_experts),
            ("hidden_features", hidden_features),
        ):
            check_positive_int(name, value)
        self.in_features = in_features
        self.out_features = out_features
        self.num_experts = num_experts
        self.hidden_features = hidden_features
        self.sparse_grad = sparse_grad
        self.activation = activation_class()
        factory = {"device": device, "dtype": dtype}
        self.weight1 = nn.Parameter(
            torch.empty(num_experts, in_features, hidden_features, **factory)
        )
        self.bias1 = nn.Parameter(torch.empty(num_experts, hidden_features, **factory))
        self.weight2 = nn.Parameter(
            torch.empty(num_experts, hidden_features, out_features, **factory)
        )
        self.bias2 = nn.Parameter(torch.empty(num_experts, out_features, **factory))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Same distribution as nn.Linear's default init, expert by expert.
        for weight, bias, fan_in in (
            (self.weight1, self.bias1, self.in_features),
            (self.weight2, self.bias2, self.hidden_features),
        ):
            bound = 1.0 / math.sqrt(fan_in)
            nn.init.uniform_(weight, -bound, bound)
            nn.init.uniform_(bias, -bound, bound)

    def forward_all(self, x: torch.Tensor) -> torch.Tensor:
        """Every expert on every sample: ``[N, in] -> [N, K, out]`` (cost ``O(K)``)."""
        hidden = self.activation(torch.einsum("ni,kih->nkh", x, self.weight1) + self.bias1)
        return torch.einsum("nkh,kho->nko", hidden, self.weight2) + self.bias2

    def _gather(self, param: torch.Tensor, flat_indices: torch.Tensor) -> torch.Tensor:
        if self.sparse_grad and torch.is_grad_enabled() and param.requires_grad:
            return _SparseRowGather.apply(param, flat_indices)
        return param.index_select(0, flat_indices)

    def forward_selected(self, x: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
        """Selected experts only: ``x [N, in]``, ``indices [N, k]`` -> ``[N, k, out]``.

        The ``N * k`` selected experts' weights are gathered and applied with two batched
        matmuls, so the cost follows ``k``, not ``K``.
        """
        n, k = indices.shape
        flat = indices.reshape(-1)
        w1 = self._gather(self.weight1, flat)  # [N k, in, hidden]
        b1 = self._gather(self.bias1, flat).unsqueeze(1)  # [N k, 1, hidden]
        w2 = self._gather(self.weight2, flat)
        b2 = self._gather(self.bias2, flat).unsqueeze(1)
        x_rep = x.unsqueeze(1).expand(n, k, self.in_features).reshape(n * k, 1, self.in_features)
        # baddbmm: bias and product in one kernel.
        hidden = self.activation(torch.baddbmm(b1, x_rep, w1))
        out = torch.baddbmm(b2, hidden, w2)
        return out.view(n, k, self.out_features)

    def extra_repr(self) -> str:
        return (
            f"num_experts={self.num_experts}, in_features={self.in_features}, "
            f"hidden_features={self.hidden_features}, out_features={self.out_features}, "
            f"sparse_grad={self.sparse_grad}"
        )
