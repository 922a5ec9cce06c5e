"""Tests of the comparison tool on synthetic results files with known answers."""

import json
import logging
import os
import subprocess
import sys

import numpy as np
import pytest
from matplotlib.image import imread

from tests.wandb_offline import (
    find_offline_runs,
    offline_media_file,
    read_offline_history,
)
from torchrl_options.evaluation.compare import (
    compare_runs,
    improvement_probability,
    interval_estimates,
    load_runs,
    main,
)

REPS = 200
TASKS = ["cartpole-balance", "cartpole-balance_sparse", "cartpole-swingup"]
FRAMES_PER_TASK = 100


def _results(
    algo,
    seed,
    ap,
    forgetting=0.1,
    *,
    tasks=TASKS,
    frames_per_task=FRAMES_PER_TASK,
    modular=False,
    **extra,
):
    """A results.json payload as recipes/continual_soc.py writes it; R's last row is ``ap``."""
    n = len(tasks)
    R = np.full((n, n), 0.5)
    R[-1] = ap
    R[np.triu_indices(n, 2)] = np.nan  # evaluated up to the next task: null in the file
    raw_ap = 1000.0 * ap  # max_episode_steps 250 x frame_skip 4: normalised = raw / 1000
    curves = {
        t: [[f, raw_ap * f / (n * frames_per_task)] for f in range(0, n * frames_per_task + 1, 50)]
        for t in tasks
    }
    env = {"frames_per_task": frames_per_task, "max_episode_steps": 250, "frame_skip": 4}
    payload = {
        "algo": algo,
        "seed": seed,
        "tasks": list(tasks),
        "frames": n * frames_per_task,
        "config": {"algo": algo, "modular": modular, "env": env},
        "metrics": {
            "average_performance": ap,
            "forgetting": forgetting,
            "backward_transfer": -forgetting,
            "forward_transfer": None,
            "forward_transfer_zero_shot": 0.05,
        },
        "R": [[None if np.isnan(v) else v for v in row] for row in R.tolist()],
        "R_raw": [[None if np.isnan(v) else 1000.0 * v for v in row] for row in R.tolist()],
        "final_returns": dict(zip(tasks, (1000.0 * R[-1]).tolist())),
        "curves": curves,
    }
    payload.update(extra)
    return payload


def _write(path, payload):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload))
    return path


def _sweep(root, methods):
    """``methods``: {algo: [(average performance, forgetting) per seed]}, hydra-multirun style."""
    job = 0
    for algo, seeds in methods.items():
        for seed, (ap, fg) in enumerate(seeds):
            _write(root / str(job) / "results.json", _results(algo, seed, ap, fg))
            job += 1
    return root


def _assert_png(path):
    with open(path, "rb") as file:
        assert file.read(8) == b"\x89PNG\r\n\x1a\n"
    image = imread(path)
    assert image.shape[0] > 100 and image.shape[1] > 100 and image.std() > 0


def test_interval_estimates_ci_shrinks_with_more_seeds_and_is_reproducible():
    few = np.array([0.3, 0.45, 0.55, 0.7])
    many = np.tile(few, 8)  # the same spread over 8x the seeds: CI ~ 1 / sqrt(n)
    small, large = interval_estimates(few, reps=REPS), interval_estimates(many, reps=REPS)
    assert small["mean"] == pytest.approx(few.mean()) and large["n"] == 32
    width = lambda est: est["mean_ci"][1] - est["mean_ci"][0]  # noqa: E731
    assert 0 < width(large) < width(small) / 2  # sqrt(8) ~ 2.8 times narrower
    assert large["mean_ci"][0] < large["mean"] < large["mean_ci"][1]
    assert large["iqm_ci"][0] <= large["iqm"] <= large["iqm_ci"][1]
    assert interval_estimates(many, reps=REPS) == large  # seeded bootstrap
    state = np.random.get_state()[1].copy()
    interval_estimates(many, reps=REPS, seed=3)
    assert (np.random.get_state()[1] == state).all()  # the global RNG is restored


