"""The PNG plots of :class:`~torchrl_options.evaluation.ContinualDiagnostics`: option usage,
expert usage and expert overlap heatmaps per task, and MER's gradient-cosine curve.

Drawn like :mod:`torchrl_options.evaluation.plots` (``Figure`` on the Agg canvas, its heatmap
and its PNG writer).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from torchrl_options.evaluation.plots import _heatmap, _save

__all__ = ["plot_diagnostics"]


def _frequency_heatmap(figure, axes, matrix, rows, columns, annotate_up_to: int, rotate=False):
    """A [0, 1] heatmap, values printed when no side exceeds ``annotate_up_to``."""
    _heatmap(
        figure,
        axes,
        matrix,
        rows,
        columns,
        value_range=(0, 1),
        aspect="auto",
        annotate=max(matrix.shape) <= annotate_up_to,
        fontsize=7,
        max_column_ticks=16,
        rotate_columns=rotate,
    )


def plot_diagnostics(
    out_dir: str | os.PathLike,
    tasks: Sequence[str],
    *,
    option_usage: np.ndarray,
    expert_usage: Mapping[str, np.ndarray],
    expert_overlap: Mapping[str, np.ndarray] | None,
    grad_cosine: tuple[np.ndarray, np.ndarray] | None,
    task_boundaries: Sequence[int] | None,
    max_plot_experts: int,
) -> list[Path]:
    """Writes the diagnostics' PNGs into ``out_dir``; a plot without data is skipped.

    Args:
        out_dir: output folder.
        tasks: task names, in training order.

    Keyword Args:
        option_usage: ``[T, O]`` frequencies (``option_usage.png``).
        expert_usage: ``{layer: [T, G, E]}`` frequencies (``expert_usage_by_task.png``, the
            ``max_plot_experts`` most used experts of each panel).
        expert_overlap: ``{layer: [G, T, T]}`` (``expert_overlap.png``), ``None`` for none.
        grad_cosine: ``(frames, cosines)`` sorted by frame (``grad_cosine.png``), or ``None``.
        task_boundaries: frames at which tasks ``1 .. T-1`` start, drawn on the cosine curve.
        max_plot_experts: experts shown per expert-usage panel.

    Returns:
        the written paths.
    """
    out_dir, names, paths = Path(out_dir), list(tasks), []
    usage = option_usage
    if usage.size and np.isfinite(usage).any():
        figure = Figure(figsize=(max(3.0, 0.7 * usage.shape[1] + 2.5), 0.5 * len(names) + 1.8))
        axes = figure.add_subplot(1, 1, 1)
        _frequency_heatmap(figure, axes, usage, names, [str(o) for o in range(usage.shape[1])], 16)
        axes.set_xlabel("option")
        axes.set_title("option usage per task")
        paths.append(_save(figure, out_dir / "option_usage.png"))
    if expert_usage:

        def draw_usage(figure, axes, label, table):
            totals = np.nansum(table, axis=0)
            shown = np.sort(np.argsort(-totals, kind="stable")[:max_plot_experts])
            _frequency_heatmap(figure, axes, table[:, shown], names, [str(e) for e in shown], 0)
            more = f" (top {shown.size} of {totals.size})" if shown.size < totals.size else ""
            axes.set_title(f"{label}{more}", fontsize=8)
            axes.set_xlabel("expert")

        experts = min(max_plot_experts, max(t.shape[2] for t in expert_usage.values()))
        size = (min(9.0, 0.2 * experts + 2.0), 0.35 * len(names) + 1.4)
        title = "expert usage per task (gate = option; component x option when modular)"
        layers = {name: t.transpose(1, 0, 2) for name, t in expert_usage.items()}
        path = out_dir / "expert_usage_by_task.png"
        paths.append(_panel_grid(layers, size, title, path, draw_usage))
    if expert_overlap is not None:

        def draw_overlap(figure, axes, label, matrix):
            _frequency_heatmap(figure, axes, matrix, names, names, 10, rotate=True)
            axes.set_title(label, fontsize=8)

        size = (0.45 * len(names) + 3.0, 0.45 * len(names) + 2.0)
        title = "expert overlap between tasks (1 = same experts, 0 = disjoint)"
        path = out_dir / "expert_overlap.png"
        paths.append(_panel_grid(expert_overlap, size, title, path, draw_overlap))
    if grad_cosine is not None:
        path = out_dir / "grad_cosine.png"
        paths.append(_plot_cosine(*grad_cosine, names, task_boundaries, path))
    return paths


def _plot_cosine(
    frames: np.ndarray,
    values: np.ndarray,
    tasks: Sequence[str],
    task_boundaries: Sequence[int] | None,
    path: Path,
) -> Path:
    window = max(1, values.size // 50)
    smooth = np.convolve(values, np.ones(window) / window, mode="valid")
    figure = Figure(figsize=(7.0, 3.5))
    axes = figure.add_subplot(1, 1, 1)
    axes.plot(frames, values, color="tab:blue", alpha=0.25, linewidth=0.6, label="per batch")
    axes.plot(frames[window - 1 :], smooth, color="tab:blue", label=f"mean of {window}")
    axes.axhline(0.0, color="black", linewidth=0.8)
    starts = [0, *(task_boundaries or ())]
    for start, task in zip(starts, tasks if task_boundaries else ()):
        if start:
            axes.axvline(float(start), color="grey", linestyle="--", linewidth=0.8)
        axes.text(
            start,
            0.98,
            f" {task}",
            transform=axes.get_xaxis_transform(),
            fontsize=7,
            va="top",
            color="grey",
        )
    axes.set_ylim(min(-0.1, float(values.min()) - 0.05), max(0.1, float(values.max()) + 0.15))
    axes.set_xlabel("frames")
    axes.set_ylabel("cos(g_current, g_memory)")
    axes.set_title("MER gradient alignment (< 0: interference, > 0: transfer)")
    axes.legend(fontsize=8, loc="lower right")
    return _save(figure, path)


def _panel_grid(
    layers: Mapping[str, np.ndarray],
    size: tuple[float, float],
    title: str,
    path: Path,
    draw: Callable[[Figure, object, str, np.ndarray], None],
) -> Path:
    """One panel per (layer, gate), ``draw(figure, axes, label, layers[name][gate])``; at most
    four gates a row, each layer starting a new row."""
    columns = min(4, max(len(t) for t in layers.values()))
    rows = [
        [(f"{name or 'moe'} gate {g}", t[g]) for g in range(first, min(first + columns, len(t)))]
        for name, t in layers.items()
        for first in range(0, len(t), columns)
    ]
    figure = Figure(figsize=(size[0] * columns, size[1] * len(rows) + 0.6), layout="constrained")
    for r, row in enumerate(rows):
        for c, (label, matrix) in enumerate(row):
            draw(figure, figure.add_subplot(len(rows), columns, r * columns + c + 1), label, matrix)
    figure.suptitle(title)
    return _save(figure, path)
