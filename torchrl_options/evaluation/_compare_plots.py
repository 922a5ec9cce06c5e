"""The PNG plots of :mod:`torchrl_options.evaluation.compare` for each task sequence: interval
estimates, probabilities of improvement, learning curves with seed CIs, seed-averaged ``R``.

Like :mod:`torchrl_options.evaluation.plots`, these draw on ``matplotlib.figure.Figure`` with the
Agg canvas (no ``pyplot``, no global backend switch). The interval plots are drawn in the style
of ``rliable.plot_utils.plot_interval_estimates`` (a bar from the lower to the upper bound of
the CI, a tick at the point estimate), but on the object API and with undefined CIs (a method
with one seed) drawn as a point only. The learning-curve bands are stratified-bootstrap 95 %
CIs of the mean across seeds (:func:`~torchrl_options.evaluation.intervals.mean_band`).
"""

from __future__ import annotations

import logging
import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from torchrl_options.evaluation.intervals import mean_band
from torchrl_options.evaluation.metrics import dm_control_return_range, normalize_returns
from torchrl_options.evaluation.plots import _save, plot_performance_matrix

logger = logging.getLogger(__name__)

__all__ = [
    "plot_comparison_curves",
    "plot_comparison_intervals",
    "plot_sequence",
]

_COLUMNS = 4  # subplots per row
_CURVE_POINTS = 100  # at most this many points on the common frame grid


def _finite(value: Any) -> bool:
    return value is not None and math.isfinite(value)


def _grid(count: int) -> tuple[int, int]:
    cols = min(_COLUMNS, count)
    return math.ceil(count / cols), cols


def plot_comparison_intervals(
    stats: Mapping[str, Mapping[str, Mapping[str, Any]]],
    metrics: Sequence[tuple[str, str]],
    path: str | os.PathLike,
    *,
    kind: str = "mean",
    title: str | None = None,
) -> Path:
    """One panel per metric, one row per method: the estimate and its CI (rliable style).

    Args:
        stats: ``{method: {metric: entry}}`` as in ``comparison.json``; with ``kind="mean"`` an
            entry has ``mean``, ``mean_ci``, ``iqm`` (drawn as a diamond); with ``kind="poi"``
            it has ``poi: {"value", "ci"}`` (methods without it, the baseline, are left out).
        metrics: ``(key, label)`` of the panels, in order.
        path: output PNG path (parents are created).

    Keyword Args:
        kind: ``"mean"`` or ``"poi"`` (probability of improvement, x axis [0, 1]).
        title: figure title.

    Returns:
        the written path.

    Examples:
        >>> import tempfile, os
        >>> stats = {"sac": {"ap": {"mean": 0.5, "mean_ci": [0.4, 0.6], "iqm": 0.5}}}
        >>> plot_comparison_intervals(stats, [("ap", "average performance")],
        ...                           os.path.join(tempfile.mkdtemp(), "i.png")).suffix
        '.png'
    """
    if kind not in ("mean", "poi"):
        raise ValueError(f"kind must be 'mean' or 'poi', got {kind!r}.")
    if not metrics:
        raise ValueError("metrics must name at least one metric.")
    methods = [
        m for m in stats if kind == "mean" or any(stats[m][k].get("poi") for k, _ in metrics)
    ]
    if not methods:
        raise ValueError(f"no method has {kind!r} estimates to plot.")
    rows, cols = _grid(len(metrics))
    figure = Figure(figsize=(3.2 * cols + 1.5, (0.45 * len(methods) + 1.2) * rows))
    colors = {m: f"C{i % 10}" for i, m in enumerate(stats)}  # the same in both kinds
    for index, (key, label) in enumerate(metrics):
        axes = figure.add_subplot(rows, cols, index + 1)
        for row, method in enumerate(methods):
            entry = stats[method].get(key, {})
            if kind == "mean":
                point, (low, high) = entry.get("mean"), entry.get("mean_ci", (None, None))
            else:
                poi = entry.get("poi") or {}
                point, (low, high) = poi.get("value"), poi.get("ci", (None, None))
            if _finite(low) and _finite(high):
                axes.barh(row, high - low, left=low, height=0.6, color=colors[method], alpha=0.75)
            if _finite(point):
                axes.vlines(point, row - 0.3, row + 0.3, color="k", alpha=0.6)
            if kind == "mean" and _finite(entry.get("iqm")):
                axes.plot(entry["iqm"], row, marker="D", color="k", markersize=3, alpha=0.6)
        if kind == "poi":
            axes.axvline(0.5, color="grey", linestyle="--", linewidth=0.8)
            axes.set_xlim(-0.02, 1.02)
        axes.set_yticks(range(len(methods)), labels=methods if index % cols == 0 else [])
        axes.set_ylim(-0.6, len(methods) - 0.4)
        axes.invert_yaxis()
        axes.set_title(label, fontsize=9)
        axes.grid(True, axis="x", alpha=0.25)
        axes.tick_params(labelsize=8)
    if title:
        figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    return _save(figure, path)