def test_single_seed_gets_its_value_and_undefined_cis():
    one = interval_estimates([0.7, None], reps=REPS)
    assert one["n"] == 1 and one["mean"] == one["iqm"] == 0.7
    assert all(np.isnan(one["mean_ci"])) and all(np.isnan(one["iqm_ci"]))
    poi = improvement_probability([0.9], [0.1, 0.2], reps=REPS)
    assert poi["value"] == 1.0 and all(np.isnan(poi["ci"]))
    assert np.isnan(improvement_probability([], [0.1], reps=REPS)["value"])


def test_probability_of_improvement_is_one_when_dominating_every_seed_and_zero_reversed(tmp_path):
    _sweep(tmp_path / "runs", {"sac": [(0.1, 0), (0.2, 0), (0.3, 0)], "soc": [(0.6, 0), (0.8, 0)]})
    out = compare_runs([tmp_path / "runs"], out_dir=tmp_path / "a", reps=REPS)
    seq = out["sequences"]["-".join(TASKS)]
    poi = seq["methods"]["soc"]["metrics"]["average_performance"]["poi"]
    assert poi == {"value": 1.0, "ci": [1.0, 1.0]}
    assert seq["methods"]["sac"]["metrics"]["average_performance"]["poi"] is None  # baseline
    final = seq["methods"]["soc"]["metrics"][f"final_return/{TASKS[1]}"]
    assert final["values"] == [0.6, 0.8] and final["poi"]["value"] == 1.0  # last row of R
    reversed_ = compare_runs([tmp_path / "runs"], baseline="soc", out_dir=tmp_path / "b", reps=REPS)
    poi = reversed_["sequences"]["-".join(TASKS)]["methods"]["sac"]["metrics"]
    assert poi["average_performance"]["poi"] == {"value": 0.0, "ci": [0.0, 0.0]}


def test_forgetting_lower_is_better_for_the_probability_of_improvement(tmp_path):
    # soc forgets less on every seed (and has the same performance): it improves on sac
    _sweep(tmp_path / "runs", {"sac": [(0.5, 0.4), (0.5, 0.5)], "soc": [(0.5, 0.0), (0.5, 0.1)]})
    out = compare_runs([tmp_path / "runs"], out_dir=tmp_path / "out", reps=REPS)
    metrics = out["sequences"]["-".join(TASKS)]["methods"]["soc"]["metrics"]
    assert metrics["forgetting"]["poi"]["value"] == 1.0
    assert metrics["forgetting"]["mean"] == pytest.approx(0.05)  # reported as is, not negated
    assert metrics["backward_transfer"]["poi"]["value"] == 1.0  # -forgetting: higher is better
    assert metrics["average_performance"]["poi"]["value"] == 0.5  # ties
    (forgetting,) = [
        m for m in out["sequences"]["-".join(TASKS)]["metrics"] if m["key"] == "forgetting"
    ]
    assert forgetting["higher_is_better"] is False
    markdown = (tmp_path / "out" / "comparison.md").read_text()
    assert "forgetting ↓ (lower is better; P on −scores)" in markdown


def test_confidence_reaches_every_interval(tmp_path):
    """``compare_runs(confidence=0.5)``: narrower CIs than at 0.95, for every metric's mean."""
    seeds = [(0.2, 0.1), (0.5, 0.3), (0.6, 0.0), (0.9, 0.4), (0.4, 0.2)]
    _sweep(tmp_path / "runs", {"sac": seeds})
    widths = {}
    for confidence in (0.5, 0.95):
        out = compare_runs(
            [tmp_path / "runs"],
            out_dir=tmp_path / str(confidence),
            reps=REPS,
            confidence=confidence,
        )
        metrics = out["sequences"]["-".join(TASKS)]["methods"]["sac"]["metrics"]
        widths[confidence] = {k: m["mean_ci"][1] - m["mean_ci"][0] for k, m in metrics.items()}
    for key in ("average_performance", "forgetting"):
        assert widths[0.5][key] < widths[0.95][key], key


