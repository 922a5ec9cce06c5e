"""Logging, checkpoints, plots and results for ``recipes/continual_soc.py``."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import CSVLogger, WandbLogger

from torchrl_options.envs import collector_runtime_state

# moved to the package (users need them without the recipe); re-exported for the recipe
from torchrl_options.evaluation import continual_results as continual_results
from torchrl_options.evaluation import load_reference_curves as load_reference_curves
from torchrl_options.evaluation import plot_expert_usage as plot_expert_usage
from torchrl_options.evaluation import task_segment as task_segment

logger = logging.getLogger(__name__)


def collector_checkpoint(collector: Any) -> dict[str, Any]:
    """``{"collector": runtime state}`` for a single-process collector; ``{}`` for the others
    (multi-process, Ray and distributed collectors keep their envs in their workers)."""
    try:
        return {"collector": collector_runtime_state(collector)}
    except NotImplementedError:
        return {}


def wandb_offline(cfg: DictConfig) -> bool:
    """Offline unless asked for online, or ``auto`` with an API key in the environment."""
    if cfg.logger.mode == "online":
        return False
    if cfg.logger.mode == "offline":
        return True
    return not os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_MODE") in (
        "offline",
        "dryrun",
        "disabled",
    )


class RunLogger:
    """TorchRL's ``WandbLogger`` and ``CSVLogger`` side by side (either may be off).

    Scalars go to both; images go to W&B (the PNG files stay in the run directory).
    """

    def __init__(self, cfg: DictConfig, run_dir: Path, wandb_id: str | None = None) -> None:
        self.loggers = []
        self.wandb: WandbLogger | None = None
        if cfg.logger.backend == "none":
            return
        self.loggers.append(CSVLogger(exp_name=cfg.logger.exp_name, log_dir=str(run_dir / "csv")))
        if cfg.logger.backend == "wandb":
            offline = wandb_offline(cfg)
            if offline:
                os.environ.setdefault("WANDB_MODE", "offline")
            self.wandb = WandbLogger(
                exp_name=cfg.logger.exp_name,
                offline=offline,
                save_dir=str(run_dir),
                project=cfg.logger.project,
                id=wandb_id,
                config=OmegaConf.to_container(cfg, resolve=True),
                log_env_packages=False,
            )
            self.loggers.append(self.wandb)

    @property
    def wandb_id(self) -> str | None:
        return None if self.wandb is None else self.wandb.experiment.id

    def log_scalars(self, values: dict[str, float], step: int) -> None:
        # non-finite values are logged as such (NaN / inf), never dropped
        clean = {k: float(v) for k, v in values.items() if v is not None}
        for lg in self.loggers:
            lg.log_metrics(clean, step=step)  # one W&B row per step, not one per scalar

    def log_image(self, name: str, path: Path, step: int) -> None:
        if self.wandb is not None:
            import wandb

            self.wandb.experiment.log({name: wandb.Image(str(path)), "images/step": step})

    def log_video(self, name: str, video: torch.Tensor, step: int) -> None:
        for lg in self.loggers:
            try:
                lg.log_video(name, video, step=step)
            except Exception as err:  # video encoding needs optional packages (moviepy)
                logger.warning("could not log video %s to %s: %s", name, type(lg).__name__, err)

    def finish(self) -> None:
        if self.wandb is not None:
            self.wandb.experiment.finish()


def buffer_fingerprint(buffer) -> str:
    """SHA-256 of a replay buffer's stored tensors and its length (to compare buffers)."""
    digest = hashlib.sha256()
    digest.update(str(len(buffer)).encode())
    if len(buffer):
        data = buffer[:]
        for key in sorted(data.keys(True, True), key=str):
            digest.update(str(key).encode())
            digest.update(data.get(key).contiguous().cpu().numpy().tobytes())
    return digest.hexdigest()


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return [_jsonable(v) for v in value.tolist()]
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (np.floating, np.integer)):
        return _jsonable(value.item())
    return value


def write_json(path: Path, payload: dict[str, Any]) -> None:
    """Write JSON atomically (a results file is never half-written)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_jsonable(payload), indent=2, allow_nan=False))
    os.replace(tmp, path)


def summary_table(tasks: list[str], R: np.ndarray, metrics: dict[str, Any]) -> str:
    """A plain-text table: returns R[i, j] (row: after training on task i), then the metrics
    (computed on R normalised by the return range)."""
    width = max(12, max(len(t) for t in tasks) + 2)
    lines = ["after \\ eval".ljust(width) + "".join(t.rjust(width) for t in tasks)]
    for i, row in enumerate(R):
        cells = "".join((f"{v:.0f}" if np.isfinite(v) else "-").rjust(width) for v in row)
        lines.append(tasks[i].ljust(width) + cells)
    lines.append("")
    for name, value in metrics.items():
        text = (
            "n/a"
            if value is None or (isinstance(value, float) and not math.isfinite(value))
            else f"{value:.3f}"
        )
        lines.append(f"{name:<28}{text}")
    return "\n".join(lines)


def record_episode_video(
    policy, eval_env, task: str, max_steps: int, size: int = 96
) -> torch.Tensor:
    """One deterministic episode on ``task``, rendered offscreen: ``[1, T, 3, H, W]`` uint8.

    Rendering uses MuJoCo's offscreen context (``MUJOCO_GL=egl`` on a headless machine).
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_options.envs import eval_mode
    from torchrl_options.envs.access import unwrap_env

    base = unwrap_env(eval_env)
    frames: list[torch.Tensor] = []

    def capture(env, td) -> None:
        pixels = base._env.physics.render(height=size, width=size, camera_id=0)
        frames.append(torch.from_numpy(pixels.copy()))

    eval_env.fix_mode(task)
    try:
        # the clean policy, as evaluate_modes: no gate noise, greedy option, mean action
        with (
            eval_mode(policy),
            set_exploration_type(ExplorationType.DETERMINISTIC),
            torch.no_grad(),
        ):
            eval_env.rollout(max_steps, policy, callback=capture, break_when_any_done=True)
    finally:
        eval_env.fix_mode(None)
    return torch.stack(frames).permute(0, 3, 1, 2).unsqueeze(0)
