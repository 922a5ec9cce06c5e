"""Loss modules and updaters: Soft Option-Critic (paper eqs. 14-17) and Meta-Experience Replay."""

from torchrl_options._compile import (
    compile_unavailable_reason,
    default_inductor_options,
    with_inductor_options,
)
from torchrl_options.objectives.mer import MetaExperienceReplay
from torchrl_options.objectives.soc_loss import SoftOptionCriticLoss
from torchrl_options.objectives.soft_update import ForeachSoftUpdate
from torchrl_options.objectives.update_step import UpdateStep, compile_kwargs

__all__ = [
    "ForeachSoftUpdate",
    "MetaExperienceReplay",
    "SoftOptionCriticLoss",
    "UpdateStep",
    "compile_kwargs",
    "compile_unavailable_reason",
    "default_inductor_options",
    "with_inductor_options",
]
