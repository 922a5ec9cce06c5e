"""TensorDict modules: Mixture-of-Experts layers, option heads and actor, the option policy.

The names here are the parts a pipeline composes; the building blocks under them (expert
banks, gates, per-option networks, head networks, the modular network, ``epsilon_greedy_probs``,
...) are imported from their submodules.
"""

from torchrl_options.modules.compiled_policy import CompiledPolicy
from torchrl_options.modules.heads import (
    make_intra_option_critic,
    make_option_value_critic,
    make_termination_head,
)
from torchrl_options.modules.modular import make_modular_option_heads
from torchrl_options.modules.moe import MixtureOfExperts, moe_balancing_loss, moe_expert_usage
from torchrl_options.modules.option_actor import (
    LeadingFeatures,
    make_intra_option_actor,
    make_squashed_gaussian_actor,
)
from torchrl_options.modules.option_policy import (
    OptionAgent,
    OptionPolicy,
    make_option_agent,
    make_option_policy,
)
from torchrl_options.modules.option_selector import OptionSelector

__all__ = [
    "MixtureOfExperts",
    "moe_balancing_loss",
    "moe_expert_usage",
    "LeadingFeatures",
    "make_intra_option_actor",
    "make_squashed_gaussian_actor",
    "make_intra_option_critic",
    "make_option_value_critic",
    "make_termination_head",
    "make_modular_option_heads",
    "OptionSelector",
    "OptionAgent",
    "OptionPolicy",
    "make_option_agent",
    "make_option_policy",
    "CompiledPolicy",
]
