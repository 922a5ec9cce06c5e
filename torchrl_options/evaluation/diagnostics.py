"""Per-task diagnostics of a continual run: option usage, expert routing, MER gradient alignment.

They tell why a run forgot or transferred: which options act on which task, whether tasks share
or partition the Mixture-of-Experts experts (paper §4.3), and whether the gradients of the
current batch and of the memories agree (transfer) or conflict (interference), MER's
``grad_cosine`` (paper eqs. 6-7). State is plain Python (lists, ints, floats, strings), so it
goes into a ``torch.load(weights_only=True)`` checkpoint and :meth:`to_dict` into JSON.
"""

from __future__ import annotations

import bisect
import logging
import math
import os
from collections.abc import Mapping, Sequence
from itertools import zip_longest
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_options.evaluation._diagnostics_plots import plot_diagnostics

logger = logging.getLogger(__name__)

__all__ = ["ContinualDiagnostics"]

_CURVE_POINTS = 500  # at most this many (binned) grad-cosine points in to_dict()


def _json_float(value: float) -> float | None:
    return round(float(value), 6) if math.isfinite(value) else None


def _json_array(array: np.ndarray) -> Any:
    if array.ndim == 0:
        return _json_float(float(array))
    return [_json_array(row) for row in array]


def _off_diagonal_mean(matrix: np.ndarray) -> float:
    values = matrix[~np.eye(matrix.shape[0], dtype=bool)]
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else math.nan


