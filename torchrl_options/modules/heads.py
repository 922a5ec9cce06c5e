"""Option heads: termination beta_w(s), inter-option critic Q_psi(s, .), intra-option critic Q_phi(s, ., a).

Each head outputs one value per option, ``[*B, num_options]`` (DESIGN.md §3), from a shared
dense MLP with ``n`` outputs (``backbone="mlp"``, the option-critic default), per-option dense
MLPs (``"per_option"``) or a Mixture of Experts with a gate per option (``"moe"``). The heads
are pure functions of their inputs (no in-place ops, no data-dependent control flow) so
``SoftOptionCriticLoss`` can vmap them over critic ensembles.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import MLP

from torchrl_options._specs import check_action_spec, check_num_options, feature_dim
from torchrl_options.modules.option_networks import OptionMoE, OptionwiseMLP

__all__ = [
    "OptionHeadNet",
    "make_termination_head",
    "make_option_value_critic",
    "make_intra_option_critic",
]


HeadBackbone = Literal["mlp", "per_option", "moe"]


class OptionHeadNet(nn.Module):
    """``inputs -> [*B, num_options]``: one scalar per option, inputs concatenated on the last dim.

    Args:
        in_features: width of the concatenated inputs.
        num_options: number of options ``n >= 1``.

    Keyword Args:
        backbone: ``"mlp"`` (one MLP with ``n`` outputs), ``"per_option"`` (an MLP per option,
            stacked weights) or ``"moe"`` (MoE, one gate per option, shared experts; all ``n``
            gates are evaluated). Defaults to ``"mlp"``.
        num_cells: hidden width. Defaults to 256.
        depth: hidden layers of the dense backbones. Defaults to 2.
        num_experts, k, noisy_gating, moe_kwargs: MoE backbone settings (see
            :class:`~torchrl_options.modules.MixtureOfExperts`). ``noisy_gating`` defaults to
            ``False`` here: noise inside a vmapped critic ensemble needs
            ``randomness="different"``.
        output_activation: applied to the output (``nn.Sigmoid`` for terminations).

    Examples:
        >>> import torch
        >>> head = OptionHeadNet(6, num_options=4, backbone="per_option", num_cells=8)
        >>> head(torch.randn(3, 5), torch.randn(3, 1)).shape
        torch.Size([3, 4])
    """

    def __init__(
        self,
        in_features: int,
        num_options: int,
        *,
        backbone: HeadBackbone = "mlp",
        num_cells: int = 256,
        depth: int = 2,
        num_experts: int = 16,
        k: int | None = 2,
        noisy_gating: bool = False,
        moe_kwargs: dict | None = None,
        output_activation: type[nn.Module] | None = None,
    ) -> None:
        super().__init__()
        self.num_options = check_num_options(num_options)
        self.in_features = in_features
        self.backbone_kind = backbone
        if backbone == "mlp":
            self.backbone = MLP(
                in_features=in_features,
                out_features=num_options,
                depth=depth,
                num_cells=num_cells,
                activation_class=nn.ReLU,
            )
        elif backbone == "per_option":
            self.backbone = OptionwiseMLP(
                in_features, 1, num_options, num_cells=num_cells, depth=depth
            )
        elif backbone == "moe":
            self.backbone = OptionMoE(
                in_features,
                1,
                num_options,
                num_experts=num_experts,
                k=k,
                num_cells=num_cells,
                noisy_gating=noisy_gating,
                **(moe_kwargs or {}),
            )
        else:
            raise ValueError(f"backbone must be 'mlp', 'per_option' or 'moe', got {backbone!r}.")
        self.output_activation = (
            output_activation() if output_activation is not None else nn.Identity()
        )

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, dim=-1)
        if self.backbone_kind == "mlp":
            out = self.backbone(x)
        else:
            out = self.backbone(x).squeeze(-1)  # [*B, n, 1] -> [*B, n]
        return self.output_activation(out)


def option_head_module(
    net: nn.Module, in_keys: list[NestedKey], out_key: NestedKey, num_options: int
) -> TensorDictModule:
    """A head's ``TensorDictModule``, carrying ``num_options`` for the policy builders' checks
    (also used for the modular network's heads)."""
    module = TensorDictModule(net, in_keys=in_keys, out_keys=[out_key])
    module.num_options = num_options
    return module


def _build_head(
    in_features: int, num_options: int, in_keys: list[NestedKey], out_key: NestedKey, **net_kwargs
) -> TensorDictModule:
    net = OptionHeadNet(in_features, num_options, **net_kwargs)
    return option_head_module(net, in_keys, out_key, num_options)


def make_termination_head(
    observation_spec: TensorSpec | int,
    num_options: int,
    *,
    backbone: HeadBackbone = "mlp",
    num_cells: int = 256,
    depth: int = 2,
    observation_key: NestedKey = "observation",
    termination_key: NestedKey = "termination_prob",
    **net_kwargs,
) -> TensorDictModule:
    """Termination functions ``beta_w(s)`` of every option: ``observation -> termination_prob [*B, n]``.

    A sigmoid over one logit per option (paper §2, eq. 17 trains it).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> head = make_termination_head(5, num_options=4, num_cells=16)
        >>> beta = head(TensorDict(observation=torch.randn(3, 5), batch_size=[3]))["termination_prob"]
        >>> beta.shape, bool(((beta > 0) & (beta < 1)).all())
        (torch.Size([3, 4]), True)
    """
    return _build_head(
        feature_dim(observation_spec, observation_key, "observation_spec"),
        num_options,
        [observation_key],
        termination_key,
        backbone=backbone,
        num_cells=num_cells,
        depth=depth,
        output_activation=nn.Sigmoid,
        **net_kwargs,
    )


def make_option_value_critic(
    observation_spec: TensorSpec | int,
    num_options: int,
    *,
    backbone: HeadBackbone = "mlp",
    num_cells: int = 256,
    depth: int = 2,
    observation_key: NestedKey = "observation",
    option_value_key: NestedKey = "option_value",
    **net_kwargs,
) -> TensorDictModule:
    """Inter-option critic ``Q_psi(s, .)``: ``observation -> option_value [*B, n]`` (paper eq. 10, 14).

    The policy over options is epsilon-greedy on these values (:class:`OptionSelector`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_option_value_critic(5, num_options=4, num_cells=16)
        >>> critic(TensorDict(observation=torch.randn(3, 5), batch_size=[3]))["option_value"].shape
        torch.Size([3, 4])
    """
    return _build_head(
        feature_dim(observation_spec, observation_key, "observation_spec"),
        num_options,
        [observation_key],
        option_value_key,
        backbone=backbone,
        num_cells=num_cells,
        depth=depth,
        **net_kwargs,
    )


def make_intra_option_critic(
    observation_spec: TensorSpec | int,
    action_spec: TensorSpec | int,
    num_options: int,
    *,
    backbone: HeadBackbone = "mlp",
    num_cells: int = 256,
    depth: int = 2,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    intra_option_value_key: NestedKey = "intra_option_value",
    **net_kwargs,
) -> TensorDictModule:
    """Intra-option critic ``Q_phi(s, ., a)``: ``(observation, action) -> intra_option_value [*B, n]`` (eq. 11, 15).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> critic = make_intra_option_critic(5, Bounded(-1.0, 1.0, shape=(1,)), num_options=4, num_cells=16)
        >>> td = TensorDict(observation=torch.randn(3, 5), action=torch.rand(3, 1), batch_size=[3])
        >>> critic(td)["intra_option_value"].shape
        torch.Size([3, 4])
    """
    observation_dim = feature_dim(observation_spec, observation_key, "observation_spec")
    if isinstance(action_spec, int) and not isinstance(action_spec, bool):
        action_dim = feature_dim(action_spec, action_key, "action_spec")
    else:
        action_dim = int(check_action_spec(action_spec).shape[-1])
    return _build_head(
        observation_dim + action_dim,
        num_options,
        [observation_key, action_key],
        intra_option_value_key,
        backbone=backbone,
        num_cells=num_cells,
        depth=depth,
        **net_kwargs,
    )
