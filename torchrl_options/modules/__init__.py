"""TensorDict modules: Mixture-of-Experts layers and gates, option heads, the option actor."""

from torchrl_options.modules.experts import ExpertBank
from torchrl_options.modules.gates import GateOutput, NoisyTopKGate, SoftmaxGate
from torchrl_options.modules.heads import (
    OptionHeadNet,
    make_intra_option_critic,
    make_option_value_critic,
    make_termination_head,
)
from torchrl_options.modules.modular import (
    ModularOptionCritic,
    ModularOptionHeads,
    make_modular_option_heads,
)
from torchrl_options.modules.moe import MixtureOfExperts, moe_balancing_loss, moe_expert_usage
from torchrl_options.modules.option_actor import (
    IntraOptionPolicyNet,
    make_intra_option_actor,
    option_actor_from_net,
    squashed_gaussian_actor,
)
from torchrl_options.modules.option_networks import OptionMoE, OptionwiseMLP
from torchrl_options.modules.option_policy import (
    OptionAgent,
    OptionPolicy,
    make_option_agent,
    make_option_policy,
)
from torchrl_options.modules.option_selector import OptionSelector, epsilon_greedy_probs
from torchrl_options.modules.option_state import (
    make_option_env,
    make_option_env_transforms,
    make_option_primer,
)
from torchrl_options.modules.product_key_gate import ProductKeyTopKGate

__all__ = [
    "ExpertBank",
    "GateOutput",
    "MixtureOfExperts",
    "NoisyTopKGate",
    "ProductKeyTopKGate",
    "SoftmaxGate",
    "moe_balancing_loss",
    "moe_expert_usage",
    # options: option heads, call-and-return policy, option state, modular option heads
    "IntraOptionPolicyNet",
    "ModularOptionCritic",
    "ModularOptionHeads",
    "OptionAgent",
    "OptionHeadNet",
    "OptionMoE",
    "OptionPolicy",
    "OptionSelector",
    "OptionwiseMLP",
    "epsilon_greedy_probs",
    "make_intra_option_actor",
    "squashed_gaussian_actor",
    "option_actor_from_net",
    "make_intra_option_critic",
    "make_modular_option_heads",
    "make_option_agent",
    "make_option_env",
    "make_option_env_transforms",
    "make_option_policy",
    "make_option_primer",
    "make_option_value_critic",
    "make_termination_head",
]
