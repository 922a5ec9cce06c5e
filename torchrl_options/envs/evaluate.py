"""Deterministic evaluation of a policy on each mode of a hidden-mode env.

Produces one row of the continual performance matrix R[i, ·] (DESIGN.md §5): the mean
return of each mode, measured with the clean policy: exploration off
(``set_exploration_type(ExplorationType.DETERMINISTIC)``: greedy option, mean action) and the
policy in eval mode (no noisy top-k gate noise), its modules' ``training`` flags restored
afterwards. Episodes run through ``env.rollout`` so that env transforms such as a
``TensorDictPrimer`` carrying the option keep working.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_options.envs.access import env_fixed_mode, env_mode_names

logger = logging.getLogger(__name__)

__all__ = ["evaluate_modes", "episode_returns", "eval_mode"]


def episode_returns(rollout: TensorDictBase, reward_key: Any = ("next", "reward")) -> torch.Tensor:
    """Return of the first episode of every batch element of a rollout ``[*B, T]``.

    Rewards are summed up to and including the first ``("next", "done")``; an episode
    still running at the last step counts as truncated there. Returns shape ``[prod(B)]``.
    """
    reward = rollout.get(reward_key)
    done = rollout.get(("next", "done"))
    if reward.shape[-1:] == (1,) and reward.ndim == rollout.ndim + 1:
        reward = reward.squeeze(-1)
    if done.shape[-1:] == (1,) and done.ndim == rollout.ndim + 1:
        done = done.squeeze(-1)
    done = done.to(torch.int64)
    # alive[t] = no done strictly before t: keeps the step on which the episode ends.
    alive = (done.cumsum(-1) - done) == 0
    returns = (reward * alive).sum(-1)
    return returns.reshape(-1).to(torch.float64)


@contextmanager
def eval_mode(policy: Any) -> Iterator[None]:
    """``policy.eval()`` for the block, then every submodule's own ``training`` flag back.

    Each module's flag is saved, not only the root's: a policy may mix train- and eval-mode
    submodules (e.g. a frozen part kept in eval mode), which ``policy.train(flag)`` would
    overwrite. Restored on exceptions too. A policy that is not an ``nn.Module`` (or
    ``None``) is left alone.

    Examples:
        >>> import torch
        >>> net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Dropout())
        >>> _ = net[1].eval()
        >>> with eval_mode(net):
        ...     print(net.training, net[1].training)
        False False
        >>> net.training, net[1].training
        (True, False)
    """
    if not isinstance(policy, torch.nn.Module):
        yield
        return
    flags = [(module, module.training) for module in policy.modules()]
    policy.eval()
    try:
        yield
    finally:
        for module, training in flags:
            module.training = training


def evaluate_modes(
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    env: EnvBase | Callable[[], EnvBase],
    modes: Sequence[int | str] | None = None,
    num_episodes: int = 5,
    max_steps: int = 1000,
) -> dict[str, float]:
    """Mean deterministic return of ``policy`` on each mode, with the policy in eval mode.

    Episodes run with the clean policy of DESIGN.md §5: under
    ``ExplorationType.DETERMINISTIC`` (greedy option, mean action) and, if it is an
    ``nn.Module``, in eval mode (``policy.eval()``: no noisy top-k gate noise). Every
    submodule's ``training`` flag is restored afterwards, each to its own previous value
    (also when an exception is raised), so a policy in train mode stays in train mode.

    For each mode the env is fixed to it (``fix_mode``, dispatched to every worker of a
    batched env), ``ceil(num_episodes / batch)`` rollouts of ``max_steps`` steps run with
    ``env.rollout(max_steps, policy, break_when_any_done=...)`` and the first episode of
    each batch element is kept, ``num_episodes`` in all. The env's previous fixed mode is
    restored afterwards; frames run under a fixed mode do not advance a schedule.

    Args:
        policy: a TensorDictModule reading ``observation`` (``None``: random actions). An
            ``nn.Module`` policy is put in eval mode for the evaluation only.
        env: a hidden-mode env (possibly transformed/batched), or a zero-argument factory
            of one (built here and closed at the end).
        modes: names or indices to evaluate; ``None``: all modes of the env.
        num_episodes (int): episodes per mode. Defaults to 5.
        max_steps (int): steps per episode at most. Defaults to 1000.

    Returns:
        ``{mode_name: mean return}`` in the order of ``modes``.

    Examples:
        >>> from torchrl_options.envs import make_hidden_mode_env
        >>> env = make_hidden_mode_env(["cartpole-balance", "cartpole-swingup"], seed=0)
        >>> out = evaluate_modes(None, env, num_episodes=2, max_steps=5)
        >>> sorted(out)
        ['cartpole-balance', 'cartpole-swingup']
    """
    if not isinstance(num_episodes, int) or num_episodes < 1:
        raise ValueError(f"num_episodes must be a positive int, got {num_episodes!r}.")
    if not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}.")
    owned = not isinstance(env, EnvBase)
    if owned:
        env = env()
    try:
        names = env_mode_names(env)
        if modes is None:
            modes = list(range(len(names)))
        indices = []
        for mode in modes:
            if isinstance(mode, str):
                if mode not in names:
                    raise ValueError(f"Unknown mode {mode!r}. Accepted: {names}.")
                mode = names.index(mode)
            indices.append(int(mode))
        previous_fixed = env_fixed_mode(env)
        batch = max(1, math.prod(env.batch_size))
        results: dict[str, float] = {}
        try:
            with (
                eval_mode(policy),
                set_exploration_type(ExplorationType.DETERMINISTIC),
                torch.no_grad(),
            ):
                for index in indices:
                    env.fix_mode(index)
                    returns = []
                    for _ in range(math.ceil(num_episodes / batch)):
                        rollout = env.rollout(
                            max_steps,
                            policy,
                            break_when_any_done=batch == 1,
                            auto_cast_to_device=True,
                        )
                        returns.append(episode_returns(rollout))
                    returns = torch.cat(returns)[:num_episodes]
                    results[names[index]] = float(returns.mean())
                    logger.info("mode %s: mean return %.3f", names[index], results[names[index]])
        finally:
            env.fix_mode(previous_fixed)
        return results
    finally:
        if owned:
            env.close()