def _normalized_curve(run: Mapping[str, Any], task: str) -> tuple[np.ndarray, np.ndarray] | None:
    """A run's ``[[frame, raw return], ...]`` curve of ``task``, normalised as the recipe's R."""
    points = np.asarray(run.get("curves", {}).get(task) or [], dtype=np.float64).reshape(-1, 2)
    if not len(points):
        return None
    env = (run.get("config") or {}).get("env") or {}
    try:
        low, high = dm_control_return_range(int(env["max_episode_steps"]), int(env["frame_skip"]))
    except (KeyError, TypeError, ValueError):
        logger.warning("no env.max_episode_steps / frame_skip in a run's config: raw returns")
        return points[:, 0], points[:, 1]
    return points[:, 0], normalize_returns(points[:, 1], low, high)


def plot_comparison_curves(
    runs: Mapping[str, Sequence[Mapping[str, Any]]],
    tasks: Sequence[str],
    path: str | os.PathLike,
    *,
    frames_per_task: int | None = None,
    reps: int = 2000,
    seed: int = 0,
    confidence: float = 0.95,
    title: str | None = None,
) -> Path:
    """One panel per task: each method's normalised evaluation return, mean across seeds with a
    shaded stratified-bootstrap CI of ``confidence`` (methods with one seed: the line only).

    The seeds' curves are linearly interpolated onto a common grid spanning the frames that
    every seed of the method evaluated (no extrapolation). Returns are normalised by the
    dm_control return range of each run's ``config.env`` (as the recipe normalises ``R``).

    Args:
        runs: ``{method: [results dict, ...]}`` (each with ``curves`` and ``config``).
        tasks: the sequence's tasks (one panel each).
        path: output PNG path (parents are created).

    Keyword Args:
        frames_per_task: draws the task boundaries ``i * frames_per_task``, ``i = 1 .. N-1``.
        reps: bootstrap replications of the bands.
        seed: seed of the bootstrap.
        confidence: coverage of the bands.
        title: figure title.

    Returns:
        the written path.

    Examples:
        >>> import tempfile, os
        >>> run = {"curves": {"a": [[0, 10.0], [100, 200.0]]},
        ...        "config": {"env": {"max_episode_steps": 250, "frame_skip": 4}}}
        >>> plot_comparison_curves({"sac": [run, run]}, ["a"],
        ...                        os.path.join(tempfile.mkdtemp(), "c.png"), reps=20).suffix
        '.png'
    """
    if not tasks:
        raise ValueError("tasks must name at least one task.")
    rows, cols = _grid(len(tasks))
    figure = Figure(figsize=(4.0 * cols, 3.0 * rows))
    for index, task in enumerate(tasks):
        axes = figure.add_subplot(rows, cols, index + 1)
        for number, (method, method_runs) in enumerate(runs.items()):
            curves = [c for c in (_normalized_curve(r, task) for r in method_runs) if c is not None]
            if not curves:
                continue
            start = max(x.min() for x, _ in curves)
            end = min(x.max() for x, _ in curves)
            if end < start:  # the seeds' evaluations do not overlap
                logger.warning("%s on %s: seeds' curves do not overlap; not drawn", method, task)
                continue
            points = max(len(x) for x, _ in curves)
            grid = np.linspace(start, end, max(1, min(points, _CURVE_POINTS)))
            values = np.stack([np.interp(grid, x, y) for x, y in curves])
            color = f"C{number % 10}"
            axes.plot(grid, values.mean(axis=0), color=color, label=f"{method} (n={len(curves)})")
            if len(curves) >= 2:
                low, high = mean_band(values, reps=reps, seed=seed + number, confidence=confidence)
                axes.fill_between(grid, low, high, color=color, alpha=0.2, linewidth=0)
        if frames_per_task:
            for i in range(1, len(tasks)):
                axes.axvline(i * frames_per_task, color="grey", linestyle="--", linewidth=0.8)
        axes.set_title(task, fontsize=9)
        axes.set_xlabel("frames", fontsize=8)
        axes.set_ylabel("normalised return", fontsize=8)
        axes.tick_params(labelsize=8)
        if index == 0:
            axes.legend(fontsize=7)
    if title:
        figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    return _save(figure, path)


