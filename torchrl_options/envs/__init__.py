"""Hidden modes over dm_control as a TorchRL transform, mode chains, continual schedules, evaluation."""

from torchrl_options.envs.access import (
    env_fixed_mode,
    env_mode_names,
    find_mode_transform,
    load_mode_state_dict,
    mode_state_dict,
    unwrap_env,
)
from torchrl_options.envs.builders import (
    make_dm_control_env,
    make_hidden_mode_env,
    make_option_env,
    make_option_env_transforms,
    make_option_primer,
)
from torchrl_options.envs.evaluate import episode_returns, eval_mode, evaluate_modes
from torchrl_options.envs.hidden_mode_transform import MODE_ONE_HOT_KEY, HiddenModeTransform
from torchrl_options.envs.mode_chain import ModeChain, check_prior, check_transition_matrix
from torchrl_options.envs.modes import Mode, available_tasks, parse_mode, parse_modes
from torchrl_options.envs.physics import ModelDefaults, PhysicsChange
from torchrl_options.envs.reward_modes import REWARD_MODES, RewardMode
from torchrl_options.envs.runtime_state import (
    collector_runtime_state,
    env_runtime_state,
    load_collector_runtime_state,
    load_env_runtime_state,
)
from torchrl_options.envs.schedule import ContinualSchedule
from torchrl_options.envs.task_switch import TaskSwitch
from torchrl_options.envs.transition_context import TransitionContext

__all__ = [
    "TransitionContext",
    "MODE_ONE_HOT_KEY",
    "REWARD_MODES",
    "ContinualSchedule",
    "HiddenModeTransform",
    "Mode",
    "ModeChain",
    "ModelDefaults",
    "PhysicsChange",
    "RewardMode",
    "TaskSwitch",
    "available_tasks",
    "check_prior",
    "check_transition_matrix",
    "collector_runtime_state",
    "env_fixed_mode",
    "env_mode_names",
    "env_runtime_state",
    "episode_returns",
    "eval_mode",
    "evaluate_modes",
    "find_mode_transform",
    "load_collector_runtime_state",
    "load_env_runtime_state",
    "load_mode_state_dict",
    "make_dm_control_env",
    "make_hidden_mode_env",
    "make_option_env",
    "make_option_env_transforms",
    "make_option_primer",
    "mode_state_dict",
    "parse_mode",
    "parse_modes",
    "unwrap_env",
]
