"""Modular option-critic network (paper §4.3): shared expert banks per layer, a gate per component.

"At each layer a shared set of modules that are shared among each component. Then for each
component pi_Omega, pi_w, and beta_w we learn a gating network specific to each component at
each layer." Each layer ``l`` is one :class:`~torchrl_options.modules.MixtureOfExperts` whose
``num_gates`` is the number of (component, option) gates: the inter-option values have one
gate, every intra-option policy ``pi_w`` one gate, every termination ``beta_w`` one gate. The
amount of sharing between skills is then learned by the gates. ``sharing`` switches between

* ``"components"``: one expert bank per layer for every component (the paper's design);
* ``"options"``: one bank per layer *per component*, shared only by that component's options;
* ``"none"``: no experts, no gates, each (component, option) has its own dense MLP.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import ProbabilisticActor

from torchrl_options._specs import (
    check_action_spec,
    check_num_options,
    check_positive_int,
    feature_dim,
)
from torchrl_options.modules.heads import option_head_module
from torchrl_options.modules.moe import MixtureOfExperts
from torchrl_options.modules.option_actor import option_actor_from_net
from torchrl_options.modules.option_networks import OptionwiseMLP

__all__ = ["ModularOptionNetwork", "ModularOptionHeads", "make_modular_option_heads", "COMPONENTS"]


Sharing = Literal["components", "options", "none"]
COMPONENTS = ("option_value", "policy", "termination")


class _Trunk(nn.Module):
    """One component's path through the layers: ``h_l = act(MoE_l(h_{l-1}, offset + gate))``."""

    def __init__(
        self, layers: nn.ModuleList | OptionwiseMLP, gate_offset: int, activation: nn.Module
    ) -> None:
        super().__init__()
        self.layers = layers
        self.gate_offset = gate_offset
        self.activation = activation

    def forward(self, x: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
        if isinstance(self.layers, OptionwiseMLP):  # sharing="none": dense per-gate MLPs
            return self.activation(self.layers(x, gate))
        index = gate + self.gate_offset
        for layer in self.layers:
            x = self.activation(layer(x, index))
        return x


class _OptionValueNet(nn.Module):
    """``observation -> option_value [*B, n]`` through the single inter-option gate."""

    def __init__(self, trunk: _Trunk, readout: OptionwiseMLP) -> None:
        super().__init__()
        self.trunk, self.readout = trunk, readout

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        gate = torch.zeros(observation.shape[:-1], dtype=torch.long, device=observation.device)
        return self.readout(self.trunk(observation, gate), gate)


class _TerminationNet(nn.Module):
    """``observation -> termination_prob [*B, n]``: every option's gate on the same state."""

    def __init__(self, trunk: _Trunk, readout: OptionwiseMLP, num_options: int) -> None:
        super().__init__()
        self.trunk, self.readout, self.num_options = trunk, readout, num_options

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        n = self.num_options
        x = observation.unsqueeze(-2).expand(*observation.shape[:-1], n, observation.shape[-1])
        gate = torch.arange(n, device=observation.device).expand(x.shape[:-1])
        return torch.sigmoid(self.readout(self.trunk(x, gate), gate).squeeze(-1))


class _PolicyNet(nn.Module):
    """``(observation, option) -> (loc, scale)`` through option ``option``'s gates."""

    def __init__(self, trunk: _Trunk, readout: OptionwiseMLP) -> None:
        super().__init__()
        self.trunk, self.readout = trunk, readout
        self.param_extractor = NormalParamExtractor()

    def forward(
        self, observation: torch.Tensor, option: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        option = option.reshape(observation.shape[:-1]).long()
        return self.param_extractor(self.readout(self.trunk(observation, option), option))


class ModularOptionNetwork(nn.Module):
    """The whole modular option-critic network of paper §4.3 (see the module docstring).

    It holds the agent's components, not a critic alone: the inter-option values ``Q_psi``,
    the intra-option policies ``pi_w`` and the terminations ``beta_w`` (those of
    ``components``). Every component reads the observation; layer ``l`` maps width
    ``d_{l-1}`` to ``num_cells`` with a MoE (experts ``Linear -> ReLU -> Linear``, hidden
    ``expert_hidden``) followed by a ReLU; a per-gate linear readout gives the component's
    output (``n`` inter-option values, ``2 * action_dim`` Gaussian parameters, one
    termination logit). Readouts are per gate and never shared: sharing happens in the expert
    banks.

    Args:
        observation_dim: observation width.
        action_dim: action width (needed when ``"policy"`` is a component).
        num_options: number of options ``n >= 1``.

    Keyword Args:
        components: which of ``("option_value", "policy", "termination")`` the network holds;
            the others are built as standalone heads. Defaults to all three.
        sharing: ``"components"``, ``"options"`` or ``"none"``. Defaults to ``"components"``.
        num_layers: number of layers ``L >= 1``. Defaults to 2.
        num_cells: layer output width. Defaults to 64.
        num_experts: experts per bank ``K``. Defaults to 16.
        k: experts per sample (``None``: dense softmax gates). Defaults to 2.
        expert_hidden: hidden width inside each expert. Defaults to ``num_cells``.
        noisy_gating: noisy top-k in training mode. Defaults to ``True``.
        moe_kwargs: extra :class:`MixtureOfExperts` arguments. ``dispatch`` defaults to
            ``"auto"`` here (dense up to 64 experts: faster for this network's update than
            per-sample weight gathers, most of them under the critics' vmap).

    Attributes:
        banks: ``{"shared": layers}`` (``"components"``), ``{component: layers}`` (``"options"``)
            or ``{component: OptionwiseMLP}`` (``"none"``).
        gate_offsets: first gate index of each component in its bank.
        nets: ``{component: nn.Module}`` with the forward signatures of the standalone heads.

    Examples:
        >>> import torch
        >>> net = ModularOptionNetwork(5, 1, num_options=3, num_layers=2, num_cells=16, num_experts=8)
        >>> net.num_gates  # 1 (option values) + 3 (policies) + 3 (terminations)
        7
        >>> obs = torch.randn(4, 5)
        >>> net.nets["option_value"](obs).shape, net.nets["termination"](obs).shape
        (torch.Size([4, 3]), torch.Size([4, 3]))
        >>> loc, scale = net.nets["policy"](obs, torch.tensor([0, 1, 2, 0]))
        >>> loc.shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        num_options: int,
        *,
        components: Sequence[str] = COMPONENTS,
        sharing: Sharing = "components",
        num_layers: int = 2,
        num_cells: int = 64,
        num_experts: int = 16,
        k: int | None = 2,
        expert_hidden: int | None = None,
        noisy_gating: bool = True,
        moe_kwargs: dict | None = None,
    ) -> None:
        super().__init__()
        self.num_options = check_num_options(num_options)
        components = tuple(components)
        unknown = [c for c in components if c not in COMPONENTS]
        if unknown or not components or len(set(components)) != len(components):
            raise ValueError(
                f"components must be distinct names from {COMPONENTS}, got {components}."
            )
        if sharing not in ("components", "options", "none"):
            raise ValueError(f"sharing must be 'components', 'options' or 'none', got {sharing!r}.")
        self.components = components
        self.sharing = sharing
        self.num_layers = check_positive_int("num_layers", num_layers)
        gates = {"option_value": 1, "policy": num_options, "termination": num_options}
        outs = {"option_value": num_options, "policy": 2 * action_dim, "termination": 1}
        self.gates_per_component = {c: gates[c] for c in components}
        self.num_gates = sum(self.gates_per_component.values())

        def bank(num_gates: int) -> nn.ModuleList:
            widths = [observation_dim] + [num_cells] * num_layers
            return nn.ModuleList(
                MixtureOfExperts(
                    fan_in,
                    fan_out,
                    num_experts,
                    k,
                    hidden_features=expert_hidden or num_cells,
                    num_gates=num_gates,
                    noisy_gating=noisy_gating,
                    **{"dispatch": "auto", **(moe_kwargs or {})},
                )
                for fan_in, fan_out in zip(widths[:-1], widths[1:])
            )

        self.banks = nn.ModuleDict()
        self.gate_offsets: dict[str, int] = {}
        if sharing == "components":
            self.banks["shared"] = bank(self.num_gates)
            offset = 0
            for c in components:
                self.gate_offsets[c] = offset
                offset += gates[c]
        else:
            for c in components:
                self.gate_offsets[c] = 0
                if sharing == "options":
                    self.banks[c] = bank(gates[c])
                else:
                    self.banks[c] = OptionwiseMLP(
                        observation_dim,
                        num_cells,
                        gates[c],
                        num_cells=num_cells,
                        depth=num_layers - 1,
                    )
        activation = nn.ReLU()
        self.nets = nn.ModuleDict()
        for c in components:
            layers = self.banks["shared" if sharing == "components" else c]
            trunk = _Trunk(layers, self.gate_offsets[c], activation)
            readout = OptionwiseMLP(num_cells, outs[c], gates[c], depth=0)
            if c == "option_value":
                self.nets[c] = _OptionValueNet(trunk, readout)
            elif c == "policy":
                self.nets[c] = _PolicyNet(trunk, readout)
            else:
                self.nets[c] = _TerminationNet(trunk, readout, num_options)

    def moe_layers(self) -> list[MixtureOfExperts]:
        """Every expert bank layer (empty for ``sharing="none"``)."""
        return [m for m in self.banks.modules() if isinstance(m, MixtureOfExperts)]


@dataclass
class ModularOptionHeads:
    """TensorDict modules over one :class:`ModularOptionNetwork` (``None`` for absent components)."""

    network: ModularOptionNetwork
    actor: ProbabilisticActor | None
    termination: TensorDictModule | None
    option_value_critic: TensorDictModule | None


def make_modular_option_heads(
    observation_spec: TensorSpec | int,
    action_spec: TensorSpec,
    num_options: int,
    *,
    components: Sequence[str] = COMPONENTS,
    sharing: Sharing = "components",
    num_layers: int = 2,
    num_cells: int = 64,
    num_experts: int = 16,
    k: int | None = 2,
    expert_hidden: int | None = None,
    noisy_gating: bool = True,
    moe_kwargs: dict | None = None,
    observation_key: NestedKey = "observation",
    option_key: NestedKey = "option",
    action_key: NestedKey = "action",
    termination_key: NestedKey = "termination_prob",
    option_value_key: NestedKey = "option_value",
) -> ModularOptionHeads:
    """Builds a :class:`ModularOptionNetwork` and its components as drop-in heads.

    ``actor`` has the contract of :func:`make_intra_option_actor`, ``termination`` of
    :func:`make_termination_head`, ``option_value_critic`` of :func:`make_option_value_critic`;
    they can be passed to :func:`make_option_policy` and to the loss. With
    ``sharing="components"`` they share expert parameters: a loss that builds target or
    ensemble copies of a critic copies the shared experts with it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> heads = make_modular_option_heads(5, Bounded(-1.0, 1.0, shape=(1,)), 4, num_cells=16, num_experts=8)
        >>> td = TensorDict(observation=torch.randn(3, 5), option=torch.tensor([0, 1, 3]), batch_size=[3])
        >>> heads.actor(heads.termination(heads.option_value_critic(td)))["action"].shape
        torch.Size([3, 1])
    """
    check_num_options(num_options)
    action_spec = check_action_spec(action_spec)
    observation_dim = feature_dim(observation_spec, observation_key, "observation_spec")
    action_dim = int(action_spec.shape[-1])
    network = ModularOptionNetwork(
        observation_dim,
        action_dim,
        num_options,
        components=components,
        sharing=sharing,
        num_layers=num_layers,
        num_cells=num_cells,
        num_experts=num_experts,
        k=k,
        expert_hidden=expert_hidden,
        noisy_gating=noisy_gating,
        moe_kwargs=moe_kwargs,
    )
    actor = termination = option_value = None
    if "policy" in network.components:
        actor = option_actor_from_net(
            network.nets["policy"],
            action_spec,
            num_options,
            observation_dim,
            observation_key=observation_key,
            option_key=option_key,
            action_key=action_key,
        )
    if "termination" in network.components:
        termination = option_head_module(
            network.nets["termination"], [observation_key], termination_key, num_options
        )
    if "option_value" in network.components:
        option_value = option_head_module(
            network.nets["option_value"], [observation_key], option_value_key, num_options
        )
    return ModularOptionHeads(network, actor, termination, option_value)
