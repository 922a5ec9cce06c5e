"""Compare methods across seeds on your own sweeps: rliable interval estimates of the continual
metrics, probabilities of improvement over a baseline, tables, plots and a W&B summary run.

Run it on the ``results.json`` files of ``recipes/continual_soc.py`` (hydra multirun
directories, ``benchmarks/results/<sequence>/<method>/seed<k>.json`` folders, or the files)::

    python -m torchrl_options.evaluation.compare runs/multirun/2025-01-01_00-00-00 \\
        --baseline sac --out comparison --reps 2000 [--wandb]

Runs are grouped by ``sequence`` (``"-".join(tasks)`` when a results file has none), then by
``method`` (``algo``, plus ``"+modular"`` when ``config.modular``, when it has none); the seeds
of a group are its runs. For every metric (average performance, forgetting, backward transfer,
forward transfer and zero-shot forward transfer, and the final normalised return of each task:
the last row of ``R``) each method gets its mean and IQM with 95 % stratified-bootstrap CIs
(Agarwal et al. 2021, "Deep RL at the Edge of the Statistical Precipice", via ``rliable``), and
its probability of improvement ``P(X > Y)`` over the baseline with a CI. Forgetting is better
when lower: its probability of improvement is computed on the negated scores.

A method with a single seed gets its mean and IQM (the one value) and, for the probability of
improvement, the point value; its CIs are undefined: ``NaN`` from :func:`interval_estimates` and
:func:`improvement_probability`, ``None`` in the dict :func:`compare_runs` returns (``null`` in
``comparison.json``) and ``n/a`` in ``comparison.md``. Bootstraps are seeded (``seed``), so the
same inputs give the same numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import sys
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_options.evaluation._compare_plots import (
    log_to_wandb,
    markdown_report,
    plot_sequence,
)

logger = logging.getLogger(__name__)

__all__ = ["RunResult", "compare_runs", "improvement_probability", "interval_estimates"]

#: ``(key in results["metrics"], label, higher is better)``, in table order.
METRICS = (
    ("average_performance", "average performance", True),
    ("forgetting", "forgetting", False),
    ("backward_transfer", "backward transfer", True),
    ("forward_transfer", "forward transfer", True),
    ("forward_transfer_zero_shot", "forward transfer (zero-shot)", True),
)
_REQUIRED = ("algo", "seed", "tasks", "metrics", "R")
_NAN_CI = [math.nan, math.nan]


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError as err:
        raise ImportError(
            f"compare needs rliable ({err}): pip install 'torchrl-options[compare]'"
        ) from err
    return library, metrics


@contextlib.contextmanager
def seeded_global_numpy(seed: int) -> Iterator[None]:
    """Seeds numpy's global RNG for the block, then restores its state.

    ``rliable``'s stratified bootstraps draw their indices from ``np.random`` (not from their
    ``random_state``), so this is what makes their CIs reproducible.
    """
    state = np.random.get_state()
    np.random.seed(seed % 2**32)
    try:
        yield
    finally:
        np.random.set_state(state)


def _key_seed(seed: int, *parts: str) -> int:
    """A seed per estimate, independent of the order the estimates are computed in."""
    return zlib.crc32("/".join((str(seed), *parts)).encode())


def _mean_and_iqm(scores: np.ndarray) -> np.ndarray:
    _, metrics = _rliable()
    return np.array([metrics.aggregate_mean(scores), metrics.aggregate_iqm(scores)])


def interval_estimates(
    scores: Sequence[float | None], *, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> dict[str, Any]:
    """Mean and IQM of one method's per-seed scores, with stratified-bootstrap CIs (rliable).

    ``None`` and NaN scores (a metric a run does not define) are left out. With fewer than two
    scores the CIs are undefined (``NaN``): the bootstrap of one seed is that seed.

    Args:
        scores: one value per seed.

    Keyword Args:
        reps: bootstrap replications.
        confidence: coverage of the intervals.
        seed: seed of the bootstrap.

    Returns:
        ``{"n", "values", "mean", "mean_ci": [low, high], "iqm", "iqm_ci": [low, high]}``.

    Examples:
        >>> out = interval_estimates([0.2, 0.4, 0.6, 0.8], reps=200)
        >>> round(out["mean"], 3), out["n"], out["mean_ci"][0] < 0.5 < out["mean_ci"][1]
        (0.5, 4, True)
        >>> interval_estimates([0.7])["mean_ci"]
        [nan, nan]
    """
    values = np.asarray([float(v) for v in scores if v is not None and math.isfinite(v)])
    out: dict[str, Any] = {"n": int(values.size), "values": values.tolist()}
    out.update(mean=math.nan, mean_ci=list(_NAN_CI), iqm=math.nan, iqm_ci=list(_NAN_CI))
    if values.size == 0:
        return out
    if values.size == 1:
        out.update(mean=float(values[0]), iqm=float(values[0]))
        return out
    library, _ = _rliable()
    with seeded_global_numpy(seed):
        point, interval = library.get_interval_estimates(
            {"x": values.reshape(-1, 1)},
            _mean_and_iqm,
            reps=reps,
            confidence_interval_size=confidence,
        )
    (mean, iqm), ci = point["x"], interval["x"]
    out.update(mean=float(mean), iqm=float(iqm))
    out.update(
        mean_ci=[float(ci[0, 0]), float(ci[1, 0])], iqm_ci=[float(ci[0, 1]), float(ci[1, 1])]
    )
    return out


def improvement_probability(
    scores: Sequence[float | None],
    baseline_scores: Sequence[float | None],
    *,
    lower_is_better: bool = False,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """``P(X > Y)``: the probability that a seed of method X beats a seed of the baseline Y
    (``rliable.metrics.probability_of_improvement``), with a stratified-independent-bootstrap
    CI; computed on the negated scores when ``lower_is_better`` (forgetting).

    ``None`` / NaN scores are left out. The CI is undefined (``NaN``) unless both sides have two
    scores or more; the value is ``NaN`` when a side has none.

    Examples:
        >>> improvement_probability([0.9, 0.8, 0.95], [0.1, 0.2, 0.3], reps=200)
        {'value': 1.0, 'ci': [1.0, 1.0]}
        >>> improvement_probability([0.1, 0.2], [0.5, 0.6], lower_is_better=True, reps=200)
        {'value': 1.0, 'ci': [1.0, 1.0]}
    """
    sign = -1.0 if lower_is_better else 1.0
    x, y = (
        sign * np.asarray([float(v) for v in s if v is not None and math.isfinite(v)])
        for s in (scores, baseline_scores)
    )
    if x.size == 0 or y.size == 0:
        return {"value": math.nan, "ci": list(_NAN_CI)}
    library, metrics = _rliable()
    x, y = x.reshape(-1, 1), y.reshape(-1, 1)
    if x.size < 2 or y.size < 2:
        return {"value": float(metrics.probability_of_improvement(x, y)), "ci": list(_NAN_CI)}
    with seeded_global_numpy(seed):
        point, interval = library.get_interval_estimates(
            {"x,y": [x, y]},
            lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
            reps=reps,
            confidence_interval_size=confidence,
        )
    ci = interval["x,y"]
    return {"value": float(point["x,y"][0]), "ci": [float(ci[0, 0]), float(ci[1, 0])]}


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


def _metric_scores(run: RunResult, key: str) -> float | None:
    if key.startswith("final_return/"):
        task = key.split("/", 1)[1]
        value = np.asarray(run.results["R"], dtype=np.float64)[-1, run.tasks.index(task)]
        return float(value)
    value = (run.results.get("metrics") or {}).get(key)
    return None if value is None else float(value)


def _memory(runs: list[RunResult]) -> str | None:
    """The memory budgets the runs report (``results["continual"]``), as text."""
    budgets = []
    for run in runs:
        info = run.results.get("continual") or {}
        text = ", ".join(
            f"{k}={info[k]:.3g}" if isinstance(info[k], float) else f"{k}={info[k]}"
            for k in ("replay", "memory_size", "memory_fraction")
            if info.get(k) is not None
        )
        if text and text not in budgets:
            budgets.append(text)
    return "; ".join(budgets) or None


def _summarize(
    sequence: str,
    methods: dict[str, list[RunResult]],
    baseline: str | None,
    reps: int,
    seed: int,
    confidence: float,
) -> dict[str, Any]:
    first = next(iter(methods.values()))[0]
    keys = [(k, label, higher) for k, label, higher in METRICS]
    keys += [(f"final_return/{t}", f"final return: {t}", True) for t in first.tasks]
    runs = [run for method_runs in methods.values() for run in method_runs]
    keys = [m for m in keys if any(_metric_scores(r, m[0]) is not None for r in runs)]
    order = sorted(methods, key=lambda m: (m != baseline, m))
    has_baseline = baseline in methods
    if baseline is not None and not has_baseline:
        logger.warning(
            "sequence %r has no %r runs: no probabilities of improvement", sequence, baseline
        )
    stats: dict[str, Any] = {}
    for method in order:
        entry: dict[str, Any] = {
            "n_seeds": len(methods[method]),
            "seeds": [r.seed for r in methods[method]],
            "runs": [str(r.path) for r in methods[method]],
            "memory": _memory(methods[method]),
            "metrics": {},
        }
        for key, _, higher in keys:
            scores = [_metric_scores(r, key) for r in methods[method]]
            estimate = interval_estimates(
                scores,
                reps=reps,
                confidence=confidence,
                seed=_key_seed(seed, sequence, key, method),
            )
            estimate["poi"] = None
            if has_baseline and method != baseline:
                base = [_metric_scores(r, key) for r in methods[baseline]]
                estimate["poi"] = improvement_probability(
                    scores,
                    base,
                    lower_is_better=not higher,
                    reps=reps,
                    confidence=confidence,
                    seed=_key_seed(seed, sequence, key, method, "poi"),
                )
            entry["metrics"][key] = estimate
        stats[method] = entry
    return {
        "tasks": first.tasks,
        "frames": first.frames,
        "frames_per_task": first.frames_per_task,
        "baseline": baseline if has_baseline else None,
        "metrics": [{"key": k, "label": label, "higher_is_better": h} for k, label, h in keys],
        "methods": stats,
    }


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def compare_runs(
    paths: Sequence[str | os.PathLike],
    *,
    baseline: str | None = "sac",
    out_dir: str | os.PathLike = "comparison",
    reps: int = 2000,
    seed: int = 0,
    confidence: float = 0.95,
    wandb: bool = False,
    wandb_project: str = "torchrl_options",
) -> dict[str, Any]:
    """Compares the methods of the runs under ``paths``; writes ``comparison.md``,
    ``comparison.json`` and PNG plots per sequence to ``out_dir``.

    Args:
        paths: directories searched recursively for results files, or results files.

    Keyword Args:
        baseline: the method the others are compared to (probability of improvement); ``None``
            for none. A sequence without baseline runs gets no probabilities (a warning).
        out_dir: output directory (created).
        reps: bootstrap replications (rliable recommends >= 2000; tests use fewer).
        seed: seed of the bootstraps (same inputs and seed: same numbers).
        confidence: coverage of the intervals.
        wandb: also log the tables and plots to one W&B run (``WANDB_MODE`` respected).
        wandb_project: its project.

    Returns:
        the content of ``comparison.json``: ``{"baseline", "reps", "seed", "confidence",
        "sequences": {name: {"tasks", "frames", "frames_per_task", "baseline", "metrics",
        "methods": {method: {"n_seeds", "seeds", "runs", "memory", "metrics": {key: {"n",
        "values", "mean", "mean_ci", "iqm", "iqm_ci", "poi": {"value", "ci"} | None}}}},
        "plots"}}, "outputs"}``; undefined numbers are ``None``.

    Raises:
        FileNotFoundError: no results found under ``paths`` (names them).
        ValueError: ``baseline`` is not a method of any run (lists those there are), or the
            runs of a sequence differ in tasks or frame budget.

    Examples:
        >>> import json, tempfile, pathlib
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> for algo, ap in [("sac", [0.2, 0.3]), ("soc", [0.6, 0.7])]:
        ...     for seed, value in enumerate(ap):
        ...         _ = (root / f"{algo}{seed}.json").write_text(json.dumps({
        ...             "algo": algo, "seed": seed, "tasks": ["a"], "frames": 100,
        ...             "metrics": {"average_performance": value}, "R": [[value]]}))
        >>> out = compare_runs([root], out_dir=root / "out", reps=50)
        >>> out["sequences"]["a"]["methods"]["soc"]["metrics"]["average_performance"]["poi"]
        {'value': 1.0, 'ci': [1.0, 1.0]}
        >>> (root / "out" / "comparison.md").exists()
        True
    """
    groups = load_runs(paths)
    available = sorted({m for methods in groups.values() for m in methods})
    if baseline is not None and baseline not in available:
        raise ValueError(f"unknown baseline {baseline!r}: the runs' methods are {available}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"baseline": baseline, "reps": reps, "seed": seed}
    summary.update(confidence=confidence, sequences={})
    for sequence in sorted(groups):
        seq = _summarize(sequence, groups[sequence], baseline, reps, seed, confidence)
        runs = {m: [r.results for r in groups[sequence][m]] for m in seq["methods"]}
        curve_seed = _key_seed(seed, sequence, "curves")
        seq["plots"] = plot_sequence(
            sequence, seq, runs, out, reps=reps, seed=curve_seed, confidence=confidence
        )
        summary["sequences"][sequence] = seq
    summary = _jsonable(summary)
    summary["outputs"] = {
        "markdown": str(out / "comparison.md"),
        "json": str(out / "comparison.json"),
    }
    (out / "comparison.md").write_text(markdown_report(summary))
    if wandb:
        summary["outputs"]["wandb"] = log_to_wandb(summary, out, wandb_project)
    (out / "comparison.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
    logger.info("wrote %s and %s", out / "comparison.md", out / "comparison.json")
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: ``python -m torchrl_options.evaluation.compare RUN_DIR... [options]``."""
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_options.evaluation.compare",
        description="Compare methods across seeds (rliable CIs, probability of improvement).",
    )
    parser.add_argument(
        "paths", nargs="+", metavar="RUN_DIR", help="run directories or results files"
    )
    parser.add_argument(
        "--baseline", default="sac", help="method compared against, or 'none' (default: sac)"
    )
    parser.add_argument(
        "--out", default="comparison", help="output directory (default: ./comparison)"
    )
    parser.add_argument(
        "--reps", type=int, default=2000, help="bootstrap replications (default: 2000)"
    )
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default: 0)")
    parser.add_argument("--wandb", action="store_true", help="log tables and plots to one W&B run")
    parser.add_argument("--wandb-project", default="torchrl_options", help="W&B project")
    args = parser.parse_args(argv)
    if args.reps < 1:
        parser.error("--reps must be >= 1")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)  # rliable: a line per estimate
    try:
        summary = compare_runs(
            args.paths,
            baseline=None if args.baseline.lower() == "none" else args.baseline,
            out_dir=args.out,
            reps=args.reps,
            seed=args.seed,
            wandb=args.wandb,
            wandb_project=args.wandb_project,
        )
    except (FileNotFoundError, ValueError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(summary["outputs"]["markdown"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
