"""Continual-learning metrics over the performance matrix R[i, j], the results of a continual run,
option statistics of collected batches, diagnostics and their plots.

The comparison of methods across seeds (rliable) is :mod:`torchrl_options.evaluation.compare`
(``pip install 'torchrl-options[compare]'``), not imported here.
"""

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
from torchrl_options.evaluation.plots import (
    plot_expert_usage,
    plot_learning_curves,
    plot_performance_matrix,
)
from torchrl_options.evaluation.results import (
    continual_results,
    load_reference_curves,
    task_segment,
)

__all__ = [
    "area_under_curve",
    "average_performance",
    "backward_transfer",
    "continual_metrics",
    "continual_results",
    "dm_control_return_range",
    "expert_usage_per_option",
    "forgetting",
    "forward_transfer",
    "load_reference_curves",
    "mean_option_duration",
    "normalize_returns",
    "option_log_dict",
    "option_termination_rate",
    "option_usage",
    "performance_matrix",
    "plot_expert_usage",
    "plot_learning_curves",
    "plot_performance_matrix",
    "task_segment",
]
