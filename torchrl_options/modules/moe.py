"""Mixture-of-Experts layer with experts shared across gates (paper eq. 5, Fig. 1, §4.3).

``y = sum_k g_k(x) e_k(x)``: one :class:`~torchrl_options.modules.experts.ExpertBank` serves
``num_gates`` gates; a per-sample ``gate_index`` (the option, or the component in the modular
option-critic network) picks which gate routes that sample. Sparse gates dispatch only the selected
experts, so the cost of a forward/backward follows ``k``, not the number of experts.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from torchrl_options._specs import check_positive_int
from torchrl_options.modules.experts import ExpertBank
from torchrl_options.modules.gates import GateOutput, NoisyTopKGate, SoftmaxGate
from torchrl_options.modules.product_key_gate import ProductKeyTopKGate

__all__ = ["MixtureOfExperts", "moe_balancing_loss", "moe_expert_usage"]


#: ``dispatch="auto"`` runs every expert up to this many (benchmarks/moe_scaling.py crossover).
DENSE_DISPATCH_MAX_EXPERTS = 64

GateKind = Literal["softmax", "topk", "product_key"]


def _is_functorch_batched(tensor: torch.Tensor) -> bool:
    # Inside torch.vmap (TorchRL's vmapped critic ensembles) the inputs are BatchedTensors;
    # storing them on the module would leak them out of the transform.
    return torch._C._functorch.is_batchedtensor(tensor)


class MixtureOfExperts(nn.Module):
    """Sparse Mixture of Experts with one shared expert bank and ``num_gates`` gates.

    Implements eq. 5 of *Sharing Skills in Continual Learning*, ``y = sum_k g_k(x) e_k(x)``,
    with two-layer MLP experts (§4.3) and a gate per option (Fig. 1): the expert parameters are
    one set whatever the number of gates, each gate has its own parameters.

    Args:
        in_features: expert input width.
        out_features: output width.
        num_experts: number of experts ``K >= 1``.
        k: experts used per sample, ``1 <= k <= K``; ``None`` selects the dense softmax gate.

    Keyword Args:
        hidden_features: hidden width of each expert. Defaults to 64.
        num_gates: number of gates sharing the experts (e.g. ``num_options``). Defaults to 1.
        gate_in_features: gate input width when the gate reads another input than the experts
            (passed as ``gate_input``). Defaults to ``in_features``.
        gate: ``"softmax"`` (dense, the default when ``k is None``), ``"topk"`` (Shazeer et al.
            2017 noisy top-k, the default otherwise; cost of the gate is linear in ``K``) or
            ``"product_key"`` (noisy top-k over product keys, ``O(sqrt(K))``: use it for
            thousands of experts, together with ``sparse_grad=True``).
        noisy_gating: noisy top-k in training mode. Defaults to ``True``.
        dispatch: ``"sparse"`` runs only the selected experts (their weights gathered per
            sample); ``"dense"`` runs every expert and weights them (the same output up to float
            rounding); ``"auto"``: dense for ``num_experts <= 64`` without ``sparse_grad``,
            where ``benchmarks/moe_scaling.py`` measures it faster (also for the update of a
            modular option-critic network), sparse otherwise. The softmax gate is always dense. Defaults to ``"sparse"``.
        sparse_grad: sparse expert gradients (see :class:`ExpertBank`). Defaults to ``False``.
        activation_class: expert hidden activation. Defaults to ``nn.ReLU``.
        importance_weight, load_weight: weights of the balancing loss terms.
        key_dim: query width of the product-key gate.

    The balancing loss of the last forward (importance + load, Shazeer et al. 2017) is
    :meth:`balancing_loss`; a loss module adds ``coef * moe_balancing_loss(network)`` to its
    total after running ``network`` (``SoftOptionCriticLoss`` does so with ``balancing_coef``).
    :meth:`expert_usage` gives the per-gate routing frequencies of the last batch for logging.
    Neither is recorded inside ``torch.vmap``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> moe = MixtureOfExperts(4, 8, num_experts=16, k=2, num_gates=3)
        >>> module = TensorDictModule(moe, in_keys=["observation", "option"], out_keys=["hidden"])
        >>> td = TensorDict({"observation": torch.randn(5, 4), "option": torch.tensor([0, 1, 2, 0, 1])}, [5])
        >>> module(td)["hidden"].shape
        torch.Size([5, 8])
        >>> moe.expert_usage().shape
        torch.Size([3, 16])
        >>> bool(moe.balancing_loss() >= 0)
        True
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        num_experts: int,
        k: int | None = None,
        *,
        hidden_features: int = 64,
        num_gates: int = 1,
        gate_in_features: int | None = None,
        gate: GateKind | None = None,
        noisy_gating: bool = True,
        dispatch: Literal["sparse", "dense", "auto"] = "sparse",
        sparse_grad: bool = False,
        activation_class: type[nn.Module] = nn.ReLU,
        importance_weight: float = 1.0,
        load_weight: float = 1.0,
        key_dim: int = 32,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        check_positive_int("num_experts", num_experts)
        if k is not None and (
            not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= num_experts
        ):
            raise ValueError(
                f"k must be None (dense softmax gate) or an int in [1, num_experts={num_experts}], got {k!r}."
            )
        if gate is None:
            gate = "softmax" if k is None else "topk"
        if gate not in ("softmax", "topk", "product_key"):
            raise ValueError(f"gate must be one of 'softmax', 'topk', 'product_key', got {gate!r}.")
        if gate != "softmax" and k is None:
            raise ValueError(
                f"gate={gate!r} needs k in [1, num_experts={num_experts}], got k=None."
            )
        if dispatch not in ("sparse", "dense", "auto"):
            raise ValueError(f"dispatch must be 'sparse', 'dense' or 'auto', got {dispatch!r}.")
        if dispatch == "auto":
            small = num_experts <= DENSE_DISPATCH_MAX_EXPERTS and not sparse_grad
            dispatch = "dense" if small else "sparse"
        self.in_features = in_features
        self.out_features = out_features
        self.num_experts = num_experts
        self.num_gates = num_gates
        self.k = k if gate != "softmax" else num_experts
        self.gate_kind = gate
        self.dispatch = dispatch
        self.gate_in_features = in_features if gate_in_features is None else gate_in_features
        self.experts = ExpertBank(
            in_features,
            out_features,
            num_experts,
            hidden_features=hidden_features,
            activation_class=activation_class,
            sparse_grad=sparse_grad,
            device=device,
            dtype=dtype,
        )
        balance = {"importance_weight": importance_weight, "load_weight": load_weight}
        if gate == "softmax":
            self.gate = SoftmaxGate(self.gate_in_features, num_experts, num_gates)
        elif gate == "topk":
            self.gate = NoisyTopKGate(
                self.gate_in_features,
                num_experts,
                k,
                num_gates=num_gates,
                noisy_gating=noisy_gating,
                **balance,
            )
        else:
            self.gate = ProductKeyTopKGate(
                self.gate_in_features,
                num_experts,
                k,
                num_gates=num_gates,
                key_dim=key_dim,
                noisy_gating=noisy_gating,
                **balance,
            )
        self.gate.to(device=device, dtype=dtype)
        self._last_balancing_loss: torch.Tensor | None = None
        self._last_usage: torch.Tensor | None = None
        self._last_routing: tuple | None = None

    def _check_inputs(
        self, x: torch.Tensor, gate_index: torch.Tensor | None, gate_input: torch.Tensor | None
    ):
        if x.shape[-1] != self.in_features:
            raise ValueError(
                f"input width must equal in_features={self.in_features}, got x.shape={tuple(x.shape)}."
            )
        batch_shape = x.shape[:-1]
        if gate_input is None:
            if self.gate_in_features != self.in_features:
                raise ValueError(
                    f"gate_in_features={self.gate_in_features} differs from in_features={self.in_features}: "
                    "pass gate_input."
                )
            gate_input = x
        elif gate_input.shape[-1] != self.gate_in_features:
            raise ValueError(
                f"gate_input width must equal gate_in_features={self.gate_in_features}, "
                f"got gate_input.shape={tuple(gate_input.shape)}."
            )
        if gate_index is None:
            if self.num_gates != 1:
                raise ValueError(f"gate_index is required when num_gates={self.num_gates} > 1.")
            gate_index = torch.zeros(batch_shape, dtype=torch.long, device=x.device)
        else:
            dtype = gate_index.dtype
            if dtype.is_floating_point or dtype.is_complex or dtype == torch.bool:
                # .long() would truncate 0.7 to gate 0 without a word: option ids are integers.
                raise TypeError(
                    "gate_index (option) must be an integer tensor (int64 ids in "
                    f"[0, num_gates - 1] = [0, {self.num_gates - 1}]), got dtype={dtype}."
                )
            if gate_index.shape != batch_shape and gate_index.shape == (*batch_shape, 1):
                gate_index = gate_index.squeeze(-1)  # accept [*B, 1] option tensors too
            if gate_index.dtype != torch.int64:
                gate_index = gate_index.long()
            if gate_index.shape != batch_shape:
                gate_index = gate_index.expand(batch_shape)
            if (
                not torch.compiler.is_compiling()
                and not _is_functorch_batched(gate_index)
                and gate_index.numel()
            ):
                if gate_index.numel() == 1:  # one env stepping: one op, not four
                    low = high = int(gate_index)
                else:
                    low, high = int(gate_index.min()), int(gate_index.max())
                if low < 0 or high >= self.num_gates:
                    raise IndexError(
                        f"gate_index (option) must be in [0, num_gates - 1] = [0, {self.num_gates - 1}], "
                        f"got values in [{low}, {high}]."
                    )
        return gate_index, gate_input

    def forward(
        self,
        x: torch.Tensor,
        gate_index: torch.Tensor | None = None,
        gate_input: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Mix the experts: ``[*B, in_features] -> [*B, out_features]``.

        Args:
            x: expert input.
            gate_index: ``[*B]`` (or ``[*B, 1]``) integer gate (option) of each sample, in
                ``[0, num_gates - 1]``; optional when ``num_gates == 1``. Other integer dtypes
                are cast to int64; floating, complex and bool tensors raise ``TypeError`` (a
                cast would truncate 0.7 to gate 0 silently).
            gate_input: gate input, when it differs from ``x``.
        """
        gate_index, gate_input = self._check_inputs(x, gate_index, gate_input)
        batch_shape = x.shape[:-1]
        flat_x = x.reshape(-1, self.in_features)
        flat_gate_input = (
            flat_x if gate_input is x else gate_input.reshape(-1, self.gate_in_features)
        )
        flat_index = gate_index.reshape(-1)
        routing: GateOutput = self.gate(flat_gate_input, flat_index)
        if routing.indices is None:
            out = torch.einsum("ne,neo->no", routing.weights, self.experts.forward_all(flat_x))
        elif self.dispatch == "dense":
            full = torch.zeros_like(flat_x[:, :1]).expand(-1, self.num_experts)
            full = full.scatter(-1, routing.indices, routing.weights)
            selected = torch.zeros_like(full, dtype=torch.bool).scatter(-1, routing.indices, True)
            # unselected experts' outputs zeroed, not multiplied by 0: an inf or NaN there must
            # not reach the output (nor, through 0 * inf, every gradient), as in sparse dispatch
            every = self.experts.forward_all(flat_x).masked_fill(~selected.unsqueeze(-1), 0.0)
            out = torch.einsum("ne,neo->no", full, every)
        else:
            selected = self.experts.forward_selected(flat_x, routing.indices)  # [N, k, out]
            out = torch.bmm(routing.weights.unsqueeze(1), selected).squeeze(1)
        if not _is_functorch_batched(flat_x) and not _is_functorch_batched(routing.weights):
            self._record(routing, flat_index)
        return out.reshape(*batch_shape, self.out_features)

    def _record(self, routing: GateOutput, gate_index: torch.Tensor) -> None:
        # Keep references only: the usage table is built when asked for (expert_usage), so
        # collection pays nothing for statistics nobody reads.
        self._last_balancing_loss = routing.balancing_loss
        self._last_routing = (_detached(routing.indices), _detached(routing.weights), gate_index)
        self._last_usage = None

    def balancing_loss(self) -> torch.Tensor:
        """Importance + load balancing loss of the last forward (a zero tensor if none yet)."""
        if self._last_balancing_loss is None:
            return self.experts.bias2.new_zeros(())
        return self._last_balancing_loss

    def expert_usage(self) -> torch.Tensor:
        """``[num_gates, num_experts]``: share of each gate's routing slots given to each expert
        in the last batch (rows of gates that saw samples sum to one)."""
        if self._last_usage is None and self._last_routing is not None:
            self._last_usage = self._usage_table(*self._last_routing)
        if self._last_usage is None:
            return torch.zeros(self.num_gates, self.num_experts)
        return self._last_usage

    @torch.no_grad()
    def _usage_table(self, indices, weights, gate_index) -> torch.Tensor:
        device = gate_index.device
        counts = torch.zeros(self.num_gates, device=device).index_add_(
            0, gate_index, torch.ones_like(gate_index, dtype=torch.float32)
        )
        usage = torch.zeros(self.num_gates * self.num_experts, device=device)
        if indices is None:  # dense gate: mean gate value
            flat = gate_index.unsqueeze(-1) * self.num_experts + torch.arange(
                self.num_experts, device=device
            )
            usage.index_add_(0, flat.reshape(-1), weights.float().reshape(-1))
        else:  # sparse gate: share of the k routing slots
            flat = gate_index.unsqueeze(-1) * self.num_experts + indices
            usage.index_add_(0, flat.reshape(-1), torch.ones(flat.numel(), device=device))
            counts = counts * self.k
        return usage.view(self.num_gates, self.num_experts) / counts.clamp_min(1.0).unsqueeze(-1)

    def extra_repr(self) -> str:
        return f"gate={self.gate_kind!r}, k={self.k}, num_gates={self.num_gates}, dispatch={self.dispatch!r}"


def _detached(tensor: torch.Tensor | None) -> torch.Tensor | None:
    # No-grad tensors (collection) are kept as they are: one dispatcher call less each.
    return tensor.detach() if tensor is not None and tensor.requires_grad else tensor


def moe_balancing_loss(module: nn.Module) -> torch.Tensor:
    """Sum of :meth:`MixtureOfExperts.balancing_loss` over every MoE layer inside ``module``.

    Call it right after the forward pass whose routing should be balanced.

    Examples:
        >>> import torch
        >>> net = torch.nn.Sequential(MixtureOfExperts(3, 4, 8, k=2), torch.nn.ReLU(), MixtureOfExperts(4, 2, 8, k=2))
        >>> _ = net(torch.randn(16, 3))
        >>> moe_balancing_loss(net).shape
        torch.Size([])
    """
    losses = [m.balancing_loss() for m in module.modules() if isinstance(m, MixtureOfExperts)]
    if not losses:
        param = next(module.parameters(), None)
        return torch.zeros((), device=param.device if param is not None else None)
    return torch.stack([loss.to(losses[0].device) for loss in losses]).sum()


def moe_expert_usage(module: nn.Module) -> dict[str, torch.Tensor]:
    """Submodule name -> ``[num_gates, num_experts]`` routing frequencies of the last batch."""
    return {
        name: m.expert_usage()
        for name, m in module.named_modules()
        if isinstance(m, MixtureOfExperts)
    }
