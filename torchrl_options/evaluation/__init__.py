"""Continual-learning metrics over the performance matrix R[i, j], option statistics of collected
batches, diagnostics and their plots."""

from torchrl_options.evaluation.diagnostics import ContinualDiagnostics as ContinualDiagnostics
from torchrl_options.evaluation.metrics import (
    area_under_curve,
    average_performance,
    backward_transfer,
    continual_metrics,
    dm_control_return_range,
    forgetting,
    forward_transfer,
    normalize_returns,
    performance_matrix,
)
from torchrl_options.evaluation.option_stats import (
    expert_usage_per_option,
    mean_option_duration,
    option_log_dict,
    option_termination_rate,
    option_usage,
)
from torchrl_options.evaluation.plots import plot_learning_curves, plot_performance_matrix

__all__ = [
    "area_under_curve",
    "average_performance",
    "backward_transfer",
    "continual_metrics",
    "dm_control_return_range",
    "expert_usage_per_option",
    "forgetting",
    "forward_transfer",
    "mean_option_duration",
    "normalize_returns",
    "option_log_dict",
    "option_termination_rate",
    "option_usage",
    "performance_matrix",
    "plot_learning_curves",
    "plot_performance_matrix",
]
