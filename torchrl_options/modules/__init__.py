"""TensorDict modules: Mixture-of-Experts layers and gates, option heads, the option actor."""

from torchrl_options.modules.experts import ExpertBank
from torchrl_options.modules.gates import GateOutput, NoisyTopKGate, ProductKeyTopKGate, SoftmaxGate
from torchrl_options.modules.moe import MixtureOfExperts, moe_balancing_loss, moe_expert_usage

__all__ = [
    "ExpertBank",
    "GateOutput",
    "MixtureOfExperts",
    "NoisyTopKGate",
    "ProductKeyTopKGate",
    "SoftmaxGate",
    "moe_balancing_loss",
    "moe_expert_usage",
]
