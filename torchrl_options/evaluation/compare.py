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
import json
import logging
import math
import os
import sys
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_options.evaluation._compare_plots import plot_sequence
from torchrl_options.evaluation._compare_report import log_to_wandb, markdown_report
from torchrl_options.evaluation.intervals import improvement_probability, interval_estimates
from torchrl_options.evaluation.run_results import RunResult, load_runs

logger = logging.getLogger(__name__)

# the estimates (intervals.py) and the run loader (run_results.py): importable from here too
__all__ = [
    "RunResult",
    "compare_runs",
    "improvement_probability",
    "interval_estimates",
    "load_runs",
]

#: ``(key in results["metrics"], label, higher is better)``, in table order.
METRICS = (
    ("average_performance", "average performance", True),
    ("forgetting", "forgetting", False),
    ("backward_transfer", "backward transfer", True),
    ("forward_transfer", "forward transfer", True),
    ("forward_transfer_zero_shot", "forward transfer (zero-shot)", True),
)


def _key_seed(seed: int, *parts: str) -> int:
    """A seed per estimate, independent of the order the estimates are computed in."""
    return zlib.crc32("/".join((str(seed), *parts)).encode())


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
    # every score once: the estimates of each method and the baseline's side of each P(X > Y)
    scores = {
        m: {k: [_metric_scores(r, k) for r in rs] for k, _, _ in keys} for m, rs in methods.items()
    }
    keys = [m for m in keys if any(v is not None for s in scores.values() for v in s[m[0]])]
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
            estimate = interval_estimates(
                scores[method][key],
                reps=reps,
                confidence=confidence,
                seed=_key_seed(seed, sequence, key, method),
            )
            estimate["poi"] = None
            if has_baseline and method != baseline:
                estimate["poi"] = improvement_probability(
                    scores[method][key],
                    scores[baseline][key],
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
