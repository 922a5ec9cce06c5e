"""Intra-option policies pi_w(a|s): a squashed-Gaussian ProbabilisticActor indexed by the option.

Paper §3.3 (eq. 16) and Fig. 1: each intra-option policy is a ``TanhNormal`` whose parameters
come from a Mixture of Experts with one gate per option and experts shared across options
(``backbone="moe"``), or, for the ablation without sharing, from per-option dense MLPs
(``backbone="per_option"``).
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_options._specs import check_action_spec, check_num_options, feature_dim
from torchrl_options.modules.option_networks import OptionMoE, OptionwiseMLP

__all__ = [
    "IntraOptionPolicyNet",
    "LeadingFeatures",
    "make_intra_option_actor",
    "option_actor_from_net",
    "make_squashed_gaussian_actor",
]


Backbone = Literal["moe", "per_option"]


class IntraOptionPolicyNet(nn.Module):
    """``(observation, option) -> (loc, scale)`` of the squashed Gaussian of option ``option``.

    Args:
        observation_dim: observation width.
        action_dim: action width.
        num_options: number of options ``n >= 1``.

    Keyword Args:
        backbone: ``"moe"`` (one :class:`~torchrl_options.modules.MixtureOfExperts`, a gate per
            option, experts shared; each expert is ``Linear -> ReLU -> Linear``, paper §4.3) or
            ``"per_option"`` (:class:`OptionwiseMLP`: dense weights per option, no sharing).
            Defaults to ``"moe"``.
        num_experts: experts ``K`` of the MoE. Defaults to 16.
        k: experts per sample (``None``: dense softmax gate). Defaults to 2.
        num_cells: hidden width (of every expert, or of the per-option MLPs). Defaults to 256.
        depth: hidden layers of the per-option MLPs; the default 1 gives each option exactly the
            shape of one expert. Ignored by the MoE backbone.
        noisy_gating: noisy top-k gating in training mode. Defaults to ``True``.
        scale_mapping, scale_lb: passed to ``NormalParamExtractor``.
        moe_kwargs: extra :class:`MixtureOfExperts` arguments (``gate``, ``sparse_grad``, ...).

    Examples:
        >>> import torch
        >>> net = IntraOptionPolicyNet(5, 1, num_options=4, num_experts=8, k=2, num_cells=32)
        >>> loc, scale = net(torch.randn(3, 5), torch.tensor([0, 1, 3]))
        >>> loc.shape, bool((scale > 0).all())
        (torch.Size([3, 1]), True)
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        num_options: int,
        *,
        backbone: Backbone = "moe",
        num_experts: int = 16,
        k: int | None = 2,
        num_cells: int = 256,
        depth: int = 1,
        noisy_gating: bool = True,
        scale_mapping: str = "biased_softplus_1.0",
        scale_lb: float = 1e-4,
        moe_kwargs: dict | None = None,
    ) -> None:
        super().__init__()
        self.num_options = check_num_options(num_options)
        self.backbone_kind = backbone
        out = 2 * action_dim
        if backbone == "moe":
            self.backbone = OptionMoE(
                observation_dim,
                out,
                num_options,
                num_experts=num_experts,
                k=k,
                num_cells=num_cells,
                noisy_gating=noisy_gating,
                **(moe_kwargs or {}),
            )
        elif backbone == "per_option":
            self.backbone = OptionwiseMLP(
                observation_dim, out, num_options, num_cells=num_cells, depth=depth
            )
        else:
            raise ValueError(f"backbone must be 'moe' or 'per_option', got {backbone!r}.")
        self.param_extractor = NormalParamExtractor(scale_mapping=scale_mapping, scale_lb=scale_lb)

    def forward(
        self, observation: torch.Tensor, option: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.param_extractor(self.backbone(observation, option))


class LeadingFeatures(nn.Module):
    """Calls ``module`` on the first ``num_features`` entries of its first input's last dim.

    What lets an actor ignore what a transform appended to the observation, e.g. the previous
    transition of :class:`~torchrl_options.envs.TransitionContext`, while every other network
    reads the whole of it: the replay and the losses keep one ``observation`` entry, and the
    slice is a view, so it costs nothing. The other inputs (an option index) pass unchanged.

    Args:
        module: the wrapped network, ``(x[..., :num_features], *rest) -> out``.
        num_features: how many leading features it reads, ``>= 1``.

    Examples:
        >>> import torch
        >>> net = LeadingFeatures(torch.nn.Linear(3, 2), 3)
        >>> x = torch.randn(4, 5)
        >>> torch.equal(net(x), net(torch.cat([x[:, :3], torch.randn(4, 2)], -1)))
        True
    """

    def __init__(self, module: nn.Module, num_features: int) -> None:
        super().__init__()
        if isinstance(num_features, bool) or not isinstance(num_features, int) or num_features < 1:
            raise ValueError(f"num_features must be an integer >= 1, got {num_features!r}.")
        self.module = module
        self.num_features = num_features

    def forward(self, x: torch.Tensor, *rest: torch.Tensor):
        if x.shape[-1] < self.num_features:
            raise ValueError(
                f"LeadingFeatures reads the first {self.num_features} features, but its input "
                f"has {x.shape[-1]}."
            )
        return self.module(x[..., : self.num_features], *rest)

    def extra_repr(self) -> str:
        return f"num_features={self.num_features}"


def make_intra_option_actor(
    observation_spec: TensorSpec | int,
    action_spec: TensorSpec,
    num_options: int,
    *,
    backbone: Backbone = "moe",
    num_experts: int = 16,
    k: int | None = 2,
    num_cells: int = 256,
    depth: int = 1,
    noisy_gating: bool = True,
    moe_kwargs: dict | None = None,
    observation_features: int | None = None,
    observation_key: NestedKey = "observation",
    option_key: NestedKey = "option",
    action_key: NestedKey = "action",
) -> ProbabilisticActor:
    """Builds the intra-option actor ``pi_w(a|s)`` (paper eq. 16) as a TorchRL ``ProbabilisticActor``.

    Reads ``(observation, option)``, writes ``loc``, ``scale``, ``action`` and ``action_log_prob``
    (``return_log_prob=True``); ``action = tanh``-squashed Gaussian sample rescaled to the
    bounds of ``action_spec`` (reparametrised, so ``SoftOptionCriticLoss`` differentiates
    through it). In ``DETERMINISTIC`` exploration mode the action is the squashed mean.
    The returned actor carries ``actor.num_options`` for consistency checks.

    Args:
        observation_spec: observation spec (a ``Composite`` holding ``observation_key`` or the
            leaf spec) or the observation width.
        action_spec: ``Bounded`` action spec (or a one-leaf ``Composite``).
        num_options: number of options ``n >= 1``.

    Keyword Args:
        backbone, num_experts, k, num_cells, depth, noisy_gating, moe_kwargs: see
            :class:`IntraOptionPolicyNet`.
        observation_features: read only the first this many features of the observation
            (:class:`LeadingFeatures`), e.g. the state without the previous transition that
            :class:`~torchrl_options.envs.TransitionContext` appended
            (``TransitionContext.state_dim``), so that only the option level and the critics see
            the history. ``None`` (default): the whole observation.
        observation_key, option_key, action_key: tensordict keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> actor = make_intra_option_actor(5, Bounded(-1.0, 1.0, shape=(1,)), 4, num_experts=8, num_cells=32)
        >>> td = actor(TensorDict(observation=torch.randn(3, 5), option=torch.tensor([0, 2, 3]), batch_size=[3]))
        >>> td["action"].shape, td["action_log_prob"].shape
        (torch.Size([3, 1]), torch.Size([3]))
    """
    check_num_options(num_options)
    action_spec = check_action_spec(action_spec)
    observation_dim = feature_dim(observation_spec, observation_key, "observation_spec")
    action_dim = int(action_spec.shape[-1])
    read_dim = observation_dim if observation_features is None else observation_features
    if (
        isinstance(read_dim, bool)
        or not isinstance(read_dim, int)
        or not 1 <= read_dim <= observation_dim
    ):
        raise ValueError(
            f"observation_features must be None or an integer in [1, {observation_dim}] (the "
            f"observation's width), got {observation_features!r}."
        )
    net = IntraOptionPolicyNet(
        read_dim,
        action_dim,
        num_options,
        backbone=backbone,
        num_experts=num_experts,
        k=k,
        num_cells=num_cells,
        depth=depth,
        noisy_gating=noisy_gating,
        moe_kwargs=moe_kwargs,
    )
    if observation_features is not None:
        net = LeadingFeatures(net, observation_features)
    return option_actor_from_net(
        net,
        action_spec,
        num_options,
        observation_dim,
        observation_key=observation_key,
        option_key=option_key,
        action_key=action_key,
    )


def option_actor_from_net(
    net: nn.Module,
    action_spec: TensorSpec,
    num_options: int,
    observation_dim: int,
    *,
    observation_key: NestedKey = "observation",
    option_key: NestedKey = "option",
    action_key: NestedKey = "action",
) -> ProbabilisticActor:
    """The intra-option actor around ``net: (observation, option) -> (loc, scale)``.

    Shared by :func:`make_intra_option_actor` and the policy head of the modular network
    (:func:`~torchrl_options.modules.make_modular_option_heads`).
    """
    module = TensorDictModule(net, in_keys=[observation_key, option_key], out_keys=["loc", "scale"])
    return make_squashed_gaussian_actor(
        module,
        action_spec,
        action_key=action_key,
        num_options=num_options,
        observation_dim=observation_dim,
    )


def make_squashed_gaussian_actor(
    module: TensorDictModule,
    action_spec: TensorSpec,
    *,
    action_key: NestedKey = "action",
    num_options: int | None = None,
    observation_dim: int | None = None,
) -> ProbabilisticActor:
    """TorchRL's ``ProbabilisticActor`` with a ``TanhNormal`` over ``module``'s ``loc``/``scale`` (eq. 16).

    Shared by :func:`make_intra_option_actor`, the modular network's policy head and the
    recipe's SAC baseline (which passes no ``num_options``). ``num_options`` and
    ``observation_dim``, when given, are recorded on the actor for the option builders' checks.
    """
    action_dim = int(action_spec.shape[-1])
    # The env's action spec may carry the env batch dims; the squashing bounds must not.
    low = action_spec.space.low.reshape(-1, action_dim)[0].float()
    high = action_spec.space.high.reshape(-1, action_dim)[0].float()
    while len(action_spec.shape) > 1:
        action_spec = action_spec[0]
    actor = ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=True,
    )
    if num_options is not None:
        actor.num_options = num_options
    if observation_dim is not None:
        actor.observation_dim = observation_dim
    return actor