def test_runs_are_grouped_by_sequence_then_method_with_the_fallback_labels(tmp_path, caplog):
    root = tmp_path / "results"
    for seed in range(2):  # benchmarks/results/<sequence>/<method>/seed<k>.json
        for name, extra in [
            ("sac", {}),
            ("sac+reservoir", {"method": "sac+reservoir"}),
            ("soc_moe_mer+modular", {"modular": True}),
        ]:
            algo = name.split("+")[0]
            kwargs = {"modular": extra.pop("modular", False), **extra}
            payload = _results(algo, seed, 0.5, sequence="default", **kwargs)
            _write(root / "default" / name / f"seed{seed}.json", payload)
        other = _results("sac", seed, 0.4, tasks=["walker-walk", "walker-run"])
        _write(root / "other" / f"seed{seed}.json", other)  # no "sequence": tasks joined
    _write(root / "default" / "notes.json", {"not": "results"})  # other JSON is ignored
    duplicate = _write(
        tmp_path / "copy" / "results.json", _results("sac", 0, 0.9, sequence="default")
    )
    with caplog.at_level(logging.WARNING):
        groups = load_runs([root, duplicate])
    assert sorted(groups) == ["default", "walker-walk-walker-run"]
    assert sorted(groups["default"]) == ["sac", "sac+reservoir", "soc_moe_mer+modular"]
    assert [r.seed for r in groups["default"]["sac"]] == [0, 1]
    assert "duplicate" in caplog.text and str(duplicate) in caplog.text
    assert sorted(groups["walker-walk-walker-run"]) == ["sac"]


def test_runs_of_a_sequence_with_different_budgets_or_tasks_raise_naming_them(tmp_path):
    a = _write(tmp_path / "a" / "results.json", _results("sac", 0, 0.5, sequence="s"))
    b = _write(
        tmp_path / "b" / "results.json", _results("soc", 0, 0.5, sequence="s", frames_per_task=50)
    )
    with pytest.raises(ValueError, match="differ in frame budget") as info:
        load_runs([tmp_path])
    assert str(a) in str(info.value) and str(b) in str(info.value)
    _write(b, _results("soc", 0, 0.5, sequence="s", tasks=["cartpole-balance", "x"]))
    with pytest.raises(ValueError, match="differ in tasks"):
        load_runs([tmp_path])


def test_no_results_and_unknown_baseline_are_clear_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no results files.*empty"):
        compare_runs([tmp_path / "empty"], out_dir=tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="no such file"):
        compare_runs([tmp_path / "missing"], out_dir=tmp_path / "out")
    bad = _write(tmp_path / "bad.json", {"algo": "sac"})
    with pytest.raises(ValueError, match="lacks the keys"):
        compare_runs([bad], out_dir=tmp_path / "out")
    _sweep(tmp_path / "runs", {"soc": [(0.5, 0.1)], "sac_mer": [(0.5, 0.1)]})
    with pytest.raises(ValueError, match=r"unknown baseline 'sac'.*\['sac_mer', 'soc'\]"):
        compare_runs([tmp_path / "runs"], out_dir=tmp_path / "out")


