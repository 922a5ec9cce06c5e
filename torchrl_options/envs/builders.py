"""Builders of ready-to-train TorchRL envs over dm_control: hidden-mode, single task, option state.

The output follows DESIGN.md §3: ``observation`` (float32, the dm_control dict concatenated
by ``CatTensors`` + ``DoubleToFloat``), ``mode`` (int64, hidden, outside ``observation``),
``is_init`` (``InitTracker``) and ``step_count`` (``StepCounter``, truncation at
``max_episode_steps``). Every builder here makes this one chain of transforms (the option
env adds the option primer and drops the step counter when it has no step limit).

The option as a recurrent state (:func:`make_option_primer`, :func:`make_option_env`), checked
against torchrl 0.14.1's ``Collector.rollout``:

1. ``TensorDictPrimer`` declares ``option`` (``[*B]`` int64) in the state and observation
   specs and sets it to 0 on reset; ``InitTracker`` marks the first step with ``is_init``.
2. The policy reads the root ``option`` as ``w_{t-1}`` and *replaces* it (``td.set``, no
   in-place write) with ``w_t`` before ``env.step``; the collector's carrier is the same
   tensordict the policy wrote into, so the stored transition holds ``option = w_t``, the
   option that produced ``action``.
3. ``env.step`` runs ``TensorDictPrimer._step``, which copies the root ``option`` (``w_t``) to
   ``("next", "option")`` because the base env does not write it; ``step_mdp`` moves it to
   the root of the next carrier, where the policy reads it as the previous option.

So one key suffices: ``option`` at the root is ``w_t`` and ``("next", "option")`` is ``w_t``
too (what the next step starts from). No ``prev_option`` key is stored; whether the option
was re-selected at t is ``option_terminated | is_init`` (written by the ``OptionSelector`` of
:mod:`torchrl_options.modules`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from tensordict.utils import NestedKey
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
    Transform,
    TransformedEnv,
)

from torchrl_options._specs import check_positive_int, make_option_primer
from torchrl_options.envs.hidden_mode_transform import MODE_ONE_HOT_KEY, HiddenModeTransform
from torchrl_options.envs.modes import Mode, available_tasks, parse_modes
from torchrl_options.envs.schedule import ContinualSchedule
from torchrl_options.envs.transition_context import TransitionContext

__all__ = [
    "make_hidden_mode_env",
    "make_dm_control_env",
    "make_option_env",
    "make_option_env_transforms",
    "make_option_primer",
    "check_time_limit",
]


def check_time_limit(time_limit: Any) -> float | None:
    """Returns ``time_limit`` (``None`` or a float > 0, ``inf`` allowed), else raises naming it:
    dm_control ends an episode once its time reaches the limit, so a limit <= 0 would end
    every episode after one step."""
    if time_limit is None:
        return None
    if isinstance(time_limit, bool) or not isinstance(time_limit, int | float | np.number):
        valid = False
    else:
        valid = float(time_limit) > 0  # NaN fails too
    if not valid:
        raise ValueError(
            "time_limit must be None or a float > 0 (seconds of simulated time; inf for no "
            f"limit), got {time_limit!r}."
        )
    return float(time_limit)


def _batch(create_env: Any, num_workers: int, serial: bool) -> EnvBase:
    if not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive int, got {num_workers!r}.")
    if num_workers == 1:
        return create_env()
    batched = SerialEnv if serial else ParallelEnv
    return batched(num_workers, create_env)


def _standard_transforms(
    obs_keys: Sequence[str],
    observation_key: str,
    max_episode_steps: int | None,
    transition_context: bool = False,
) -> list[Transform]:
    # obs_keys: dm_control keys sorted (TorchRL's CatTensors default order), the oracle one-hot last.
    transforms = [
        CatTensors(in_keys=list(obs_keys), out_key=observation_key, del_keys=True, sort=False),
        DoubleToFloat(),
        InitTracker(),
        StepCounter(max_steps=max_episode_steps),
    ]
    if transition_context:
        transforms.append(TransitionContext(observation_key))
    return transforms


def _observation_keys(
    env: EnvBase, *, observable_mode: bool = False, mode_key: str | None = None
) -> list[str]:
    """The dm_control observation keys of ``env`` to concatenate: sorted (TorchRL's
    ``CatTensors`` default order), without the hidden-mode entries, the oracle one-hot last."""
    hidden = {mode_key, MODE_ONE_HOT_KEY}
    keys = [key for key in sorted(env.observation_spec.keys()) if key not in hidden]
    return keys + ([MODE_ONE_HOT_KEY] if observable_mode else [])


def _hidden_mode_worker(
    modes: Sequence[Mode],
    transform_kwargs: dict[str, Any],
    frame_skip: int,
    time_limit: float | None,
    device: Any,
    standard: dict[str, Any] | None = None,
) -> TransformedEnv:
    """``TransformedEnv(DMControlEnv(<first mode's task>), HiddenModeTransform(modes))``, the
    standard transforms appended when ``standard`` is given (single-env builds: one layer)."""
    task_kwargs = {} if time_limit is None else {"time_limit": time_limit}
    base = DMControlEnv(
        modes[0].domain, modes[0].task, frame_skip=frame_skip, device=device, **task_kwargs
    )
    transforms: list[Transform] = [HiddenModeTransform(modes, **transform_kwargs)]
    if standard is not None:
        obs_keys = _observation_keys(base, observable_mode=transform_kwargs["observable_mode"])
        transforms += _standard_transforms(obs_keys, **standard)
    return TransformedEnv(base, Compose(*transforms))


def make_hidden_mode_env(
    modes: Sequence[str | Mapping[str, Any] | Mode],
    *,
    transition_matrix: Any = None,
    prior: Any = None,
    switch_at_reset: bool = True,
    step_switch_prob: float = 0.0,
    schedule: ContinualSchedule | Sequence[tuple[str | int, int]] | None = None,
    observable_mode: bool = False,
    transition_context: bool = False,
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
    """Builds a hidden-mode dm_control env: ``DMControlEnv`` + :class:`HiddenModeTransform` +
    the package's standard transforms.

    One env is ``TransformedEnv(DMControlEnv(<first mode's task>), Compose(HiddenModeTransform,
    CatTensors, DoubleToFloat, InitTracker, StepCounter))``; with ``num_workers > 1`` each worker
    of the ``ParallelEnv`` / ``SerialEnv`` is ``TransformedEnv(DMControlEnv, HiddenModeTransform)``
    and the standard transforms wrap the batched env.

    Args:
        modes: mode descriptions (``"cartpole-balance"``, ``"walker-walk_backward"``, dicts
            for physics modes, see :func:`~torchrl_options.envs.parse_mode`), of one domain.

    Keyword Args:
        transition_matrix, prior, switch_at_reset, step_switch_prob, observable_mode,
            mode_key: see :class:`~torchrl_options.envs.HiddenModeTransform`.
        transition_context (bool): append the previous observation, action and reward to
            the observation (:class:`~torchrl_options.envs.TransitionContext`), from which
            a feed-forward policy can infer the hidden mode. Defaults to ``False``.
        schedule (ContinualSchedule or list of (mode, frames), optional): continual stages,
            in frames *of the returned env* (all workers together): with ``num_workers=n``
            each worker gets ``frames / n`` per stage (must divide exactly).
        max_episode_steps (int, optional): truncation by ``StepCounter`` (agent steps).
        frame_skip (int): action repeat inside the env, >= 1. Defaults to 1.
        time_limit (float, optional): dm_control episode time limit in seconds, > 0 (``inf``:
            none), for every task. Defaults to each task's own limit.
        num_workers (int): > 1 gives a ``ParallelEnv`` (``SerialEnv`` with ``serial=True``)
            of independent, distinctly seeded workers. Defaults to 1.
        seed (int, optional): ``env.set_seed(seed)`` (workers get seed, seed', ...).
        observation_key (str): key of the concatenated observation. Defaults to ``"observation"``.
        device: env device.

    Returns:
        a :class:`~torchrl.envs.TransformedEnv`; ``env.fix_mode(m)`` (dispatched to every
        worker) fixes a mode for evaluation; :func:`~torchrl_options.envs.mode_state_dict` /
        :func:`~torchrl_options.envs.load_mode_state_dict` checkpoint the switching state of
        every worker.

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
    time_limit = check_time_limit(time_limit)  # a float for dm_control, as before
    modes = parse_modes(modes)
    if schedule is not None and not isinstance(schedule, ContinualSchedule):
        schedule = ContinualSchedule(schedule)
    if schedule is not None and num_workers > 1:
        schedule = schedule.split(num_workers)
    transform_kwargs = {
        "transition_matrix": transition_matrix,
        "prior": prior,
        "switch_at_reset": switch_at_reset,
        "step_switch_prob": step_switch_prob,
        "schedule": schedule,
        "observable_mode": observable_mode,
        "mode_key": mode_key,
    }
    if num_workers > 1:  # argument errors here, not in a worker (one env builds it below)
        HiddenModeTransform(modes, **transform_kwargs)
    create_env = functools.partial(
        _hidden_mode_worker, modes, transform_kwargs, frame_skip, time_limit, device
    )
    standard = {
        "observation_key": observation_key,
        "max_episode_steps": max_episode_steps,
        "transition_context": transition_context,
    }
    if num_workers == 1:
        env = create_env(standard=standard)
    else:
        base_env = _batch(create_env, num_workers, serial)
        obs_keys = _observation_keys(base_env, observable_mode=observable_mode, mode_key=mode_key)
        env = TransformedEnv(base_env, Compose(*_standard_transforms(obs_keys, **standard)))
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
    base_env = _batch(create_env, num_workers, serial)
    transforms = _standard_transforms(
        _observation_keys(base_env), observation_key, max_episode_steps
    )
    env = TransformedEnv(base_env, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def make_option_env_transforms(
    observation_keys: Sequence[NestedKey],
    num_options: int,
    *,
    max_steps: int | None = None,
    observation_key: NestedKey = "observation",
    option_key: NestedKey = "option",
) -> Compose:
    """``CatTensors -> DoubleToFloat -> InitTracker -> [StepCounter] -> option primer``.

    The chain of :func:`make_dm_control_env`, the step counter only with ``max_steps``, and the
    option carried across steps (:func:`make_option_primer`).

    Args:
        observation_keys: the dm_control observation entries to concatenate (e.g.
            ``["position", "velocity"]``).
        num_options: number of options ``n >= 1``.

    Keyword Args:
        max_steps: when given, a ``StepCounter(max_steps)`` truncates episodes (short episodes
            for tests and debugging).
        observation_key: the concatenated observation key.
        option_key: the option key carried by the primer.

    Examples:
        >>> from torchrl.envs import DMControlEnv, TransformedEnv
        >>> base = DMControlEnv("cartpole", "balance")
        >>> env = TransformedEnv(base, make_option_env_transforms(["position", "velocity"], 4))
        >>> td = env.reset()
        >>> td["observation"].shape, td["option"].dtype, bool(td["is_init"])
        (torch.Size([5]), torch.int64, True)
    """
    if not observation_keys:
        raise ValueError("observation_keys must name at least one observation entry.")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}.")
    # sorted (CatTensors' default order, as in every builder here), nested keys as tuples
    obs_keys = sorted(observation_keys, key=lambda key: (key,) if isinstance(key, str) else key)
    transforms = _standard_transforms(obs_keys, observation_key, max_steps)
    if max_steps is None:  # no step limit: no step counter (nor ``step_count``) either
        transforms = [t for t in transforms if not isinstance(t, StepCounter)]
    return Compose(*transforms, make_option_primer(num_options, option_key=option_key))


def make_option_env(
    env: EnvBase,
    num_options: int,
    *,
    max_steps: int | None = None,
    observation_key: NestedKey = "observation",
    option_key: NestedKey = "option",
) -> TransformedEnv:
    """Wraps a dm_control env (or a batch of them) with :func:`make_option_env_transforms`.

    Every observation entry of ``env`` is concatenated into ``observation_key``.

    Examples:
        >>> from torchrl.envs import DMControlEnv, SerialEnv
        >>> env = make_option_env(SerialEnv(2, lambda: DMControlEnv("cartpole", "balance")), 4, max_steps=10)
        >>> env.reset()["option"].shape
        torch.Size([2])
    """
    observation_keys = [key for key in env.observation_spec.keys(True, True)]
    return TransformedEnv(
        env,
        make_option_env_transforms(
            observation_keys,
            num_options,
            max_steps=max_steps,
            observation_key=observation_key,
            option_key=option_key,
        ),
    )
