"""The previous transition appended to the observation: what a memoryless policy needs to infer
a hidden mode.

With the mode hidden, one state can ask for opposite actions (a reversed motor, a reward that
moved), and no function of the state alone serves both modes. One transition tells them apart:
under conflicting dynamics the same action moves the state differently, under conflicting
rewards the same state earns differently. :class:`TransitionContext` gives the policy (and every
critic, the option selector and the termination head, which all read the observation) the last
``(observation, action, reward)`` beside the current observation, as the context inputs of
RL² (Duan et al., 2016, "RL²: Fast Reinforcement Learning via Slow Reinforcement Learning") and
of context-based meta-RL, without a recurrent network: the replay buffer, the losses and the
MER updates stay those of a feed-forward agent. The mode oracle (``observable_mode=True``)
bounds what it can reach.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

__all__ = ["TransitionContext"]


class TransitionContext(Transform):
    """Appends the previous observation, action and reward to the observation.

    After the transform, ``observation`` is ``cat(o_t, o_{t-1}, a_{t-1}, r_{t-1})`` along its
    last dim, with zeros for the previous transition on the first step of an episode (the
    ``is_init`` entry of ``InitTracker`` tells that step apart). It keeps no state of its own:
    the previous raw observation is the leading slice of the carried observation, so whatever
    carries the tensordict between steps (a collector, a checkpoint of its runtime state)
    carries the context too. Partial resets of batched envs are merged by TorchRL (only the
    reset entries take the zero context).

    ``state_dim`` is the width of the observation before the context (``o_t`` alone): an actor built with ``observation_features=state_dim``
    (:func:`~torchrl_options.modules.make_intra_option_actor`) ignores the history that the
    option level and the critics read.

    Place it after the observation is one float vector (``CatTensors`` and ``DoubleToFloat``),
    as :func:`~torchrl_options.envs.make_hidden_mode_env` does with
    ``transition_context=True``.

    Args:
        observation_key (NestedKey): the flat observation, read and overwritten. Defaults to
            ``"observation"``.
        action_key (NestedKey): the action of the step. Defaults to ``"action"``.
        reward_key (NestedKey): the reward of the step. Defaults to ``"reward"``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import (CatTensors, Compose, DMControlEnv, DoubleToFloat,
        ...     TransformedEnv)
        >>> from torchrl_options.envs import TransitionContext
        >>> base = DMControlEnv("cartpole", "balance")
        >>> env = TransformedEnv(base, Compose(
        ...     CatTensors(["position", "velocity"], "observation"), DoubleToFloat(),
        ...     TransitionContext()))
        >>> env.observation_spec["observation"].shape  # 5 + 5 + 1 (action) + 1 (reward)
        torch.Size([12])
        >>> td = env.rollout(3)
        >>> bool((td["observation"][0, 5:] == 0).all())  # no previous transition at reset
        True
        >>> torch.equal(td["next", "observation"][0, 5:10], td["observation"][0, :5])
        True
        >>> torch.equal(td["next", "observation"][0, 10:11], td["action"][0])
        True
        >>> env.transform[-1].state_dim
        5
    """

    def __init__(
        self,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
    ) -> None:
        super().__init__(in_keys=[observation_key], out_keys=[observation_key])
        self.observation_key = observation_key
        self.action_key = action_key
        self.reward_key = reward_key
        self._action_reward_dim_value: int | None = None

    def _context(self, observation: torch.Tensor, previous: list[torch.Tensor]) -> torch.Tensor:
        parts = [observation]
        parts += [p.to(observation.dtype).expand(*observation.shape[:-1], -1) for p in previous]
        return torch.cat(parts, dim=-1)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        raw = next_tensordict.get(self.observation_key)
        # the carried observation starts with the previous step's raw observation
        previous_raw = tensordict.get(self.observation_key)[..., : raw.shape[-1]]
        previous = [
            previous_raw,
            tensordict.get(self.action_key),
            next_tensordict.get(self.reward_key),
        ]
        next_tensordict.set(self.observation_key, self._context(raw, previous))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        raw = tensordict_reset.get(self.observation_key)
        zeros = raw.new_zeros(*raw.shape[:-1], raw.shape[-1] + self._action_reward_dim())
        tensordict_reset.set(self.observation_key, torch.cat([raw, zeros], dim=-1))
        return tensordict_reset

    def _action_reward_dim(self) -> int:
        # read once: building ``self.parent`` costs more than the step itself
        if self._action_reward_dim_value is None:
            parent = self.parent
            action_dim = parent.full_action_spec[self.action_key].shape[-1]
            reward_dim = parent.full_reward_spec[self.reward_key].shape[-1]
            self._action_reward_dim_value = int(action_dim + reward_dim)
        return self._action_reward_dim_value

    @property
    def state_dim(self) -> int:
        """The width of the observation before the context: the parent env's."""
        parent = self.parent
        if parent is None:
            raise RuntimeError(
                "TransitionContext.state_dim needs the transform in a TransformedEnv."
            )
        return int(parent.observation_spec[self.observation_key].shape[-1])

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.observation_key]
        if not isinstance(spec, Unbounded) or len(spec.shape) < 1:
            raise ValueError(
                f"TransitionContext needs {self.observation_key!r} to be one unbounded float "
                f"vector (after CatTensors and DoubleToFloat), got {spec}."
            )
        dim = spec.shape[-1]
        observation_spec[self.observation_key] = Unbounded(
            shape=(*spec.shape[:-1], 2 * dim + self._action_reward_dim()),
            dtype=spec.dtype,
            device=spec.device,
        )
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "TransitionContext needs the previous step: use it inside a TransformedEnv."
        )
