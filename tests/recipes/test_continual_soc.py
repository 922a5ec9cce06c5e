"""recipes/continual_soc.py end to end on tiny budgets: every algo, W&B read back, bad configs,
SIGKILL + resume, two collector workers. Real dm_control, real collectors, real wandb (offline)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from tests.wandb_offline import (
    find_offline_runs,
    offline_media_file,
    read_offline_history,
    read_offline_summary,
)
from torchrl_options.checkpoint import load_checkpoint

RECIPES = Path(__file__).resolve().parents[2] / "recipes"
SCRIPT = RECIPES / "continual_soc.py"

# The tests run the recipe eager whatever the yaml's default: compiling costs tens of seconds
# per graph on a CPU. The tests about compiling pass compile.compile=true after this (the last
# value of a key wins).
EAGER = ["compile.compile=false"]

TASKS = "[cartpole-balance,cartpole-swingup]"
# a tiny budget for any task list; TINY adds the default two tasks
TINY_BUDGET = [
    "env.frames_per_task=100",
    "env.max_episode_steps=25",
    "collector.frames_per_batch=50",
    "optim.updates_per_batch=2",
    "optim.init_random_frames=50",
    "optim.batch_size=32",
    "model.num_cells=32",
    "model.num_experts=4",
    "model.expert_hidden=16",
    "continual.memory_size=1000",
    "eval.interval_frames=50",
    "eval.num_episodes=1",
    "checkpoint.interval_frames=100",
    "exploration.annealing_num_steps=100",
]
TINY = [f"env.tasks={TASKS}", *TINY_BUDGET]


def _compose(overrides: list[str]):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(RECIPES / "config"), version_base="1.3"):
        return compose("continual_soc", overrides=[*EAGER, *overrides])


def _check_run_dir(run_dir: Path, num_tasks: int, results: dict) -> list[dict]:
    R = np.asarray(results["R"], dtype=float)
    assert R.shape == (num_tasks, num_tasks) and np.isfinite(R).all()
    assert set(results["metrics"]) >= {
        "average_performance",
        "forgetting",
        "backward_transfer",
        "forward_transfer",
    }
    on_disk = json.loads((run_dir / "results.json").read_text())
    assert on_disk["R"] == results["R"] and on_disk["seed"] == 0
    assert on_disk["versions"]["mujoco"] == mujoco.__version__  # what the physics ran on
    assert on_disk["versions"]["torch"] == torch.__version__
    assert on_disk["compiled"] is False  # how it ran: these tests pass compile.compile=false
    for png in ("performance_matrix.png", "learning_curves.png"):
        assert (run_dir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (wandb_run,) = find_offline_runs(run_dir / "wandb")
    history = read_offline_history(wandb_run)
    check_offline_run_holds_what_sync_uploads(wandb_run, run_dir, history, results)
    return history


def check_offline_run_holds_what_sync_uploads(
    wandb_run: Path, run_dir: Path, history: list[dict], results: dict
) -> None:
    """What ``wandb sync <run_dir>/wandb/offline-run-*`` would show: eval scalars per task in
    the history, the plots as image media (the run directory's PNG files, byte for byte) and a
    summary holding each key's last logged value, the final metrics among them."""
    logged = {key for row in history for key in row}
    assert {f"eval/{task}" for task in results["tasks"]} <= logged, sorted(logged)
    plots = {"plots/performance_matrix": "performance_matrix.png"}
    plots["plots/learning_curves"] = "learning_curves.png"
    if (run_dir / "expert_usage.png").exists():
        plots["plots/expert_usage"] = "expert_usage.png"
    for key, png in plots.items():
        (image,) = [row[key] for row in history if key in row]
        assert image["_type"] == "image-file" and image["format"] == "png", image
        assert offline_media_file(wandb_run, image).read_bytes() == (run_dir / png).read_bytes()
    summary = read_offline_summary(wandb_run)
    last = {}
    for row in history:
        last.update(row)
    for key, value in last.items():
        if not key.startswith("_"):  # NaN is logged as NaN (never dropped): equal as NaN
            same = summary[key] == value or (
                isinstance(value, float) and math.isnan(value) and math.isnan(summary[key])
            )
            assert same, (key, summary.get(key), value)
    for name, value in results["metrics"].items():
        if value is not None:
            assert summary[f"final/{name}"] == pytest.approx(value), name


@pytest.mark.parametrize(
    "algo, extra",
    [
        ("sac", []),
        ("sac_mer", []),
        ("soc", []),
        ("soc_moe", []),
        ("soc_moe_mer", []),
        ("soc_moe_mer", ["modular=true", "model.sharing=components"]),
    ],
    ids=["sac", "sac_mer", "soc", "soc_moe", "soc_moe_mer", "soc_moe_mer-modular"],
)
def test_each_algo_runs_end_to_end_and_logs_to_wandb(recipe, tmp_path, algo, extra):
    run_dir = tmp_path / "run"
    cfg = _compose([f"algo={algo}", f"run_dir={run_dir}", *TINY, *extra])
    results = recipe.train(cfg, run_dir)
    assert results["frames"] == 200 and results["algo"] == algo
    history = _check_run_dir(run_dir, 2, results)
    logged = {key for row in history for key in row}
    assert {"eval/cartpole-balance", "eval/cartpole-swingup", "train/reward"} <= logged
    loss_keys = (
        {"train/loss_actor", "train/loss_qvalue"}
        if algo.startswith("sac")
        else {
            "train/loss_actor",
            "train/loss_intra_qvalue",
            "train/loss_inter_qvalue",
            "train/loss_termination",
            "train/epsilon",
            "train/options/termination_rate",
        }
    )
    assert loss_keys <= logged, loss_keys - logged
    if algo.endswith("_mer"):
        assert "train/grad_cosine" in logged
    final = [row for row in history if "final/average_performance" in row]
    assert final and final[-1]["final/average_performance"] == pytest.approx(
        results["metrics"]["average_performance"]
    )
    if "moe" in algo:
        assert (run_dir / "expert_usage.png").exists()
        assert any(key.startswith("experts/") for key in logged)


def _run(args: list[str], **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    return subprocess.run(
        [sys.executable, str(SCRIPT), *EAGER, *args],
        capture_output=True,
        text=True,
        env=env,
        **kwargs,
    )


BAD_CONFIGS = [
    ("algo=ppo", "unknown algo 'ppo'"),
    ("env.tasks=[cartpole-nope]", "env.tasks"),
    ("env.frames_per_task=0", "env.frames_per_task must be a positive integer"),
    ("model.k=99", "model.k must be in [1, model.num_experts=16]"),
    ("mer.within_batch_meta_lr=0", "mer.within_batch_meta_lr must be in (0, 1]"),
    ("exploration.eps_init=2", "eps_init"),
]


@pytest.mark.parametrize("override, message", BAD_CONFIGS)
def test_bad_config_raises_config_error_naming_the_key(recipe, override, message):
    from continual_soc_schema import ConfigError, validate_config

    with pytest.raises(ConfigError) as info:
        validate_config(_compose([override]))
    assert message in str(info.value) and "\n" not in str(info.value)


def test_sigkill_then_resume_completes_with_the_checkpointed_buffer(recipe, tmp_path):
    run_dir = tmp_path / "run"
    args = [
        "algo=soc_moe_mer",
        f"run_dir={run_dir}",
        *TINY,
        "env.frames_per_task=300",
        "checkpoint.interval_frames=50",
        "logger.backend=csv",
    ]
    child = subprocess.Popen(
        [sys.executable, str(SCRIPT), *EAGER, *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "WANDB_MODE": "offline"},
    )
    ckpt = run_dir / "checkpoint.pt"
    deadline = time.time() + 180
    while not ckpt.exists() and time.time() < deadline and child.poll() is None:
        time.sleep(0.05)
    assert ckpt.exists(), "no checkpoint was written"
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    saved = load_checkpoint(ckpt)  # loads with weights_only=True
    killed_at = saved["progress"]["frames"]
    assert 0 < killed_at < 600 and not (run_dir / "results.json").exists()
    # the buffer the checkpoint holds, rebuilt independently of the recipe's resume path
    from continual_soc_utils import buffer_fingerprint, make_replay_buffer

    buffer = make_replay_buffer(_compose(args))
    buffer.load_state_dict(saved["buffer"])
    expected = buffer_fingerprint(buffer)

    out = _run([*args, "resume=true"], timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    results = json.loads((run_dir / "results.json").read_text())
    assert results["frames"] == 600
    assert results["resumed_from_frames"] == killed_at
    assert results["buffer_fingerprint_at_resume"] == expected
    assert np.isfinite(np.asarray(results["R"], dtype=float)).all()
    assert len(buffer) == killed_at  # the reservoir held every frame seen before the kill


@pytest.mark.parametrize("backend", ["local", "distributed"])
def test_two_local_collector_workers(recipe, tmp_path, backend):
    # local: MultiSyncCollector over 2 processes; distributed: TorchRL's DistributedCollector,
    # 2 processes on this machine talking torch.distributed (gloo) over loopback.
    run_dir = tmp_path / "run"
    overrides = ["algo=soc_moe", f"run_dir={run_dir}", *TINY, "collector.num_workers=2"]
    cfg = _compose([*overrides, f"collector.backend={backend}", "logger.backend=none"])
    results = recipe.train(cfg, run_dir)
    assert results["frames"] == 200
    assert np.isfinite(np.asarray(results["R"], dtype=float)).all()


def test_eval_videos_are_rendered_offscreen_and_logged(recipe, tmp_path):
    run_dir = tmp_path / "run"
    cfg = _compose(
        [
            "algo=sac",
            f"run_dir={run_dir}",
            *TINY,
            "env.tasks=[cartpole-balance]",
            "eval.video=true",
            "logger.backend=csv",
        ]
    )
    recipe.train(cfg, run_dir)
    (video_file,) = (run_dir / "csv").rglob("videos/video/cartpole-balance_*.pt")
    video = torch.load(video_file, weights_only=True)
    assert video.dtype == torch.uint8 and video.shape[0] == 1 and video.shape[2] == 3
    assert video.shape[1] > 1 and video.float().std() > 0  # real frames, not a blank image