def plot_sequence(
    sequence: str,
    seq: Mapping[str, Any],
    runs: Mapping[str, Sequence[Mapping[str, Any]]],
    out_dir: Path,
    *,
    reps: int,
    seed: int,
    confidence: float = 0.95,
) -> list[str]:
    """Every plot of one sequence's summary ``seq`` (``{method: [results, ...]}`` in ``runs``)
    under ``out_dir/<sequence>/``; returns their paths relative to ``out_dir``."""
    folder = re.sub(r"[^A-Za-z0-9._+-]+", "_", sequence)
    stats = {m: e["metrics"] for m, e in seq["methods"].items()}
    panels = [
        (m["key"], m["label"] + (" ↑" if m["higher_is_better"] else " ↓")) for m in seq["metrics"]
    ]
    paths = [
        plot_comparison_intervals(
            stats, panels, out_dir / folder / "intervals.png", title=f"{sequence}: mean, 95 % CI"
        )
    ]
    if seq["baseline"] and len(stats) > 1:
        title = f"{sequence}: P(method > {seq['baseline']}), on −scores for ↓ metrics"
        paths.append(
            plot_comparison_intervals(
                stats, panels, out_dir / folder / "poi.png", kind="poi", title=title
            )
        )
    if any(r.get("curves") for rs in runs.values() for r in rs):
        paths.append(
            plot_comparison_curves(
                runs,
                seq["tasks"],
                out_dir / folder / "learning_curves.png",
                frames_per_task=seq["frames_per_task"],
                reps=reps,
                seed=seed,
                confidence=confidence,
                title=f"{sequence}: evaluation return (mean, {confidence:.0%} CI across seeds)",
            )
        )
    with warnings.catch_warnings():  # cells no seed evaluated stay NaN (blank)
        warnings.simplefilter("ignore", RuntimeWarning)
        matrices = {
            m: np.nanmean([np.asarray(r["R"], float) for r in rs], axis=0) for m, rs in runs.items()
        }
    low = min(float(np.nanmin(R)) for R in matrices.values())
    high = max(float(np.nanmax(R)) for R in matrices.values())
    for method, R in matrices.items():
        name = re.sub(r"[^A-Za-z0-9._+-]+", "_", method)
        paths.append(
            plot_performance_matrix(
                R,
                seq["tasks"],
                out_dir / folder / f"R_{name}.png",
                title=f"{method}: R, mean of {len(runs[method])} seeds",
                value_range=(low, high) if high > low else None,
            )
        )
    return [p.relative_to(out_dir).as_posix() for p in paths]
