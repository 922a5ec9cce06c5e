"""Scale-out paths of recipes/continual_soc.py on this machine: ``collector.backend=ray`` (TorchRL's
``RayCollector``, a local Ray runtime) and a hydra multirun through hydra's submitit launcher with
its local executor, the SLURM launcher's twin (``hydra/launcher=submitit_slurm`` differs from it
only by the executor). Each test is skipped when its optional extra (``.[ray]``, ``.[slurm]``) is
not installed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest

from tests.recipes.test_continual_soc import EAGER, SCRIPT, _compose
from tests.recipes.test_continual_soc import TINY as RECIPE_TINY

RESULT_KEYS = {"R", "R_raw", "metrics", "algo", "seed", "tasks", "frames", "config", "curves"}

# the recipe tests' tiny budget, evaluated and checkpointed less often (process start-up dominates)
TINY = [*RECIPE_TINY, "eval.interval_frames=100", "checkpoint.interval_frames=200"]


def _mode_per_batch(run_dir: Path) -> list[float]:
    lines = (run_dir / "csv" / "continual_soc" / "scalars" / "train" / "mode.csv").read_text()
    return [float(line.split(",")[1]) for line in lines.split()]


def test_ray_backend_two_workers(recipe, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    # TorchRL waits a hard-coded 60 s for the workers to join the weight-sync process group;
    # on a loaded 2-core machine two Ray workers importing torch, torchrl and dm_control took
    # longer (a CI run beside two training runs, 2026-12-17). The master waits in this process.
    monkeypatch.setattr("torchrl.weight_update._ray._DIST_TIMEOUT", timedelta(seconds=300))
    run_dir = tmp_path / "run"
    overrides = ["algo=soc", f"run_dir={run_dir}", *TINY, "logger.backend=csv"]
    cfg = _compose([*overrides, "collector.backend=ray", "collector.num_workers=2"])
    try:
        results = recipe.train(cfg, run_dir)
        # the collector's shutdown() shut down the Ray runtime it started
        assert not ray.is_initialized()
    finally:
        if ray.is_initialized():
            ray.shutdown()
    on_disk = json.loads((run_dir / "results.json").read_text())
    assert RESULT_KEYS <= set(on_disk)
    assert on_disk["frames"] == 200 and on_disk["algo"] == "soc"
    R = np.asarray(on_disk["R"], dtype=float)
    assert R.shape == (2, 2) and np.isfinite(R).all()
    assert on_disk["R"] == results["R"]
    # 4 batches of 25 frames from each worker: both workers' schedules switch task together
    assert _mode_per_batch(run_dir) == [0.0, 0.0, 1.0, 1.0]


def test_submitit_local_multirun_writes_one_run_dir_per_job(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    sweep = tmp_path / "sweep"
    env = {
        **os.environ,
        "WANDB_MODE": "offline",
        "WANDB_SILENT": "true",
        "OMP_NUM_THREADS": "1",
    }
    # the recipe puts its own folder on the jobs' PYTHONPATH (they unpickle its modules)
    env.pop("PYTHONPATH", None)
    args = [
        "-m",
        "seed=0,1",
        "hydra/launcher=submitit_local",
        "hydra.launcher.timeout_min=10",
        f"hydra.sweep.dir={sweep}",
        "algo=sac",
        *TINY,
        "env.tasks=[cartpole-balance]",
        "logger.backend=none",
    ]
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *args, *EAGER],  # EAGER after -m: flags come first
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=400,
    )
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    for job, seed in ((0, 0), (1, 1)):
        # run_dir defaults to hydra's output dir: one per job, not one per second
        results = json.loads((sweep / str(job) / "results.json").read_text())
        assert RESULT_KEYS <= set(results)
        assert results["seed"] == seed and results["frames"] == 100
        assert results["config"]["run_dir"] == str(sweep / str(job))
        assert np.isfinite(np.asarray(results["R"], dtype=float)).all()
    # the jobs ran through submitit (its folder holds each job's pickled result)
    assert len(list((sweep / ".submitit").glob("*/*_result.pkl"))) == 2
