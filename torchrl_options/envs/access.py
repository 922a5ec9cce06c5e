"""Reach the hidden-mode transform(s) of an env under ``TransformedEnv`` and ``SerialEnv``/``ParallelEnv``.

A :class:`~torchrl_options.envs.HiddenModeTransform` lives next to the ``DMControlEnv`` it
drives: in the env's own transforms, or in each worker of a batched env. These helpers find it
(:func:`find_mode_transform`), read the mode names and the fixed mode, and save / restore the
switching state of every worker (current mode, generator, schedule frames) for a checkpoint
(:func:`mode_state_dict` / :func:`load_mode_state_dict`; batched envs give
``{"worker0": ..., ...}``).

Examples:
    >>> from torchrl_options.envs import make_hidden_mode_env
    >>> env = make_hidden_mode_env(["cartpole-balance", "cartpole-swingup"], seed=0)
    >>> _ = env.rollout(3)
    >>> state = mode_state_dict(env)  # e.g. torch.save({"env": state, ...}, path)
    >>> load_mode_state_dict(env, state)
    >>> env_mode_names(env)
    ['cartpole-balance', 'cartpole-swingup']
"""

from __future__ import annotations

from typing import Any

from torchrl.envs import Compose, EnvBase, ParallelEnv, SerialEnv, Transform, TransformedEnv

from torchrl_options.envs.hidden_mode_transform import HiddenModeTransform

__all__ = [
    "unwrap_env",
    "find_mode_transform",
    "env_mode_names",
    "env_fixed_mode",
    "mode_state_dict",
    "load_mode_state_dict",
]


def unwrap_env(env: EnvBase) -> EnvBase:
    """The env under every ``TransformedEnv`` layer (a ``DMControlEnv`` or a batched env).

    The dm_control environment a hidden-mode ``DMControlEnv`` steps is ``unwrap_env(env)._env``
    (its ``physics`` is the active mode's, e.g. for rendering).
    """
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def _search(transform: Transform) -> HiddenModeTransform | None:
    if isinstance(transform, HiddenModeTransform):
        return transform
    if isinstance(transform, Compose):
        for child in transform.transforms:
            found = _search(child)
            if found is not None:
                return found
    return None


def find_mode_transform(env: EnvBase) -> HiddenModeTransform:
    """The :class:`HiddenModeTransform` of a non-batched env (in any ``TransformedEnv`` layer).

    Raises:
        TypeError: if the env has none (for a batched env, ask one of its workers).
    """
    layer = env
    while isinstance(layer, TransformedEnv):
        found = _search(layer.transform)
        if found is not None:
            return found
        layer = layer.base_env
    raise TypeError(f"{type(layer).__name__} has no HiddenModeTransform (not a hidden-mode env).")


def _started(base: EnvBase) -> EnvBase:
    if isinstance(base, (SerialEnv, ParallelEnv)) and base.is_closed:
        base.start()
    return base


def _call_mode_transforms(env: EnvBase, method: str) -> tuple[bool, list[Any]]:
    """``method()`` of the env's hidden-mode transform(s): ``(batched, one result per worker)``.

    ``SerialEnv`` workers are reached in this process, ``ParallelEnv`` workers through the
    env's dispatch of the transform's mode API (see :class:`~torchrl_options.envs.TaskSwitch`).
    """
    base = _started(unwrap_env(env))
    if isinstance(base, SerialEnv):
        return True, [getattr(find_mode_transform(worker), method)() for worker in base._envs]
    if isinstance(base, ParallelEnv):
        return True, list(getattr(base, method)())
    return False, [getattr(find_mode_transform(env), method)()]


def env_mode_names(env: EnvBase) -> list[str]:
    """Mode names of a (possibly transformed / batched) hidden-mode env."""
    return _call_mode_transforms(env, "get_mode_names")[1][0]


def env_fixed_mode(env: EnvBase) -> int | None:
    """Fixed mode of the env (of its first worker when batched)."""
    return _call_mode_transforms(env, "get_fixed_mode")[1][0]


def mode_state_dict(env: EnvBase) -> dict[str, Any]:
    """Switching state of the env's hidden-mode transform, ``{"worker<i>": ...}`` when batched."""
    batched, states = _call_mode_transforms(env, "get_mode_state")
    if not batched:
        return states[0]
    return {f"worker{i}": state for i, state in enumerate(states)}


def load_mode_state_dict(env: EnvBase, state: dict[str, Any]) -> None:
    """Restores :func:`mode_state_dict` (same modes, schedule and number of workers)."""
    base = _started(unwrap_env(env))
    if not isinstance(base, (SerialEnv, ParallelEnv)):
        find_mode_transform(env).set_mode_state(state)
        return
    if len(state) != base.num_workers:
        raise ValueError(f"state has {len(state)} workers, the env has {base.num_workers}.")
    if isinstance(base, SerialEnv):
        for index, worker in enumerate(base._envs):
            find_mode_transform(worker).set_mode_state(state[f"worker{index}"])
        return
    # TorchRL 0.14.1's ParallelEnv.load_state_dict leaves the worker's shared-memory "done"
    # flag set, so the next reset returns before the worker wrote its output (stale data).
    # The generic method-call path of the worker pipe is a plain request/reply: use it, one
    # worker at a time, with that worker's own state (set_mode_state reaches the transform
    # through the worker env's attribute forwarding, see TaskSwitch).
    for index, channel in enumerate(base.parent_channels):
        channel.send(("set_mode_state", ((state[f"worker{index}"],), {})))
        channel.recv()
