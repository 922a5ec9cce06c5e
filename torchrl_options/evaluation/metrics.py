"""Continual-learning metrics over a performance matrix (Continual World / GEM conventions).

``R[i, j]`` is the evaluation return on task ``j`` after training on task ``i``
(DESIGN.md §5; Lopez-Paz & Ranzato 2017 "GEM"; Wołczyk et al. 2021 "Continual World").
Each metric is named for its source's definition: :func:`forgetting` is Continual World's
(own-end minus final, mean over all ``N`` tasks), :func:`backward_transfer` GEM's (final
minus own-end, mean over the first ``N-1``).
All functions are pure, take array-likes (numpy, torch, lists) and return floats or numpy
arrays. Normalise returns to [0, 1] first (:func:`normalize_returns`; dm_control rewards
are in [0, 1] per step, so an episode of ``T`` agent steps with frame skip ``k`` has the
range ``[0, T k]``, :func:`dm_control_return_range`).
"""

from __future__ import annotations

import logging
import reprlib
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


_R_FORM = "a square [N, N] matrix of numbers (R[i, j]: return on task j after training on task i)"


def _as_array(values: Any, name: str, form: str = "an array of numbers") -> np.ndarray:
    """``values`` as a float64 array; ragged rows or non-numbers raise naming ``name``."""
    if hasattr(values, "detach"):  # torch tensors
        values = values.detach().cpu().numpy()
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        if "inhomogeneous" in str(err):
            try:
                got = f"ragged rows of lengths {[len(row) for row in values]}"
            except TypeError:
                got = f"a ragged nesting {reprlib.repr(values)}"
        else:
            got = f"{reprlib.repr(values)} ({err})"
        raise ValueError(f"{name} must be {form}, got {got}.") from None


def _positions(mask: np.ndarray) -> list[tuple[int, ...]]:
    return [tuple(int(i) for i in index) for index in np.argwhere(mask)[:5]]


def _check_no_inf(values: np.ndarray, name: str) -> None:
    """NaN may mark an entry not evaluated (:func:`performance_matrix`); inf never does."""
    if np.isinf(values).any():
        raise ValueError(
            f"{name} must be finite (NaN only marks a task not evaluated), got inf at "
            f"{_positions(np.isinf(values))}."
        )


def _square(matrix: Any) -> np.ndarray:
    """A square R whose diagonal and last row (what forgetting and BWT read) are finite; NaN
    elsewhere (tasks not evaluated at that stage) is allowed."""
    R = _as_array(matrix, "R", _R_FORM)
    if R.ndim != 2 or R.shape[0] != R.shape[1] or R.shape[0] == 0:
        raise ValueError(f"R must be {_R_FORM}, got shape {R.shape}.")
    _check_no_inf(R, "R")
    read = np.eye(R.shape[0], dtype=bool)
    read[-1] = True
    if np.isnan(R[read]).any():
        raise ValueError(
            "R must be finite on the diagonal and the last row (the entries forgetting and "
            f"backward transfer read), got NaN at {_positions(np.isnan(R) & read)}."
        )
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
    _check_no_inf(values, "returns")
    low, high = _as_array(low, "low"), _as_array(high, "high")
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(f"low and high must be finite, got low={low}, high={high}.")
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
    form = "a non-empty [stages, tasks] matrix of numbers"
    R = _as_array(R, "R", form)
    if R.ndim != 2 or R.size == 0:
        raise ValueError(f"R must be {form}, got shape {R.shape}.")
    _check_no_inf(R, "R")
    final = R[-1]
    if np.isnan(final).any():
        raise ValueError("The final row of R must be evaluated on every task (found NaN).")
    return float(final.mean())


def forgetting(R: Any, *, per_task: bool = False) -> float | np.ndarray:
    """Continual World's forgetting: own-end minus final return, averaged over all N tasks.

    Wołczyk et al. (2021, "Continual World") define the forgetting of task ``i`` as
    ``F_i = p_i(i Δ) - p_i(N Δ)``, its performance at the end of its own training minus its
    final performance, i.e. ``F_i = R[i, i] - R[N-1, i]``, and report the mean over **all**
    ``N`` tasks, ``F = 1/N Σ_i F_i``; the last task, just trained, contributes 0. Positive
    values mean forgetting, negative ones that a task improved later. One task gives 0.
    (GEM's normaliser ``1/(N-1)`` and sign belong to :func:`backward_transfer`.)

    Args:
        R: square ``[N, N]`` matrix, ``R[i, j]`` the return on task ``j`` after training on
            task ``i`` (only the diagonal and the last row are read: they must be finite;
            NaN elsewhere, a task not evaluated at that stage, is ignored).

    Keyword Args:
        per_task (bool): return the ``N`` values ``F_i`` (the last one 0) instead of their
            mean. Defaults to ``False``.

    Returns:
        ``F`` as a float, or the ``[N]`` array of ``F_i``.

    Examples:
        >>> R = [[0.8, 0.1], [0.5, 0.9]]
        >>> round(forgetting(R), 6)  # ((0.8 - 0.5) + (0.9 - 0.9)) / 2
        0.15
        >>> forgetting(R, per_task=True).round(6).tolist()
        [0.3, 0.0]
        >>> forgetting([[0.4]])
        0.0
    """
    R = _square(R)
    N = R.shape[0]
    values = np.diag(R) - R[N - 1]
    values[N - 1] = 0.0  # the last task's own end is the final evaluation
    if per_task:
        return values
    return float(values.mean())


