"""The continual-learning results of one run, from its evaluations: the performance matrix R
(raw and normalised by the dm_control return range), the DESIGN.md §5 metrics and the learning
curves, as ``recipes/continual_soc.py`` writes them to ``results.json``.

Forward transfer compares each task's curve during its own training with the curve of a
single-task run trained from scratch on it (a *reference run*, read from that run's
``results.json``).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_options.evaluation.metrics import (
    continual_metrics,
    dm_control_return_range,
    normalize_returns,
    performance_matrix,
)

logger = logging.getLogger(__name__)

__all__ = ["continual_results", "load_reference_curves", "task_segment"]


def task_segment(
    curve: Sequence[Sequence[float]], task_index: int, frames_per_task: int
) -> tuple[np.ndarray, np.ndarray]:
    """The points of a task's curve during its own training, frames relative to its start.

    Args:
        curve: ``[[frame, return], ...]`` evaluations of the task over the whole run.
        task_index: the task's position in the sequence.
        frames_per_task: frames each task is trained for.

    Returns:
        ``(frames, returns)`` of the points in ``[task_index * frames_per_task,
        (task_index + 1) * frames_per_task]``, frames counted from the task's start.

    Examples:
        >>> frames, values = task_segment([[0, 1.0], [10, 2.0], [20, 3.0], [30, 4.0]], 1, 10)
        >>> frames.tolist(), values.tolist()
        ([0.0, 10.0], [2.0, 3.0])
    """
    start, end = task_index * frames_per_task, (task_index + 1) * frames_per_task
    points = np.asarray([p for p in curve if start <= p[0] <= end], dtype=np.float64).reshape(-1, 2)
    return points[:, 0] - start, points[:, 1]


def load_reference_curves(
    paths: Sequence[str], tasks: Sequence[str]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Single-task from-scratch curves (their first task) from earlier runs' ``results.json``.

    Args:
        paths: ``results.json`` files of single-task runs (``tasks``, ``curves`` and
            ``config.env.frames_per_task``).
        tasks: the tasks that want a reference; a warning names those no path provides.

    Returns:
        ``{task: (frames, returns)}``, the first task's :func:`task_segment` of each run.

    Examples:
        >>> import json, tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "results.json")
        >>> with open(path, "w") as f:
        ...     json.dump({"tasks": ["a"], "curves": {"a": [[0, 1.0], [10, 2.0]]},
        ...                "config": {"env": {"frames_per_task": 10}}}, f)
        >>> frames, values = load_reference_curves([path], ["a"])["a"]
        >>> frames.tolist(), values.tolist()
        ([0.0, 10.0], [1.0, 2.0])
    """
    reference = {}
    for path in paths:
        payload = json.loads(Path(path).read_text())
        task = payload["tasks"][0]
        frames, values = task_segment(
            payload["curves"][task], 0, int(payload["config"]["env"]["frames_per_task"])
        )
        reference[task] = (frames, values)
    missing = [t for t in tasks if t not in reference]
    if paths and missing:
        logger.warning("no reference run for %s: forward transfer leaves them out", missing)
    return reference


def continual_results(
    evaluations: Sequence[Mapping[str, float]],
    tasks: Sequence[str],
    *,
    curves: Mapping[str, Sequence[Sequence[float]]],
    initial: Mapping[str, float] | None,
    frames_per_task: int,
    episode_steps: int,
    frame_skip: int,
    reference_paths: Sequence[str] = (),
) -> dict[str, Any]:
    """R (raw and normalised by the dm_control return range) and the DESIGN.md §5 metrics.

    * ``average_performance``: mean of the final row of the normalised R;
    * ``forgetting``: Continual World's, mean over all N tasks of R[i, i] - R[N-1, i] (the last
      task contributes 0; positive = forgotten);
    * ``backward_transfer``: GEM's BWT, mean over the first N-1 tasks of R[N-1, i] - R[i, i]
      (negative = forgotten); ``None`` for one task;
    * ``forward_transfer``: Continual World's normalised form against reference single-task
      runs (``reference_paths``); ``None`` when no reference is given;
    * ``forward_transfer_zero_shot``: GEM's FWT, mean of R[i-1, i] - R_init[i] (the next task's
      return before training on it minus the untrained agent's), needs no reference.

    Args:
        evaluations: one ``{task: raw return}`` per stage (after training task ``i``), as
            :func:`~torchrl_options.evaluation.performance_matrix` takes them.
        tasks: the sequence's tasks, in training order.

    Keyword Args:
        curves: ``{task: [[frame, raw return], ...]}`` evaluations over the whole run.
        initial: ``{task: raw return}`` of the untrained agent, or ``None``
            (``forward_transfer_zero_shot`` is then ``None``).
        frames_per_task: frames each task is trained for.
        episode_steps: steps of an episode (``max_episode_steps``), for the return range.
        frame_skip: frames per step, for the return range.
        reference_paths: ``results.json`` files of single-task reference runs
            (:func:`load_reference_curves`).

    Returns:
        ``{"R", "R_raw", "metrics", "final_returns", "curves"}``: JSON-ready (lists, floats,
        ``None`` for undefined metrics).

    Examples:
        >>> out = continual_results([{"a": 8.0, "b": 1.0}, {"a": 5.0, "b": 9.0}], ["a", "b"],
        ...     curves={"a": [], "b": []}, initial=None, frames_per_task=10,
        ...     episode_steps=10, frame_skip=1)
        >>> out["R"], round(out["metrics"]["forgetting"], 3)
        ([[0.8, 0.1], [0.5, 0.9]], 0.15)
    """
    low, high = dm_control_return_range(episode_steps, frame_skip)
    R_raw = performance_matrix(evaluations, tasks)
    R = normalize_returns(R_raw, low, high)
    reference = load_reference_curves(list(reference_paths), tasks)
    own, ref, steps = [], [], []
    for i, task in enumerate(tasks):
        if task not in reference:
            continue
        x, y = task_segment(curves[task], i, frames_per_task)
        rx, ry = reference[task]
        own.append(normalize_returns(y, low, high))
        ref.append(normalize_returns(np.interp(x, rx, ry), low, high))
        steps.append(x)
    summary = continual_metrics(R, own or None, ref or None, steps=steps or None)
    metrics: dict[str, Any] = {
        "average_performance": summary["average_performance"],
        "forgetting": summary["forgetting"],
        # NaN (undefined) for a single task: None, as the other n/a metrics
        "backward_transfer": (
            summary["backward_transfer"] if math.isfinite(summary["backward_transfer"]) else None
        ),
        "forward_transfer": summary.get("forward_transfer"),  # None without reference runs
        "forward_transfer_zero_shot": None,
    }
    if initial is not None and len(tasks) > 1:
        b = normalize_returns(np.asarray([initial[t] for t in tasks]), low, high)
        metrics["forward_transfer_zero_shot"] = float(
            np.mean([R[i - 1, i] - b[i] for i in range(1, len(tasks))])
        )
    per_task_final = dict(zip(tasks, R_raw[-1].tolist()))
    return {
        "R": R.tolist(),
        "R_raw": R_raw.tolist(),
        "metrics": metrics,
        "final_returns": per_task_final,
        "curves": curves,
    }
