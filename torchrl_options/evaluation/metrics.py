"""Continual-learning metrics over a performance matrix (Continual World / GEM conventions).

``R[i, j]`` is the evaluation return on task ``j`` after training on task ``i``
(DESIGN.md §5; Lopez-Paz & Ranzato 2017 "GEM"; Wołczyk et al. 2021 "Continual World").
All functions are pure, take array-likes (numpy, torch, lists) and return floats or numpy
arrays. Normalise returns to [0, 1] first (:func:`normalize_returns`; dm_control rewards
are in [0, 1] per step, so an episode of ``T`` agent steps with frame skip ``k`` has the
range ``[0, T k]``, :func:`dm_control_return_range`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "area_under_curve",
    "average_performance",
    "backward_transfer",
    "continual_metrics",
    "dm_control_return_range",
    "forgetting",
    "forward_transfer",
    "normalize_returns",
    "performance_matrix",
]


def _as_array(values: Any, name: str) -> np.ndarray:
    if hasattr(values, "detach"):  # torch tensors
        values = values.detach().cpu().numpy()
    return np.asarray(values, dtype=np.float64)


def _square(matrix: Any) -> np.ndarray:
    R = _as_array(matrix, "R")
    if R.ndim != 2 or R.shape[0] != R.shape[1] or R.shape[0] == 0:
        raise ValueError(f"R must be a non-empty square [tasks, tasks] matrix, got {R.shape}.")
    return R


def dm_control_return_range(episode_steps: int, frame_skip: int = 1) -> tuple[float, float]:
    """Return range ``(0, episode_steps * frame_skip)`` of a dm_control episode.

    Examples:
        >>> dm_control_return_range(1000)
        (0.0, 1000.0)
    """
    if episode_steps < 1 or frame_skip < 1:
        raise ValueError(
            f"episode_steps and frame_skip must be >= 1, got {episode_steps}, {frame_skip}."
        )
    return 0.0, float(episode_steps * frame_skip)


def normalize_returns(returns: Any, low: Any, high: Any) -> np.ndarray:
    """``(returns - low) / (high - low)``; ``low``/``high`` scalars or per task (last axis).

    Examples:
        >>> normalize_returns([[250.0, 500.0]], 0.0, 1000.0).tolist()
        [[0.25, 0.5]]
    """
    values = _as_array(returns, "returns")
    low, high = _as_array(low, "low"), _as_array(high, "high")
    if np.any(high <= low):
        raise ValueError(f"high must be > low for every task, got low={low}, high={high}.")
    return (values - low) / (high - low)


def performance_matrix(
    evaluations: Sequence[Mapping[str, float]], task_names: Sequence[str]
) -> np.ndarray:
    """Stacks per-stage evaluations into ``R[i, j]``; tasks not evaluated are NaN.

    Args:
        evaluations: ``evaluations[i]`` maps task name -> return after training on task i
            (e.g. the output of :func:`~torchrl_options.envs.evaluate_modes`).
        task_names: the column order.

    Examples:
        >>> performance_matrix([{"a": 1.0}, {"a": 0.5, "b": 2.0}], ["a", "b"]).tolist()
        [[1.0, nan], [0.5, 2.0]]
    """
    names = list(task_names)
    R = np.full((len(evaluations), len(names)), np.nan)
    for i, row in enumerate(evaluations):
        unknown = set(row) - set(names)
        if unknown:
            raise ValueError(f"Evaluation {i} has unknown tasks {sorted(unknown)}; known: {names}.")
        for name, value in row.items():
            R[i, names.index(name)] = float(value)
    return R


def average_performance(R: Any) -> float:
    """Mean of the final row of ``R``: performance on all tasks after the last one.

    Examples:
        >>> average_performance([[1.0, 0.0], [0.5, 0.9]])
        0.7
    """
    R = _as_array(R, "R")
    if R.ndim != 2 or R.size == 0:
        raise ValueError(f"R must be a non-empty [stages, tasks] matrix, got shape {R.shape}.")
    final = R[-1]
    if np.isnan(final).any():
        raise ValueError("The final row of R must be evaluated on every task (found NaN).")
    return float(final.mean())


def forgetting(R: Any, *, per_task: bool = False) -> float | np.ndarray:
    """Forgetting ``F_j = R[j, j] - R[T-1, j]``, averaged over the first ``T-1`` tasks.

    ``R[j, j]`` is the return at the end of task ``j``'s own training, ``R[T-1, j]`` the
    final one (Continual World's ``p_j(j Δ) - p_j(T)``). The last task cannot be forgotten
    yet and is left out of the mean (as in GEM's BWT); one task gives 0. Positive values
    mean forgetting.

    Args:
        R: square ``[T, T]`` matrix.

    Keyword Args:
        per_task (bool): return the ``T-1`` values instead of their mean.

    Examples:
        >>> round(forgetting([[0.8, 0.0, 0.0], [0.6, 0.9, 0.0], [0.2, 0.9, 0.7]]), 6)
        0.3
    """
    R = _square(R)
    T = R.shape[0]
    values = np.diag(R)[: T - 1] - R[T - 1, : T - 1]
    if per_task:
        return values
    return float(values.mean()) if T > 1 else 0.0


def backward_transfer(R: Any) -> float:
    """GEM's backward transfer ``BWT = mean_j<T-1 (R[T-1, j] - R[j, j]) = -forgetting(R)``."""
    return -float(forgetting(R))


def area_under_curve(values: Any, steps: Any = None) -> float:
    """Normalised area under a curve: trapezoid integral over ``steps`` / its length.

    With ``steps=None`` the points are evenly spaced. One point gives its value. A curve
    constant at ``c`` has area ``c``.

    Examples:
        >>> area_under_curve([0.0, 1.0])
        0.5
        >>> area_under_curve([0.0, 1.0, 1.0], steps=[0, 1, 3])
        0.8333333333333334
    """
    y = _as_array(values, "values").reshape(-1)
    if y.size == 0:
        raise ValueError("values must not be empty.")
    if y.size == 1:
        return float(y[0])
    x = np.arange(y.size, dtype=np.float64) if steps is None else _as_array(steps, "steps")
    if x.shape != y.shape:
        raise ValueError(f"steps must have the shape of values, got {x.shape} and {y.shape}.")
    if np.any(np.diff(x) <= 0):
        raise ValueError("steps must be strictly increasing.")
    area = float(np.sum((y[1:] + y[:-1]) * np.diff(x)) / 2.0)
    return area / float(x[-1] - x[0])


def forward_transfer(
    curves: Sequence[Any],
    reference_curves: Sequence[Any],
    *,
    steps: Sequence[Any] | None = None,
    per_task: bool = False,
    eps: float = 1e-8,
) -> float | np.ndarray:
    """Continual World's normalised forward transfer.

    ``FT_i = (AUC_i - AUC_i^b) / (1 - AUC_i^b)`` where ``AUC_i`` is the normalised area
    (:func:`area_under_curve`) under task ``i``'s performance curve during its training in
    the continual run and ``AUC_i^b`` the same for a reference single-task run from scratch.
    Curves must be normalised to [0, 1]. A reference with ``AUC^b = 1`` leaves no room to
    transfer: that task's FT is NaN and is left out of the mean (with a warning).

    Args:
        curves: one curve per task (performance on task i while training on it).
        reference_curves: the matching reference curves (same lengths).

    Keyword Args:
        steps: optional x values per task (shared by its two curves).
        per_task (bool): return the per-task values. Defaults to ``False``.
        eps (float): tolerance on ``1 - AUC^b``.

    Examples:
        >>> forward_transfer([[0.5, 1.0]], [[0.0, 1.0]])  # (0.75 - 0.5) / 0.5
        0.5
    """
    if len(curves) != len(reference_curves) or len(curves) == 0:
        raise ValueError(
            f"curves and reference_curves must be non-empty and equally long, got "
            f"{len(curves)} and {len(reference_curves)}."
        )
    if steps is not None and len(steps) != len(curves):
        raise ValueError(f"steps must have one entry per task, got {len(steps)}.")
    values = np.empty(len(curves))
    for i, (curve, reference) in enumerate(zip(curves, reference_curves)):
        x = None if steps is None else steps[i]
        auc, auc_ref = area_under_curve(curve, x), area_under_curve(reference, x)
        room = 1.0 - auc_ref
        if room <= eps:
            logger.warning(
                "Task %d: reference AUC is %.3f, forward transfer undefined.", i, auc_ref
            )
            values[i] = np.nan
        else:
            values[i] = (auc - auc_ref) / room
    if per_task:
        return values
    if np.isnan(values).all():
        return float("nan")
    return float(np.nanmean(values))


def continual_metrics(
    R: Any,
    curves: Sequence[Any] | None = None,
    reference_curves: Sequence[Any] | None = None,
    *,
    steps: Sequence[Any] | None = None,
) -> dict[str, float]:
    """The DESIGN.md §5 summary: average performance, forgetting and (if curves) FT.

    Examples:
        >>> out = continual_metrics([[1.0, 0.0], [0.5, 0.9]])
        >>> round(out["average_performance"], 3), round(out["forgetting"], 3)
        (0.7, 0.5)
    """
    out = {"average_performance": average_performance(R), "forgetting": float(forgetting(R))}
    if curves is not None and reference_curves is not None:
        out["forward_transfer"] = float(forward_transfer(curves, reference_curves, steps=steps))
    return out
