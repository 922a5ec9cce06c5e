"""The reports of :mod:`torchrl_options.evaluation.compare`: ``comparison.md`` (one table per
task sequence) and the upload of the tables and plots to one W&B run.

Both read the JSON-ready summary :func:`~torchrl_options.evaluation.compare.compare_runs`
returns: the estimates are computed once, there.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["log_to_wandb", "markdown_report"]


def _fmt(value: Any) -> str:
    return f"{value:.3f}" if value is not None and math.isfinite(value) else "n/a"


def _fmt_ci(point: Any, ci: Sequence[Any]) -> str:
    return f"{_fmt(point)} [{_fmt(ci[0])}, {_fmt(ci[1])}]"


def markdown_report(summary: Mapping[str, Any]) -> str:
    """``comparison.md``: one table per sequence (a row per metric and method)."""
    lines = [
        "# Comparison",
        "",
        f"Mean and IQM across seeds with {summary['confidence']:.0%} stratified-bootstrap CIs "
        f"(rliable, {summary['reps']} replications, seed {summary['seed']}); P(X > baseline) is "
        "the probability that a seed of the method beats a seed of the baseline "
        "(for ↓ metrics, computed on the negated scores). n/a: undefined (fewer than 2 seeds, "
        "or no run reports the metric).",
    ]
    for sequence, seq in summary["sequences"].items():
        methods = seq["methods"]
        base = seq["baseline"]
        seeds = ", ".join(f"{m} {e['n_seeds']}" for m, e in methods.items())
        lines += ["", f"## Sequence `{sequence}`", ""]
        lines.append(f"- tasks: {' → '.join(seq['tasks'])}")
        budget = f"{seq['frames']} frames" if seq["frames"] is not None else "unknown frames"
        if seq["frames_per_task"] is not None:
            budget += f" ({seq['frames_per_task']} per task)"
        lines.append(f"- frame budget: {budget}")
        lines.append(f"- seeds: {seeds}")
        memory = {m: e["memory"] for m, e in methods.items() if e["memory"]}
        if memory:
            lines.append("- memory budget: " + "; ".join(f"{m}: {t}" for m, t in memory.items()))
        poi_header = f"P({{method}} > {base}) [CI]" if base else "P(improvement) [CI]"
        lines += [
            "",
            f"| metric | method | seeds | mean [CI] | IQM [CI] | {poi_header.format(method='X')} |",
            "|---|---|---|---|---|---|",
        ]
        for metric in seq["metrics"]:
            arrow = "↑" if metric["higher_is_better"] else "↓ (lower is better; P on −scores)"
            for number, (method, entry) in enumerate(methods.items()):
                est = entry["metrics"][metric["key"]]
                poi = est["poi"]
                poi_text = "baseline" if method == base else "n/a"
                if poi is not None:
                    poi_text = _fmt_ci(poi["value"], poi["ci"])
                label = f"{metric['label']} {arrow}" if number == 0 else ""
                lines.append(
                    f"| {label} | {method} | {est['n']} | {_fmt_ci(est['mean'], est['mean_ci'])} "
                    f"| {_fmt_ci(est['iqm'], est['iqm_ci'])} | {poi_text} |"
                )
        if seq.get("plots"):
            lines += ["", *[f"![{Path(p).stem}]({p})" for p in seq["plots"]]]
    return "\n".join(lines) + "\n"


def log_to_wandb(summary: Mapping[str, Any], out_dir: Path, project: str) -> dict[str, Any]:
    """Logs the tables and plots to one W&B run (mode: ``WANDB_MODE``, else online only with
    ``WANDB_API_KEY`` set, as the recipe's ``logger.mode=auto``)."""
    import wandb

    mode = os.environ.get("WANDB_MODE") or (
        "online" if os.environ.get("WANDB_API_KEY") else "offline"
    )
    mode = "offline" if mode == "dryrun" else mode
    config = {k: summary[k] for k in ("baseline", "reps", "seed", "confidence")}
    run = wandb.init(
        project=project,
        name="comparison",
        job_type="comparison",
        dir=str(out_dir),
        mode=mode,
        config={**config, "sequences": list(summary["sequences"])},
    )
    columns = ["metric", "method", "seeds", "mean", "mean_low", "mean_high", "iqm", "iqm_low"]
    columns += ["iqm_high", "poi", "poi_low", "poi_high", "higher_is_better"]
    for sequence, seq in summary["sequences"].items():
        data = []
        for metric in seq["metrics"]:
            for method, entry in seq["methods"].items():
                est = entry["metrics"][metric["key"]]
                poi = est["poi"] or {"value": None, "ci": [None, None]}
                row = [metric["key"], method, est["n"], est["mean"], *est["mean_ci"], est["iqm"]]
                row += [*est["iqm_ci"], poi["value"], *poi["ci"], metric["higher_is_better"]]
                data.append(row)  # the summary is JSON-ready: None for NaN
        payload: dict[str, Any] = {
            f"comparison/{sequence}": wandb.Table(columns=columns, data=data)
        }
        for plot in seq["plots"]:
            payload[f"plots/{sequence}/{Path(plot).stem}"] = wandb.Image(str(out_dir / plot))
        run.log(payload)
    info = {"id": run.id, "mode": mode, "url": getattr(run, "url", None), "dir": None}
    if mode != "disabled":  # offline: ``wandb sync <dir>`` uploads it
        info["dir"] = str(Path(run.dir).parent)
    run.finish()
    return info
