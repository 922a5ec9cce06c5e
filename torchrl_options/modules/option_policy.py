"""The call-and-return option policy as one ``TensorDictSequential`` a TorchRL ``Collector`` runs.

``termination -> option-value critic -> OptionSelector -> intra-option actor``: beta(s_t) and
Q_psi(s_t, .) are computed, the selector keeps w_{t-1} or draws w_t (paper §3, call-and-return),
then pi_{w_t} acts. :func:`make_option_agent` builds every head the Soft Option-Critic loss
needs with consistent sizes and keys.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor

from torchrl_options._specs import check_action_spec, feature_dim
from torchrl_options.modules.heads import (
    make_intra_option_critic,
    make_option_value_critic,
    make_termination_head,
)
from torchrl_options.modules.option_actor import make_intra_option_actor
from torchrl_options.modules.option_selector import OptionSelector

__all__ = ["OptionPolicy", "make_option_policy", "OptionAgent", "make_option_agent"]


def _out_keys(module: TensorDictModuleBase) -> list:
    return list(getattr(module, "out_keys", []))


class OptionPolicy(TensorDictSequential):
    """``TensorDictSequential(termination, option_value, selector, actor)`` with a full output ``spec``.

    The ``spec`` (every output key, no ``None`` leaf) makes the ``Collector`` take all of the
    policy's ``out_keys`` as policy outputs: its dry-run key detection would otherwise miss
    ``option`` whenever the sampled option equals the reset value, and a policy on another
    device than the env would then never update ``option``. Sub-modules are exposed as
    ``termination``, ``option_value``, ``selector`` and ``actor``.
    """

    def __init__(
        self,
        termination: TensorDictModuleBase,
        option_value: TensorDictModuleBase,
        selector: OptionSelector,
        actor: ProbabilisticActor,
        spec: Composite,
    ) -> None:
        super().__init__(termination, option_value, selector, actor)
        self.num_options = selector.num_options
        self._spec = spec

    @property
    def termination(self) -> TensorDictModuleBase:
        return self.module[0]

    @property
    def option_value(self) -> TensorDictModuleBase:
        return self.module[1]

    @property
    def selector(self) -> OptionSelector:
        return self.module[2]

    @property
    def actor(self) -> ProbabilisticActor:
        return self.module[3]

    @property
    def spec(self) -> Composite:
        return self._spec


def _check_num_options(selector: OptionSelector, **modules: TensorDictModuleBase) -> None:
    n = selector.num_options
    for name, module in modules.items():
        other = getattr(module, "num_options", None)
        if other is not None and other != n:
            raise ValueError(
                f"{name} has num_options={other} but the selector has num_options={n}."
            )


def _check_keys(termination, option_value, selector, actor) -> None:
    for name, module, key in (
        ("termination", termination, selector.termination_key),
        ("option_value", option_value, selector.option_value_key),
    ):
        if key not in _out_keys(module):
            raise ValueError(f"{name} writes {_out_keys(module)} but the selector reads {key!r}.")
    if selector.option_key not in list(actor.in_keys):
        raise ValueError(
            f"actor reads {list(actor.in_keys)} but not the selector's option key {selector.option_key!r}."
        )


def _check_env(env: EnvBase, policy: OptionPolicy, observation_key, action_dim: int) -> None:
    obs_spec = env.full_observation_spec
    option_key = policy.selector.option_key
    keys = list(obs_spec.keys(True, True))
    if option_key not in keys:
        raise ValueError(
            f"env has no {option_key!r} entry in its observation spec: add make_option_primer / make_option_env_transforms."
        )
    n_env = obs_spec[option_key].space.n
    if n_env != policy.num_options:
        raise ValueError(
            f"env's option primer has {n_env} options but the policy has num_options={policy.num_options}."
        )
    if policy.selector.is_init_key not in keys:
        raise ValueError(
            f"env has no {policy.selector.is_init_key!r} entry: add torchrl's InitTracker."
        )
    observation_dim = getattr(policy.actor, "observation_dim", None)
    env_obs_dim = feature_dim(obs_spec, observation_key, "env observation_spec")
    if observation_dim is not None and observation_dim != env_obs_dim:
        raise ValueError(
            f"env observation width {env_obs_dim} does not match the actor's observation_dim={observation_dim}."
        )
    env_action_dim = int(env.full_action_spec[env.action_key].shape[-1])
    if env_action_dim != action_dim:
        raise ValueError(
            f"env action width {env_action_dim} does not match the actor's action width {action_dim}."
        )


def make_option_policy(
    actor: ProbabilisticActor,
    termination: TensorDictModule,
    option_value: TensorDictModule,
    selector: OptionSelector,
    *,
    env: EnvBase | None = None,
    observation_key="observation",
) -> OptionPolicy:
    """Composes the call-and-return option policy for a ``Collector`` (DESIGN.md §3).

    Order: ``termination`` (``termination_prob``), ``option_value`` (``option_value``),
    ``selector`` (``option``, ``option_terminated``), ``actor`` (``action``, ``action_log_prob``).
    The number of options and the keys of the components are checked; with ``env`` the env's
    option primer, ``is_init``, observation and action widths are checked too.

    Examples:
        >>> from torchrl.envs import DMControlEnv
        >>> from torchrl.collectors import Collector
        >>> from torchrl_options.envs import make_option_env
        >>> env = make_option_env(DMControlEnv("cartpole", "balance"), 4)
        >>> obs, act = env.observation_spec["observation"], env.action_spec
        >>> policy = make_option_policy(
        ...     make_intra_option_actor(obs, act, 4, num_experts=16, k=2),
        ...     make_termination_head(obs, 4),
        ...     make_option_value_critic(obs, 4),
        ...     OptionSelector(4),
        ...     env=env,
        ... )
        >>> data = next(iter(Collector(env, policy, frames_per_batch=8, total_frames=8)))
        >>> data["option"].shape
        torch.Size([8])
    """
    if not isinstance(selector, OptionSelector):
        raise TypeError(f"selector must be an OptionSelector, got {type(selector).__name__}.")
    _check_num_options(selector, actor=actor, termination=termination, option_value=option_value)
    _check_keys(termination, option_value, selector, actor)
    action_leaves = {key: leaf for key, leaf in actor.spec.items(True, True) if leaf is not None}
    if len(action_leaves) != 1:
        raise ValueError(
            f"actor.spec must hold exactly one action spec, got {list(action_leaves)}."
        )
    action_key, action_spec = next(iter(action_leaves.items()))
    action_spec = check_action_spec(action_spec)
    extra = {
        key: Unbounded(shape=())
        for key in _out_keys(actor)
        if key not in ("loc", "scale", action_key)
    }
    action_dim = int(action_spec.shape[-1])
    n = selector.num_options
    spec = Composite(
        {
            selector.termination_key: Unbounded(shape=(n,)),
            selector.option_value_key: Unbounded(shape=(n,)),
            selector.option_key: Categorical(n, shape=(), dtype=torch.int64),
            selector.terminated_key: Categorical(2, shape=(), dtype=torch.bool),
            "loc": Unbounded(shape=(action_dim,)),
            "scale": Unbounded(shape=(action_dim,)),
            action_key: action_spec.clone(),
            **extra,  # action_log_prob
        }
    )
    policy = OptionPolicy(termination, option_value, selector, actor, spec)
    if env is not None:
        _check_env(env, policy, observation_key, action_dim)
    return policy


@dataclass
class OptionAgent:
    """Every network of a Soft Option-Critic agent, built with consistent sizes and keys.

    ``policy`` (for the collector) shares its modules with ``actor``, ``termination``,
    ``option_value_critic`` and ``selector``; the loss takes the heads and builds its own
    critic ensembles and target copies.
    """

    actor: ProbabilisticActor
    termination: TensorDictModule
    option_value_critic: TensorDictModule
    intra_option_critic: TensorDictModule
    selector: OptionSelector
    policy: OptionPolicy


def make_option_agent(
    observation_spec: TensorSpec | int,
    action_spec: TensorSpec,
    num_options: int,
    *,
    actor_backbone: str = "moe",
    critic_backbone: str = "mlp",
    termination_backbone: str = "mlp",
    num_experts: int = 16,
    k: int | None = 2,
    num_cells: int = 256,
    noisy_gating: bool = True,
    moe_kwargs: dict | None = None,
    actor_observation_features: int | None = None,
    eps_init: float = 1.0,
    eps_end: float = 0.05,
    annealing_num_steps: int = 10_000,
    env: EnvBase | None = None,
) -> OptionAgent:
    """Builds actor, termination head, both critics, selector and the collector policy.

    Args:
        observation_spec: observation spec (or a ``Composite`` with ``"observation"``) or width.
        action_spec: ``Bounded`` action spec.
        num_options: number of options ``n >= 1``.

    Keyword Args:
        actor_backbone: ``"moe"`` or ``"per_option"`` (:func:`make_intra_option_actor`).
        critic_backbone, termination_backbone: ``"mlp"``, ``"per_option"`` or ``"moe"``
            (:mod:`~torchrl_options.modules.heads`).
        num_experts, k, num_cells, noisy_gating: network sizes (``noisy_gating`` applies to
            the actor; MoE critics and terminations use clean gates).
        moe_kwargs: extra :class:`~torchrl_options.modules.MixtureOfExperts` arguments for
            every MoE built (e.g. ``{"gate": "product_key", "sparse_grad": True}``).
        actor_observation_features: the intra-option actor reads only this many leading
            observation features (``observation_features`` of :func:`make_intra_option_actor`);
            the termination head and both critics read the whole observation.
        eps_init, eps_end, annealing_num_steps: :class:`OptionSelector` schedule.
        env: when given, the policy is checked against its specs.

    Examples:
        >>> from torchrl.data import Bounded
        >>> agent = make_option_agent(5, Bounded(-1.0, 1.0, shape=(1,)), 4, num_cells=32)
        >>> agent.policy.num_options, float(agent.selector.eps)
        (4, 1.0)
    """
    sizes = {"num_cells": num_cells}
    moe = {"num_experts": num_experts, "k": k, "moe_kwargs": moe_kwargs}
    actor = make_intra_option_actor(
        observation_spec,
        action_spec,
        num_options,
        backbone=actor_backbone,
        noisy_gating=noisy_gating,
        observation_features=actor_observation_features,
        **sizes,
        **moe,
    )
    termination = make_termination_head(
        observation_spec,
        num_options,
        backbone=termination_backbone,
        **sizes,
        **(moe if termination_backbone == "moe" else {}),
    )
    critic_kwargs = {
        "backbone": critic_backbone,
        **sizes,
        **(moe if critic_backbone == "moe" else {}),
    }
    option_value = make_option_value_critic(observation_spec, num_options, **critic_kwargs)
    intra = make_intra_option_critic(observation_spec, action_spec, num_options, **critic_kwargs)
    selector = OptionSelector(num_options, eps_init, eps_end, annealing_num_steps)
    policy = make_option_policy(actor, termination, option_value, selector, env=env)
    return OptionAgent(actor, termination, option_value, intra, selector, policy)
