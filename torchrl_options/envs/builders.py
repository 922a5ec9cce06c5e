"""Builders of ready-to-train TorchRL envs over dm_control (hidden-mode or single task).

The output follows DESIGN.md §3: ``observation`` (float32, the dm_control dict concatenated
by ``CatTensors`` + ``DoubleToFloat``), ``mode`` (int64, hidden, outside ``observation``),
``is_init`` (``InitTracker``) and ``step_count`` (``StepCounter``, truncation at
``max_episode_steps``).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Mapping, Sequence
from typing import Any

from torchrl.envs import (
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    EnvBase,
    InitTracker,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)

from torchrl_options.envs.hidden_mode import (
    MODE_ONE_HOT_KEY,
    HiddenModeDMControlEnv,
    check_time_limit,
)
from torchrl_options.envs.modes import Mode, available_tasks
from torchrl_options.envs.schedule import ContinualSchedule
from torchrl_options.modules._specs import check_positive_int

logger = logging.getLogger(__name__)

__all__ = ["make_hidden_mode_env", "make_dm_control_env"]


def _batch(create_env: Any, num_workers: int, serial: bool) -> EnvBase:
    if not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive int, got {num_workers!r}.")
    if num_workers == 1:
        return create_env()
    batched = SerialEnv if serial else ParallelEnv
    return batched(num_workers, create_env)


def _standard_transforms(
    base_env: EnvBase,
    excluded_keys: Sequence[str],
    extra_keys: Sequence[str],
    observation_key: str,
    max_episode_steps: int | None,
) -> TransformedEnv:
    # dm_control keys sorted (TorchRL's CatTensors default order), the oracle one-hot last.
    obs_keys = sorted(
        key
        for key in base_env.observation_spec.keys()
        if key not in excluded_keys and key not in extra_keys
    )
    transforms = [
        CatTensors(
            in_keys=[*obs_keys, *extra_keys], out_key=observation_key, del_keys=True, sort=False
        ),
        DoubleToFloat(),
        InitTracker(),
        StepCounter(max_steps=max_episode_steps),
    ]
    return TransformedEnv(base_env, Compose(*transforms))


def make_hidden_mode_env(
    modes: Sequence[str | Mapping[str, Any] | Mode],
    *,
    transition_matrix: Any = None,
    prior: Any = None,
    switch_at_reset: bool = True,
    step_switch_prob: float = 0.0,
    schedule: ContinualSchedule | Sequence[tuple[str | int, int]] | None = None,
    observable_mode: bool = False,
    max_episode_steps: int | None = None,
    frame_skip: int = 1,
    time_limit: float | None = None,
    num_workers: int = 1,
    serial: bool = False,
    seed: int | None = None,
    mode_key: str | None = "mode",
    observation_key: str = "observation",
    device: Any = None,
) -> TransformedEnv:
    """Builds a hidden-mode dm_control env with the package's standard transforms.

    Args:
        modes: mode descriptions (``"cartpole-balance"``, ``"walker-walk_backward"``, dicts
            for physics modes, see :func:`~torchrl_options.envs.parse_mode`).

    Keyword Args:
        transition_matrix, prior, switch_at_reset, step_switch_prob, observable_mode,
            mode_key, time_limit: see :class:`~torchrl_options.envs.HiddenModeDMControlEnv`.
        schedule (ContinualSchedule or list of (mode, frames), optional): continual stages,
            in frames *of the returned env* (all workers together): with ``num_workers=n``
            each worker gets ``frames / n`` per stage (must divide exactly).
        max_episode_steps (int, optional): truncation by ``StepCounter`` (agent steps).
        frame_skip (int): action repeat inside the env, >= 1. Defaults to 1.
        num_workers (int): > 1 gives a ``ParallelEnv`` (``SerialEnv`` with ``serial=True``)
            of independent, distinctly seeded workers. Defaults to 1.
        seed (int, optional): ``env.set_seed(seed)`` (workers get seed, seed', ...).
        observation_key (str): key of the concatenated observation. Defaults to ``"observation"``.
        device: env device.

    Returns:
        a :class:`~torchrl.envs.TransformedEnv`; ``env.fix_mode(m)`` (dispatched to every
        worker) fixes a mode for evaluation; :func:`~torchrl_options.envs.mode_state_dict` /
        :func:`~torchrl_options.envs.load_mode_state_dict` checkpoint the switching state
        (``TransformedEnv.state_dict()`` holds only the transforms').

    Examples:
        >>> env = make_hidden_mode_env(
        ...     ["cartpole-balance", "cartpole-swingup"],
        ...     schedule=[("cartpole-balance", 20), ("cartpole-swingup", 20)],
        ...     max_episode_steps=10, seed=0)
        >>> td = env.rollout(25, break_when_any_done=False)
        >>> td["observation"].dtype, td["mode"][0].item(), td["next", "mode"][-1].item()
        (torch.float32, 0, 1)
    """
    # checked here, not only in each worker: a ParallelEnv would fail at its first step
    check_positive_int("frame_skip", frame_skip)
    check_time_limit(time_limit)
    if schedule is not None and not isinstance(schedule, ContinualSchedule):
        schedule = ContinualSchedule(schedule)
    if schedule is not None and num_workers > 1:
        schedule = schedule.split(num_workers)
    create_env = functools.partial(
        HiddenModeDMControlEnv,
        list(modes),
        transition_matrix=transition_matrix,
        prior=prior,
        switch_at_reset=switch_at_reset,
        step_switch_prob=step_switch_prob,
        schedule=schedule,
        observable_mode=observable_mode,
        mode_key=mode_key,
        time_limit=time_limit,
        frame_skip=frame_skip,
        device=device,
    )
    base_env = _batch(create_env, num_workers, serial)
    extra = [MODE_ONE_HOT_KEY] if observable_mode else []
    hidden = [] if mode_key is None else [mode_key]
    env = _standard_transforms(base_env, hidden, extra, observation_key, max_episode_steps)
    if seed is not None:
        env.set_seed(seed)
    return env


def make_dm_control_env(
    domain: str,
    task: str,
    *,
    max_episode_steps: int | None = None,
    frame_skip: int = 1,
    num_workers: int = 1,
    serial: bool = False,
    seed: int | None = None,
    observation_key: str = "observation",
    device: Any = None,
) -> TransformedEnv:
    """Builds a plain single-task TorchRL ``DMControlEnv`` with the same transforms.

    The reference (single task, from scratch) runs of forward transfer use it, as does
    the overhead benchmark. Unknown names raise with the accepted ones.

    Examples:
        >>> env = make_dm_control_env("cartpole", "balance", max_episode_steps=5)
        >>> env.rollout(10)["observation"].shape
        torch.Size([5, 5])
    """
    check_positive_int("frame_skip", frame_skip)
    tasks = available_tasks()
    if domain not in tasks:
        raise ValueError(f"Unknown dm_control domain {domain!r}. Accepted: {sorted(tasks)}.")
    if task not in tasks[domain]:
        raise ValueError(f"Unknown task {task!r} for {domain!r}. Accepted: {tasks[domain]}.")
    create_env = functools.partial(DMControlEnv, domain, task, frame_skip=frame_skip, device=device)
    env = _standard_transforms(
        _batch(create_env, num_workers, serial), [], [], observation_key, max_episode_steps
    )
    if seed is not None:
        env.set_seed(seed)
    return env
