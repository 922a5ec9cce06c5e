"""The ``results.json`` files of ``recipes/continual_soc.py`` runs, found under folders and
grouped by task sequence and method, for :mod:`torchrl_options.evaluation.compare`.

Runs are grouped by ``sequence`` (``"-".join(tasks)`` when a results file has none), then by
``method`` (``algo``, plus ``"+modular"`` when ``config.modular``, when it has none); the seeds
of a group are its runs.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

__all__ = ["RunResult", "load_runs"]

_REQUIRED = ("algo", "seed", "tasks", "metrics", "R")


@dataclass
class RunResult:
    """One run's ``results.json``, with the labels it is grouped by.

    Examples:
        >>> run = RunResult.from_results(Path("results.json"), {"algo": "soc_moe_mer",
        ...     "seed": 1, "tasks": ["a", "b"], "config": {"modular": True}})
        >>> run.sequence, run.method, run.seed
        ('a-b', 'soc_moe_mer+modular', 1)
    """

    path: Path
    sequence: str
    method: str
    seed: int
    tasks: list[str]
    frames: int | None
    frames_per_task: int | None
    results: dict[str, Any] = field(repr=False)

    @classmethod
    def from_results(cls, path: Path, results: dict[str, Any]) -> RunResult:
        config = results.get("config") or {}
        tasks = [str(t) for t in results["tasks"]]
        method = results.get("method") or (
            str(results["algo"]) + ("+modular" if config.get("modular") else "")
        )
        per_task = (config.get("env") or {}).get("frames_per_task")
        return cls(
            path=path,
            sequence=str(results.get("sequence") or "-".join(tasks)),
            method=str(method),
            seed=int(results["seed"]),
            tasks=tasks,
            frames=None if results.get("frames") is None else int(results["frames"]),
            frames_per_task=None if per_task is None else int(per_task),
            results=results,
        )


def _read_results(path: Path, explicit: bool) -> dict[str, Any] | None:
    """The results dict in ``path``; ``None`` for another JSON file found by a search."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        if explicit or path.name == "results.json":
            raise ValueError(f"{path} is not a readable results JSON file: {err}") from err
        return None
    if isinstance(data, dict) and all(key in data for key in _REQUIRED):
        return data
    if explicit or path.name == "results.json":
        missing = [k for k in _REQUIRED if not isinstance(data, dict) or k not in data]
        raise ValueError(f"{path} is not a results file: it lacks the keys {missing}")
    return None


def load_runs(paths: Sequence[str | os.PathLike]) -> dict[str, dict[str, list[RunResult]]]:
    """The runs under ``paths``, ``{sequence: {method: [run, ...]}}`` (seeds in order).

    A directory is searched recursively for ``results.json`` and for other ``*.json`` files
    that have the results schema; a file is read as results. A second run of the same
    (sequence, method, seed) is skipped with a warning (the first path in sorted order wins).

    Raises:
        FileNotFoundError: a path does not exist, or no results file was found.
        ValueError: a file is not a results file, or the runs of a sequence differ in tasks
            or in frame budget (names the runs).
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    found: dict[Path, dict[str, Any]] = {}
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise FileNotFoundError(f"no such file or directory: {path}")
        candidates = (
            [(path, True)] if path.is_file() else [(p, False) for p in path.rglob("*.json")]
        )
        for candidate, explicit in sorted(candidates):
            if candidate.resolve() in found:
                continue
            results = _read_results(candidate, explicit)
            if results is not None:
                found[candidate.resolve()] = results
    if not found:
        raise FileNotFoundError(
            "no results files (results.json, or *.json with the keys "
            f"{list(_REQUIRED)}) under: {', '.join(str(p) for p in paths)}"
        )
    groups: dict[str, dict[str, list[RunResult]]] = {}
    seen: dict[tuple[str, str, int], Path] = {}
    for path, results in sorted(found.items()):
        run = RunResult.from_results(path, results)
        key = (run.sequence, run.method, run.seed)
        if key in seen:
            logger.warning(
                "skipping %s: a duplicate of %s (%s, %s, seed %d)", path, seen[key], *key
            )
            continue
        seen[key] = path
        groups.setdefault(run.sequence, {}).setdefault(run.method, []).append(run)
    for sequence, methods in groups.items():
        runs = [run for method_runs in methods.values() for run in method_runs]
        for what, value in (
            ("tasks", lambda r: tuple(r.tasks)),
            ("frame budget (frames, env.frames_per_task)", lambda r: (r.frames, r.frames_per_task)),
        ):
            by_value: dict[Any, list[str]] = {}
            for run in runs:
                by_value.setdefault(value(run), []).append(str(run.path))
            if len(by_value) > 1:
                detail = "; ".join(f"{v} in {', '.join(p)}" for v, p in by_value.items())
                raise ValueError(f"the runs of sequence {sequence!r} differ in {what}: {detail}")
        for method_runs in methods.values():
            method_runs.sort(key=lambda r: r.seed)
    return groups