def test_markdown_json_and_plots_are_written(tmp_path):
    _sweep(tmp_path / "runs", {"sac": [(0.2, 0.3), (0.3, 0.2), (0.25, 0.25)], "soc": [(0.6, 0.1)]})
    continual = {"replay": "reservoir", "memory_size": 60, "memory_fraction": 0.25}
    _write(
        tmp_path / "runs" / "extra" / "results.json",
        _results("soc", 1, 0.7, 0.1, continual=continual),
    )
    out_dir = tmp_path / "out"
    out = compare_runs([tmp_path / "runs"], out_dir=out_dir, reps=REPS)
    written = json.loads((out_dir / "comparison.json").read_text())
    assert written == out
    seq = out["sequences"]["-".join(TASKS)]
    keys = [m["key"] for m in seq["metrics"]]
    assert "forward_transfer" not in keys  # None for every run: omitted
    assert keys[:4] == [
        "average_performance",
        "forgetting",
        "backward_transfer",
        "forward_transfer_zero_shot",
    ]
    assert seq["frames"] == 300 and seq["frames_per_task"] == 100
    assert (
        seq["methods"]["soc"]["memory"] == "replay=reservoir, memory_size=60, memory_fraction=0.25"
    )
    markdown = (out_dir / "comparison.md").read_text()
    assert f"## Sequence `{'-'.join(TASKS)}`" in markdown
    assert (
        "frame budget: 300 frames (100 per task)" in markdown and "seeds: sac 3, soc 2" in markdown
    )
    assert "memory budget: soc: replay=reservoir" in markdown
    assert "| average performance ↑ | sac | 3 | 0.250 [" in markdown
    assert "P(X > sac) [CI]" in markdown
    names = sorted(os.path.basename(p) for p in seq["plots"])
    assert names == ["R_sac.png", "R_soc.png", "intervals.png", "learning_curves.png", "poi.png"]
    for plot in seq["plots"]:
        _assert_png(out_dir / plot)
        assert f"]({plot})" in markdown


def test_command_line_writes_the_outputs_and_reports_errors(tmp_path, capsys):
    _sweep(tmp_path / "runs", {"sac": [(0.2, 0.3), (0.3, 0.2)], "soc": [(0.6, 0.1), (0.7, 0.1)]})
    command = [sys.executable, "-m", "torchrl_options.evaluation.compare", str(tmp_path / "runs")]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [*command, "--out", str(tmp_path / "out"), "--reps", "50"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == str(tmp_path / "out" / "comparison.md")
    assert "absl" not in done.stderr and "Warning" not in done.stderr
    summary = json.loads((tmp_path / "out" / "comparison.json").read_text())
    assert summary["reps"] == 50 and summary["baseline"] == "sac"
    assert main([str(tmp_path / "runs"), "--baseline", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "error: unknown baseline 'nope'" in capsys.readouterr().err


def test_wandb_logs_tables_and_plots_to_one_offline_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    for name in ("WANDB_CACHE_DIR", "WANDB_CONFIG_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(name, str(tmp_path / "wandb_home"))
    _sweep(tmp_path / "runs", {"sac": [(0.2, 0.3), (0.3, 0.2)], "soc": [(0.6, 0.1), (0.7, 0.1)]})
    out = compare_runs(
        [tmp_path / "runs"], out_dir=tmp_path / "out", reps=REPS, wandb=True, wandb_project="t"
    )
    assert out["outputs"]["wandb"]["mode"] == "offline"
    (run,) = find_offline_runs(tmp_path / "out")
    rows = read_offline_history(run)
    sequence = "-".join(TASKS)
    (row,) = [r for r in rows if f"comparison/{sequence}" in r]
    table = json.loads(offline_media_file(run, row[f"comparison/{sequence}"]).read_text())
    by_key = {(r[0], r[1]): dict(zip(table["columns"], r)) for r in table["data"]}
    soc = by_key[("average_performance", "soc")]
    expected = out["sequences"][sequence]["methods"]["soc"]["metrics"]["average_performance"]
    assert soc["mean"] == pytest.approx(0.65) and soc["poi"] == 1.0
    assert [soc["mean_low"], soc["mean_high"]] == pytest.approx(expected["mean_ci"])
    images = {k for k in row if k.startswith(f"plots/{sequence}/")}
    assert f"plots/{sequence}/intervals" in images and f"plots/{sequence}/learning_curves" in images
    image = row[f"plots/{sequence}/intervals"]
    assert image["_type"] == "image-file" and offline_media_file(run, image).stat().st_size > 0
