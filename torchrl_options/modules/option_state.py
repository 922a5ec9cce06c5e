"""The option as a recurrent state: a ``TensorDictPrimer`` for ``option`` and the env transforms.

Key layout (DESIGN.md §3), checked against torchrl 0.14.1's ``Collector.rollout``:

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
was re-selected at t is ``option_terminated | is_init`` (written by :class:`OptionSelector`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    EnvBase,
    InitTracker,
    StepCounter,
    TensorDictPrimer,
    TransformedEnv,
)

from torchrl_options.modules.option_networks import check_num_options

__all__ = ["make_option_primer", "make_option_env_transforms", "make_option_env"]


def make_option_primer(num_options: int, *, option_key: NestedKey = "option") -> TensorDictPrimer:
    """A ``TensorDictPrimer`` that carries the current option ``option`` (``[*B]`` int64) across steps.

    Reset value 0; the policy re-selects on ``is_init`` anyway.

    Examples:
        >>> from torchrl.envs import DMControlEnv, TransformedEnv, InitTracker, CatTensors, Compose
        >>> env = TransformedEnv(DMControlEnv("cartpole", "balance"), Compose(InitTracker(), make_option_primer(4)))
        >>> env.reset()["option"]
        tensor(0)
    """
    check_num_options(num_options)
    spec = Composite({option_key: Categorical(num_options, shape=(), dtype=torch.int64)})
    return TensorDictPrimer(spec, default_value=0, expand_specs=True)


def make_option_env_transforms(
    observation_keys: Sequence[NestedKey],
    num_options: int,
    *,
    max_steps: int | None = None,
    observation_key: NestedKey = "observation",
    option_key: NestedKey = "option",
) -> Compose:
    """``CatTensors -> DoubleToFloat -> [StepCounter] -> InitTracker -> option primer``.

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
    transforms = [
        CatTensors(in_keys=list(observation_keys), out_key=observation_key),
        DoubleToFloat(),
    ]
    if max_steps is not None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}.")
        transforms.append(StepCounter(max_steps=max_steps))
    transforms += [InitTracker(), make_option_primer(num_options, option_key=option_key)]
    return Compose(*transforms)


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
