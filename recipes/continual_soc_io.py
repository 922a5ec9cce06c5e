"""Continual results and the expert-usage plot of ``recipes/continual_soc.py``."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

logger = logging.getLogger(__name__)


def plot_expert_usage(usage: dict[str, torch.Tensor], path: Path, title: str) -> Path | None:
    """Heatmaps of routing frequency per gate (option / component) for each MoE layer."""
    if not usage:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(usage), figsize=(4 * len(usage), 3), squeeze=False)
    for ax, (name, table) in zip(axes[0], usage.items()):
        image = ax.imshow(table.cpu().numpy(), aspect="auto", vmin=0.0, cmap="viridis")
        ax.set_xlabel("expert")
        ax.set_ylabel("gate (option / component)")
        ax.set_yticks(range(table.shape[0]))
        ax.set_xticks(range(0, table.shape[1], max(1, table.shape[1] // 8)))
        ax.set_title(name or "moe", fontsize=8)
        fig.colorbar(image, ax=ax)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def task_segment(
    curve: list[list[float]], task_index: int, frames_per_task: int
) -> tuple[np.ndarray, np.ndarray]:
    """The points of a task's curve during its own training, frames relative to its start."""
    start, end = task_index * frames_per_task, (task_index + 1) * frames_per_task
    points = np.asarray([p for p in curve if start <= p[0] <= end], dtype=np.float64).reshape(-1, 2)
    return points[:, 0] - start, points[:, 1]


def load_reference_curves(
    paths: list[str], tasks: list[str]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Single-task from-scratch curves (their first task) from earlier runs' ``results.json``."""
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
    evaluations: list[dict[str, float]],
    tasks: list[str],
    *,
    curves: dict[str, list[list[float]]],
    initial: dict[str, float] | None,
    frames_per_task: int,
    episode_steps: int,
    frame_skip: int,
    reference_paths: list[str] = (),
) -> dict[str, Any]:
    """R (raw and normalised by the dm_control return range) and the DESIGN.md §5 metrics.

    * ``average_performance``: mean of the final row of the normalised R;
    * ``forgetting``: Continual World's, mean over all N tasks of R[i, i] - R[N-1, i] (the last
      task contributes 0; positive = forgotten);
    * ``backward_transfer``: GEM's BWT, mean over the first N-1 tasks of R[N-1, i] - R[i, i]
      (negative = forgotten); ``None`` for one task;
    * ``forward_transfer``: Continual World's normalised form against reference single-task
      runs (``eval.reference_paths``); ``None`` when no reference is given;
    * ``forward_transfer_zero_shot``: GEM's FWT, mean of R[i-1, i] - R_init[i] (the next task's
      return before training on it minus the untrained agent's), needs no reference.
    """
    from torchrl_options.evaluation import (
        continual_metrics,
        dm_control_return_range,
        normalize_returns,
        performance_matrix,
    )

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
