"""PNG plots of continual-learning results: the performance matrix, learning curves and the
routing frequencies of the Mixture-of-Experts layers, and the heatmap they all draw with.

Uses matplotlib's object API with the Agg canvas (``matplotlib.figure.Figure`` +
``FigureCanvasAgg``) rather than ``pyplot``: no global backend switch, no display needed,
and figures are freed when the function returns.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

logger = logging.getLogger(__name__)

__all__ = ["plot_expert_usage", "plot_learning_curves", "plot_performance_matrix"]


def _save(figure: Figure, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(figure)
    figure.savefig(path, format="png", dpi=100, bbox_inches="tight")
    logger.info("wrote %s", path)
    return path


def _heatmap(
    figure: Figure,
    axes: Axes,
    matrix: np.ndarray,
    rows: Sequence[str],
    columns: Sequence[str],
    *,
    value_range: tuple[float | None, float | None] = (None, None),
    aspect: str | None = None,
    annotate: bool = True,
    fontsize: float | None = None,
    max_column_ticks: int | None = None,
    rotate_columns: bool = False,
) -> None:
    """The package's heatmap: viridis, NaN cells blank, a colour bar, labelled rows and columns.

    Args:
        figure, axes: where to draw.
        matrix: ``[len(rows), len(columns)]`` values.
        rows, columns: tick labels.

    Keyword Args:
        value_range: colour scale ``(vmin, vmax)``; ``None`` ends follow the data.
        aspect: ``imshow``'s aspect (``None``: matplotlib's default, square cells).
        annotate: print each finite value in its cell.
        fontsize: size of the tick labels and cell values (``None``: matplotlib's tick size,
            cell values 8).
        max_column_ticks: label every ``len(columns) // max_column_ticks``-th column only.
        rotate_columns: column labels at 45 degrees.
    """
    vmin, vmax = value_range
    masked = np.ma.masked_invalid(matrix)
    image = axes.imshow(masked, cmap="viridis", vmin=vmin, vmax=vmax, aspect=aspect)
    figure.colorbar(image, ax=axes)
    text = {} if fontsize is None else {"fontsize": fontsize}
    step = 1 if max_column_ticks is None else max(1, len(columns) // max_column_ticks)
    ticks = {"rotation": 45, "ha": "right"} if rotate_columns else {}
    axes.set_xticks(range(0, len(columns), step), labels=columns[::step], **text, **ticks)
    axes.set_yticks(range(len(rows)), labels=rows, **text)
    if annotate:
        size = 8 if fontsize is None else fontsize
        for (i, j), value in np.ndenumerate(matrix):
            if np.isfinite(value):
                axes.text(j, i, f"{value:.2f}", ha="center", va="center", color="w", fontsize=size)


def plot_performance_matrix(
    R: Any,
    task_names: Sequence[str],
    path: str | os.PathLike,
    *,
    title: str | None = "Performance matrix R[i, j]",
    value_range: tuple[float, float] | None = None,
    annotate: bool = True,
) -> Path:
    """Writes a heatmap of ``R[i, j]`` (row: after training task i, column: task j).

    NaN cells (tasks not evaluated yet) are left blank.

    Args:
        R: ``[stages, tasks]`` matrix.
        task_names: column names; rows use the first ``stages`` of them.
        path: output PNG path (parents are created).

    Keyword Args:
        title (str, optional): figure title.
        value_range (tuple, optional): colour scale ``(vmin, vmax)``; defaults to the data.
        annotate (bool): print each value in its cell. Defaults to ``True``.

    Returns:
        the written path.

    Examples:
        >>> import tempfile, os
        >>> out = plot_performance_matrix([[1.0, 0.2], [0.5, 0.9]], ["a", "b"],
        ...                               os.path.join(tempfile.mkdtemp(), "R.png"))
        >>> out.suffix
        '.png'
    """
    matrix = np.asarray(R, dtype=np.float64)
    if matrix.ndim != 2:
        raise ValueError(f"R must be 2-D, got shape {matrix.shape}.")
    names = list(task_names)
    if len(names) != matrix.shape[1]:
        raise ValueError(f"task_names has {len(names)} names for {matrix.shape[1]} columns.")
    size = max(3.0, 0.9 * matrix.shape[1] + 2.0)
    figure = Figure(figsize=(size, 0.9 * matrix.shape[0] + 2.0))
    axes = figure.add_subplot(1, 1, 1)
    rows = [names[i] if i < len(names) else str(i) for i in range(matrix.shape[0])]
    _heatmap(
        figure,
        axes,
        matrix,
        rows,
        names,
        value_range=value_range if value_range is not None else (None, None),
        annotate=annotate,
        rotate_columns=True,
    )
    axes.set_xlabel("evaluated on task j")
    axes.set_ylabel("after training on task i")
    if title:
        axes.set_title(title)
    return _save(figure, path)


def plot_learning_curves(
    curves: Mapping[str, Any],
    path: str | os.PathLike,
    *,
    steps: Any = None,
    task_boundaries: Sequence[float] | None = None,
    xlabel: str = "frames",
    ylabel: str = "return",
    title: str | None = None,
) -> Path:
    """Writes one line per curve, with optional vertical lines at task boundaries.

    Args:
        curves: ``{label: values}`` or ``{label: (steps, values)}``.
        path: output PNG path (parents are created).

    Keyword Args:
        steps: shared x values for curves given as plain values.
        task_boundaries: x positions where a new task starts.
        xlabel, ylabel, title: axis labels and title.

    Returns:
        the written path.

    Examples:
        >>> import tempfile, os
        >>> out = plot_learning_curves({"cartpole-balance": [0.1, 0.5, 0.8]},
        ...                            os.path.join(tempfile.mkdtemp(), "curves.png"))
        >>> out.exists()
        True
    """
    if not curves:
        raise ValueError("curves must contain at least one curve.")
    figure = Figure(figsize=(7.0, 4.0))
    axes = figure.add_subplot(1, 1, 1)
    for label, curve in curves.items():
        if isinstance(curve, tuple) and len(curve) == 2:
            x, y = np.asarray(curve[0], dtype=np.float64), np.asarray(curve[1], dtype=np.float64)
        else:
            y = np.asarray(curve, dtype=np.float64)
            x = np.arange(y.size) if steps is None else np.asarray(steps, dtype=np.float64)
        if x.shape != y.shape:
            raise ValueError(f"Curve {label!r}: x has shape {x.shape} but y has {y.shape}.")
        axes.plot(x, y, label=str(label))
    for boundary in task_boundaries or ():
        axes.axvline(float(boundary), color="grey", linestyle="--", linewidth=0.8)
    axes.set_xlabel(xlabel)
    axes.set_ylabel(ylabel)
    axes.legend(fontsize=8)
    if title:
        axes.set_title(title)
    return _save(figure, path)


def plot_expert_usage(
    usage: Mapping[str, Any], path: str | os.PathLike, title: str | None = None
) -> Path | None:
    """Writes one heatmap per MoE layer of its routing frequencies: gates (an option; a
    (component, option) pair in the modular network) x experts.

    Args:
        usage: ``{layer name: [num_gates, num_experts]}`` frequencies, as
            :func:`~torchrl_options.modules.moe_expert_usage` returns them (tensors or arrays).
        path: output PNG path (parents are created).
        title: figure title.

    Returns:
        the written path; ``None`` (nothing written) when ``usage`` is empty.

    Examples:
        >>> import tempfile, os, torch
        >>> usage = {"moe": torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.1, 0.9]])}
        >>> plot_expert_usage(usage, os.path.join(tempfile.mkdtemp(), "u.png"), "usage").name
        'u.png'
        >>> plot_expert_usage({}, "unused.png") is None
        True
    """
    if not usage:
        return None
    figure = Figure(figsize=(4 * len(usage), 3))
    for index, (name, table) in enumerate(usage.items()):
        matrix = torch.as_tensor(table).detach().cpu().numpy()
        axes = figure.add_subplot(1, len(usage), index + 1)
        gates, experts = (list(map(str, range(n))) for n in matrix.shape)
        _heatmap(
            figure,
            axes,
            matrix,
            gates,
            experts,
            value_range=(0.0, None),
            aspect="auto",
            annotate=False,
            max_column_ticks=8,
        )
        axes.set_xlabel("expert")
        axes.set_ylabel("gate (option / component)")
        axes.set_title(name or "moe", fontsize=8)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    return _save(figure, path)