class ContinualDiagnostics:
    """Records option usage, expert usage and MER's gradient cosine per task of a continual run.

    * option usage: frame counts of each option on each task (:meth:`record_options`), reported
      as the ``[T, O]`` frequency matrix (rows sum to one).
    * expert usage: for each MoE layer, the ``[G, E]`` routing frequencies of each gate (an
      option; a (component, option) gate in the modular network) as
      :func:`~torchrl_options.modules.moe_expert_usage` returns them, one record per task
      (:meth:`record_expert_usage`; a later record of a task replaces the earlier one). The
      overlap of tasks ``i`` and ``j`` for gate ``g`` is the histogram intersection
      ``sum_e min(p_i[g, e], p_j[g, e])``: 1 when both tasks route to the same experts in the
      same proportions, 0 when their experts are disjoint (undefined, ``None``, when a gate saw
      no sample on one of them).
    * gradient alignment: ``(frame, cos(g_current, g_memory))`` points (:meth:`record_grad_cosine`),
      reported per task as mean and fraction of negative cosines (interference).

    Args:
        tasks: task names, in training order.
        num_options: number of options ``O``; ``None`` infers it from the largest option seen.

    Keyword Args:
        task_boundaries: frames at which tasks ``1 .. T-1`` start (``T - 1`` increasing ints).
            A frame ``f`` belongs to the last task whose start is ``< f``, as a collector batch
            that ends at frame ``f`` does. Needed for per-task cosine statistics when ``T > 1``.
        max_plot_experts: experts shown per expert-usage panel; with more experts, the most used
            ones (over all tasks) are shown. Defaults to 32.

    Examples:
        >>> import tempfile, torch
        >>> diag = ContinualDiagnostics(["balance", "swingup"], num_options=2, task_boundaries=[100])
        >>> diag.record_options(0, torch.tensor([[0], [0], [0], [1]]))
        >>> diag.record_options(1, torch.tensor([1.0, 1.0]))
        >>> diag.record_expert_usage(0, {"moe": torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])})
        >>> diag.record_expert_usage(1, {"moe": torch.tensor([[0.5, 0.0, 0.5], [0.0, 0.0, 1.0]])})
        >>> diag.record_grad_cosine(50, 0.4)
        >>> diag.record_grad_cosine(150, -0.2)
        >>> summary = diag.to_dict()
        >>> summary["option_usage"]["frequency"]
        [[0.75, 0.25], [0.0, 1.0]]
        >>> summary["expert_usage"]["moe"]["mean_overlap"]  # per gate
        [0.5, 1.0]
        >>> summary["grad_cosine"]["per_task"]["fraction_negative"]
        [0.0, 1.0]
        >>> [p.name for p in diag.plot(tempfile.mkdtemp())]
        ['option_usage.png', 'expert_usage_by_task.png', 'expert_overlap.png', 'grad_cosine.png']
    """

    def __init__(
        self,
        tasks: Sequence[str],
        num_options: int | None = None,
        *,
        task_boundaries: Sequence[int] | None = None,
        max_plot_experts: int = 32,
    ) -> None:
        self.tasks = [str(t) for t in tasks]
        if not self.tasks:
            raise ValueError("tasks must name at least one task.")
        if num_options is not None and (isinstance(num_options, bool) or int(num_options) < 1):
            raise ValueError(f"num_options must be None or a positive int, got {num_options!r}.")
        self.num_options = None if num_options is None else int(num_options)
        bounds = None if task_boundaries is None else [int(b) for b in task_boundaries]
        if bounds is not None and (
            len(bounds) != len(self.tasks) - 1 or any(b <= a for a, b in zip([0, *bounds], bounds))
        ):
            raise ValueError(
                f"task_boundaries must be {len(self.tasks) - 1} increasing positive frames "
                f"(one per task after the first), got {bounds}."
            )
        self.task_boundaries = bounds
        if max_plot_experts < 1:
            raise ValueError(f"max_plot_experts must be >= 1, got {max_plot_experts}.")
        self.max_plot_experts = int(max_plot_experts)
        self._option_counts: list[list[int]] = [[] for _ in self.tasks]
        self._expert_usage: list[dict[str, list] | None] = [None for _ in self.tasks]
        self._layer_shapes: dict[str, list[int]] = {}
        self._cosines: list[list] = []  # [frame, value]; NaN values are never stored

    # --- recording -------------------------------------------------------------------------
    def _check_task(self, task_index: int) -> int:
        if isinstance(task_index, bool) or not 0 <= int(task_index) < len(self.tasks):
            raise IndexError(
                f"task_index must be in [0, {len(self.tasks)}) (one per task), got {task_index!r}."
            )
        return int(task_index)

    def record_options(self, task_index: int, options: torch.Tensor | Sequence[int]) -> None:
        """Adds the frames of ``options`` (any shape, e.g. a batch's ``[..., 1]`` ``option``
        entry; float values must be whole numbers) to task ``task_index``'s counts."""
        task = self._check_task(task_index)
        options = torch.as_tensor(options).detach().reshape(-1)
        if options.is_floating_point() and not torch.equal(options, options.round()):
            raise ValueError(
                "options must hold whole option indices (got fractional or NaN values)."
            )
        if (options := options.long().cpu()).numel() == 0:
            return
        low, high = int(options.min()), int(options.max())
        if low < 0 or (self.num_options is not None and high >= self.num_options):
            raise ValueError(
                f"options must lie in [0, {self.num_options or 'inf'}), got values in [{low}, {high}]."
            )
        counts = torch.bincount(options).tolist()
        before = self._option_counts[task]
        self._option_counts[task] = [a + b for a, b in zip_longest(before, counts, fillvalue=0)]

    def record_expert_usage(self, task_index: int, usage: Mapping[str, torch.Tensor]) -> None:
        """Stores ``{layer name: [num_gates, num_experts]}`` routing frequencies for a task.

        Every record must name the same layers with the same shapes; recording a task again
        replaces its earlier record."""
        task = self._check_task(task_index)
        if not usage:
            raise ValueError("usage is empty: the network has no MixtureOfExperts layer.")
        if self._layer_shapes and set(usage) != set(self._layer_shapes):
            raise ValueError(
                f"usage names layers {sorted(usage)} but earlier records named "
                f"{sorted(self._layer_shapes)}."
            )
        record, shapes = {}, {}
        for name, table in usage.items():
            table = torch.as_tensor(table).detach().float().cpu()
            if table.ndim != 2:
                raise ValueError(
                    f"usage[{name!r}] must be [num_gates, num_experts], got shape {tuple(table.shape)}."
                )
            before = self._layer_shapes.get(name)
            if before is not None and list(table.shape) != before:
                raise ValueError(
                    f"usage[{name!r}] has [num_gates, num_experts] = {list(table.shape)} but earlier "
                    f"records had {before}: the number of gates or experts changed."
                )
            if not torch.isfinite(table).all() or (table < 0).any():
                raise ValueError(f"usage[{name!r}] must be finite and non-negative.")
            record[name], shapes[name] = table.tolist(), list(table.shape)
        self._layer_shapes.update(shapes)
        self._expert_usage[task] = record

    def record_grad_cosine(self, frame: int, value: float | torch.Tensor) -> None:
        """Adds one ``cos(g_current, g_memory)`` point at ``frame``; NaN (no memory yet) is ignored."""
        if isinstance(frame, bool) or int(frame) < 0:
            raise ValueError(f"frame must be a non-negative int, got {frame!r}.")
        value = float(value)
        if math.isnan(value):
            logger.debug("grad cosine at frame %s is NaN (no memory batch yet): ignored", frame)
            return
        if not -1.0 - 1e-4 <= value <= 1.0 + 1e-4:
            raise ValueError(f"value must be a cosine in [-1, 1] or NaN, got {value}.")
        self._cosines.append([int(frame), min(max(value, -1.0), 1.0)])

    # --- summaries -------------------------------------------------------------------------
    def option_usage(self) -> np.ndarray:
        """``[T, O]`` frequency of each option on each task (NaN rows: no frame recorded)."""
        width = self.num_options or max((len(c) for c in self._option_counts), default=0)
        counts = np.zeros((len(self.tasks), width))
        for task, row in enumerate(self._option_counts):
            counts[task, : len(row)] = row
        totals = counts.sum(axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(totals > 0, counts / totals, np.nan)

    def expert_usage(self) -> dict[str, np.ndarray]:
        """``{layer: [T, G, E]}`` recorded routing frequencies (NaN for unrecorded tasks)."""
        out = {
            name: np.full((len(self.tasks), *shape), np.nan)
            for name, shape in self._layer_shapes.items()
        }
        for task, record in enumerate(self._expert_usage):
            for name, table in (record or {}).items():
                out[name][task] = table
        return out

    def expert_overlap(self) -> dict[str, np.ndarray]:
        """``{layer: [G, T, T]}`` histogram intersection of the tasks' routing per gate."""
        return _overlap(self.expert_usage())

    def _task_of(self, frame: int) -> int | None:
        if self.task_boundaries is None:  # known only when there is one task
            return 0 if len(self.tasks) == 1 else None
        return bisect.bisect_left(self.task_boundaries, frame)

    def _cosine_summary(self) -> dict[str, Any]:
        values = np.asarray([v for _, v in self._cosines], dtype=np.float64)

        def stats(v: np.ndarray) -> tuple[float, float]:
            return (float(v.mean()), float((v < 0).mean())) if v.size else (math.nan, math.nan)

        mean, negative = stats(values)
        out: dict[str, Any] = {"num_points": int(values.size), "mean": _json_float(mean)}
        out.update(fraction_negative=_json_float(negative), per_task=None)
        tasks = np.asarray([self._task_of(f) for f, _ in self._cosines], dtype=object)
        if None not in tasks.tolist():
            per_task = [stats(values[tasks == i]) for i in range(len(self.tasks))]
            out["per_task"] = {
                "mean": [_json_float(m) for m, _ in per_task],
                "fraction_negative": [_json_float(n) for _, n in per_task],
                "num_points": [int((tasks == i).sum()) for i in range(len(self.tasks))],
            }
        frames, values = self._sorted_cosines()
        chunk = max(1, math.ceil(values.size / _CURVE_POINTS))
        bins = range(0, values.size, chunk)
        out["curve"] = {
            "frames": [int(frames[i : i + chunk].mean()) for i in bins],
            "values": [_json_float(values[i : i + chunk].mean()) for i in bins],
        }
        return out

    def _sorted_cosines(self) -> np.ndarray:
        return np.asarray(sorted(self._cosines), dtype=np.float64).reshape(-1, 2).T

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (``None`` where a value is undefined), lists aligned with ``tasks``."""
        tables = self.expert_usage()
        overlap = _overlap(tables)
        experts = {}
        for name, table in tables.items():
            per_gate = [_off_diagonal_mean(m) for m in overlap[name]]
            defined = [v for v in per_gate if math.isfinite(v)]
            experts[name] = {
                "usage": _json_array(table),
                "overlap": _json_array(overlap[name]),
                "mean_overlap": [_json_float(v) for v in per_gate],
                "mean_overlap_all_gates": _json_float(
                    float(np.mean(defined)) if defined else math.nan
                ),
            }
        return {
            "tasks": list(self.tasks),
            "option_usage": {
                "counts": [list(c) for c in self._option_counts],
                "frequency": _json_array(self.option_usage()),
            },
            "expert_usage": experts,
            "grad_cosine": self._cosine_summary(),
        }

    # --- checkpointing ---------------------------------------------------------------------
    def _config(self) -> dict[str, Any]:
        return {
            "tasks": list(self.tasks),
            "num_options": self.num_options,
            "task_boundaries": None if self.task_boundaries is None else list(self.task_boundaries),
        }

    def state_dict(self) -> dict[str, Any]:
        """Plain lists / ints / floats / strings (``torch.load(weights_only=True)`` and JSON safe)."""
        return {
            **self._config(),
            "option_counts": [list(c) for c in self._option_counts],
            "expert_usage": [None if r is None else dict(r) for r in self._expert_usage],
            "layer_shapes": {k: list(v) for k, v in self._layer_shapes.items()},
            "grad_cosine": [list(p) for p in self._cosines],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores :meth:`state_dict`; the tasks, options and boundaries must match."""
        saved = {key: state.get(key) for key in self._config()}
        if saved != self._config():
            raise ValueError(
                f"state was recorded for {saved}, but this object has {self._config()}."
            )
        self._option_counts = [[int(c) for c in row] for row in state["option_counts"]]
        self._expert_usage = [None if r is None else dict(r) for r in state["expert_usage"]]
        self._layer_shapes = {k: [int(s) for s in v] for k, v in state["layer_shapes"].items()}
        self._cosines = [[int(f), float(v)] for f, v in state["grad_cosine"]]

    # --- plots -----------------------------------------------------------------------------
    def plot(self, out_dir: str | os.PathLike) -> list[Path]:
        """Writes the PNG heatmaps and the cosine curve into ``out_dir``; returns their paths.

        ``option_usage.png`` (tasks x options), ``expert_usage_by_task.png`` (per layer and
        gate: tasks x experts), ``expert_overlap.png`` (per layer and gate: tasks x tasks, when
        two or more tasks have expert records) and ``grad_cosine.png`` (smoothed curve, task
        boundaries, zero line). A plot without data is skipped."""
        tables = self.expert_usage()
        recorded = sum(r is not None for r in self._expert_usage)
        return plot_diagnostics(
            out_dir,
            self.tasks,
            option_usage=self.option_usage(),
            expert_usage=tables,
            expert_overlap=_overlap(tables) if recorded >= 2 else None,
            grad_cosine=self._sorted_cosines() if self._cosines else None,
            task_boundaries=self.task_boundaries,
            max_plot_experts=self.max_plot_experts,
        )


def _overlap(tables: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``{layer: [G, T, T]}`` histogram intersection per gate of ``{layer: [T, G, E]}`` usage."""
    out = {}
    for name, table in tables.items():
        mass = table.sum(axis=-1, keepdims=True)  # NaN for unrecorded tasks
        with np.errstate(invalid="ignore", divide="ignore"):
            p = np.where(mass > 0, table / mass, np.nan).transpose(1, 0, 2)  # [G, T, E]
        out[name] = np.minimum(p[:, :, None, :], p[:, None, :, :]).sum(axis=-1)
    return out