def backward_transfer(R: Any, *, per_task: bool = False) -> float | np.ndarray:
    """GEM's backward transfer: final minus own-end return, averaged over the first N-1 tasks.

    Lopez-Paz & Ranzato (2017, "Gradient Episodic Memory"):
    ``BWT = 1/(N-1) Σ_{i<N-1} (R[N-1, i] - R[i, i])``. Negative values mean forgetting,
    positive ones that later tasks improved earlier ones. The last task is left out (it has
    no later training), so ``BWT = -F N / (N-1)`` with ``F`` Continual World's
    :func:`forgetting`. Undefined for one task: NaN (as :func:`forward_transfer` for a task
    without room to transfer).

    Args:
        R: square ``[N, N]`` matrix, ``R[i, j]`` the return on task ``j`` after training on
            task ``i`` (only the diagonal and the last row are read: they must be finite;
            NaN elsewhere, a task not evaluated at that stage, is ignored).

    Keyword Args:
        per_task (bool): return the ``N-1`` values ``R[N-1, i] - R[i, i]`` instead of their
            mean. Defaults to ``False``.

    Returns:
        ``BWT`` as a float (NaN when ``N = 1``), or the ``[N-1]`` array of per-task values.

    Examples:
        >>> R = [[0.8, 0.1], [0.5, 0.9]]
        >>> round(backward_transfer(R), 6)  # (0.5 - 0.8) / 1
        -0.3
        >>> backward_transfer([[0.4]])
        nan
    """
    R = _square(R)
    N = R.shape[0]
    values = R[N - 1, : N - 1] - np.diag(R)[: N - 1]
    if per_task:
        return values
    return float(values.mean()) if N > 1 else float("nan")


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
    return _area(values, steps, "values", "steps")


def _area(values: Any, steps: Any, name: str, steps_name: str) -> float:
    y = _as_array(values, name, "a 1-D curve of numbers").reshape(-1)
    if y.size == 0:
        raise ValueError(f"{name} must not be empty.")
    if not np.isfinite(y).all():
        raise ValueError(f"{name} must be finite, got NaN/inf at {_positions(~np.isfinite(y))}.")
    if y.size == 1:
        return float(y[0])
    x = (
        np.arange(y.size, dtype=np.float64)
        if steps is None
        else _as_array(steps, steps_name, "a 1-D array of numbers")
    )
    if x.shape != y.shape:
        raise ValueError(
            f"{steps_name} must have the shape of {name}, got {x.shape} and {y.shape}."
        )
    if not np.isfinite(x).all():
        raise ValueError(f"{steps_name} must be finite, got {x.tolist()}.")
    if np.any(np.diff(x) <= 0):
        raise ValueError(f"{steps_name} must be strictly increasing.")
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
        step_name = f"steps[{i}]"
        auc = _area(curve, x, f"curves[{i}]", step_name)
        auc_ref = _area(reference, x, f"reference_curves[{i}]", step_name)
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
    """The DESIGN.md §5 summary: average performance, forgetting, backward transfer, FT.

    ``forgetting`` is Continual World's (:func:`forgetting`, mean over all ``N`` tasks),
    ``backward_transfer`` GEM's (:func:`backward_transfer`, mean over the first ``N-1``,
    NaN for one task); ``forward_transfer`` (Continual World's, :func:`forward_transfer`)
    only when both ``curves`` and ``reference_curves`` are given.

    Examples:
        >>> out = continual_metrics([[1.0, 0.0], [0.5, 0.9]])
        >>> round(out["average_performance"], 3), round(out["forgetting"], 3)
        (0.7, 0.25)
        >>> round(out["backward_transfer"], 3)
        -0.5
    """
    R = _square(R)  # one check, one message, for the three metrics
    out = {
        "average_performance": average_performance(R),
        "forgetting": float(forgetting(R)),
        "backward_transfer": float(backward_transfer(R)),
    }
    if curves is not None and reference_curves is not None:
        out["forward_transfer"] = float(forward_transfer(curves, reference_curves, steps=steps))
    return out
