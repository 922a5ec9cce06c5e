"""torchrl_options: TorchRL components for continual hierarchical RL.

Implements *Sharing Skills in Continual Learning* (Abdulhai et al.): Soft Option-Critic with
Mixture-of-Experts intra-option policies, trained with Meta-Experience Replay on hidden-mode
dm_control tasks. Subpackages: ``modules`` (MoE layers, option heads, the option actor),
``objectives`` (``SoftOptionCriticLoss``, ``MetaExperienceReplay``), ``data``
(``ReservoirWriter``), ``envs`` (hidden-mode envs, continual schedules, evaluation),
``evaluation`` (continual-learning metrics and plots), ``checkpoint``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("torchrl-options")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
