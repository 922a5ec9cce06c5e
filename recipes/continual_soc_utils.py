"""Builders and helpers of ``recipes/continual_soc.py``: env, agent, replay buffer, collector,
updaters, evaluation, logger, checkpoint and results files.

Split as in TorchRL's sota-implementations (``sac.py`` + ``utils.py``): the loop lives in the
recipe, the construction of each part here, the config's schema and checks in
``continual_soc_schema.py``. Reusable parts come from the package.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import importlib.metadata
import json
import logging
import math
import os
import platform
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from continual_soc_schema import (
    ConfigError,
    compiles,
    default_replay_kind,
    is_option_algo,
    memory_capacity,
    replay_kind,
    task_descriptions,
    uses_mer,
)
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor
from torchrl.objectives import LossModule, SACLoss, SoftUpdate
from torchrl.record.loggers import CSVLogger, WandbLogger

from torchrl_options.data import ReservoirWriter
from torchrl_options.envs import (
    ContinualSchedule,
    Mode,
    TransitionContext,
    collector_runtime_state,
    eval_mode,
    evaluate_modes,
    make_hidden_mode_env,
    make_option_primer,
    parse_modes,
)
from torchrl_options.envs.access import unwrap_env
from torchrl_options.evaluation.option_stats import option_log_dict
from torchrl_options.modules import (
    CompiledPolicy,
    LeadingFeatures,
    OptionSelector,
    make_intra_option_critic,
    make_modular_option_heads,
    make_option_agent,
    make_option_policy,
    make_squashed_gaussian_actor,
    moe_expert_usage,
)
from torchrl_options.objectives import (
    ForeachSoftUpdate,
    MetaExperienceReplay,
    SoftOptionCriticLoss,
    UpdateStep,
    compile_kwargs,
)

logger = logging.getLogger(__name__)


# --- names: of the run's method, sequence and tasks -------------------------------------------


def method_label(cfg: DictConfig) -> str:
    """The name a comparison gives this run's method: the algo, then what differs from the
    algo's default protocol, e.g. ``sac``, ``sac+perfect_memory``, ``sac+reservoir``,
    ``sac+oracle`` (observable mode), ``sac_mer+context`` (transition context),
    ``soc_moe_mer+context+state_only_actor`` (the context hidden from the actor),
    ``soc_moe_mer+modular``, ``sac+reset_optimizer``."""
    parts = [str(cfg.algo)]
    if bool(cfg.modular):
        parts.append("modular")
    if replay_kind(cfg) != default_replay_kind(cfg.algo):
        parts.append(replay_kind(cfg))
    if bool(cfg.env.observable_mode):
        parts.append("oracle")
    if bool(cfg.env.transition_context):
        parts.append("context")
    if not bool(cfg.model.actor_reads_context):
        parts.append("state_only_actor")
    for key in ("reset_optimizer", "reset_alpha", "reset_exploration"):
        if bool(cfg.continual[key]):
            parts.append(key)
    return "+".join(parts)


SEQUENCE_DIR = Path(__file__).resolve().parent / "config" / "sequence"


def sequence_name(cfg: DictConfig) -> str:
    """``env.sequence`` when ``env.tasks`` are that sequence's tasks; else ``custom:<tasks>``
    (``env.tasks=[...]`` overrode them), so no comparison mixes two different streams."""
    names = task_names(cfg)
    name = cfg.env.get("sequence")
    path = SEQUENCE_DIR / f"{name}.yaml"
    if name and path.exists():
        registered = OmegaConf.to_container(OmegaConf.load(path).tasks, resolve=True)
        if [mode.name for mode in parse_modes(registered)] == names:
            return str(name)
    return "custom:" + ",".join(names)


def resolve_tasks(cfg: DictConfig) -> list[Mode]:
    """The modes of ``env.tasks`` (names, physics and reward changes), in schedule order."""
    return parse_modes(task_descriptions(cfg))


def task_names(cfg: DictConfig) -> list[str]:
    """The names of ``env.tasks``'s modes, as the hidden-mode env names them (results, plots,
    logger keys): ``"cartpole-balance"``, ``"cartpole-balance_left"`` (a reward mode),
    ``"cartpole-balance[gravity=(0.0, 0.0, -4.9)]"`` (a physics mode), or a dict's ``name``."""
    return [mode.name for mode in resolve_tasks(cfg)]


def learner_device(cfg: DictConfig) -> torch.device:
    """``cfg.device`` as a ``torch.device``: networks, loss, replay storage, collector."""
    return torch.device(str(cfg.device))


# --- env --------------------------------------------------------------------------------------


def make_env(
    cfg: DictConfig,
    *,
    seed: int,
    schedule: bool = False,
    num_workers: int = 1,
    start_frames: int = 0,
):
    """One env of the run (one collector worker), on the continual schedule when asked.

    With ``num_workers`` collector workers each worker's schedule holds
    ``frames_per_task / num_workers`` frames per task, and ``start_frames`` (all workers
    together, e.g. when resuming) are skipped. Option algos get the option-state primer
    (DESIGN.md §3) appended.
    """
    modes = resolve_tasks(cfg)
    stages = None
    if schedule:
        per_worker = int(cfg.env.frames_per_task) // num_workers
        # stages by mode index: a mode given as a dict (physics change, name=) has no other key
        stages = ContinualSchedule([(index, per_worker) for index in range(len(modes))])
        stages.advance(start_frames // num_workers)
    env = make_hidden_mode_env(
        modes,
        schedule=stages,
        observable_mode=bool(cfg.env.observable_mode),
        transition_context=bool(cfg.env.transition_context),
        max_episode_steps=int(cfg.env.max_episode_steps),
        frame_skip=int(cfg.env.frame_skip),
        seed=seed,
        device=cfg.device,
    )
    if is_option_algo(cfg.algo):
        env.append_transform(make_option_primer(int(cfg.model.num_options)))
    return env


# --- agent: networks and loss -----------------------------------------------------------------


@dataclasses.dataclass
class Agent:
    """What the loop needs from an agent, whatever the algo."""

    policy: nn.Module  # collector policy (exploration)
    loss: LossModule
    selector: OptionSelector | None  # epsilon schedule of the policy over options
    networks: dict[str, nn.Module]  # for expert-usage logging


def actor_observation_features(cfg: DictConfig, env) -> int | None:
    """How many leading observation features the actor reads: ``None`` (all of them) unless
    ``model.actor_reads_context=false``, then the state without the transition context
    (``TransitionContext.state_dim``), so only the critics and the option level see the
    history."""
    if bool(cfg.model.actor_reads_context):
        return None
    contexts = [t for t in env.transform if isinstance(t, TransitionContext)]
    if len(contexts) != 1:
        raise ValueError(
            "model.actor_reads_context=false needs the env's TransitionContext "
            "(env.transition_context=true)"
        )
    return contexts[0].state_dim


def _sac_actor(
    obs_dim: int, action_spec, num_cells: int, read_features: int | None = None
) -> ProbabilisticActor:
    action_dim = action_spec.shape[-1]
    net = nn.Sequential(
        MLP(
            in_features=obs_dim if read_features is None else read_features,
            out_features=2 * action_dim,
            num_cells=[num_cells, num_cells],
            activation_class=nn.ReLU,
        ),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0"),
    )
    if read_features is not None:
        net = LeadingFeatures(net, read_features)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return make_squashed_gaussian_actor(module, action_spec)


def _sac_qvalue(obs_dim: int, action_dim: int, num_cells: int) -> TensorDictModule:
    net = MLP(
        in_features=obs_dim + action_dim,
        out_features=1,
        num_cells=[num_cells, num_cells],
        activation_class=nn.ReLU,
    )
    return TensorDictModule(net, in_keys=["observation", "action"], out_keys=["state_action_value"])


def make_agent(cfg: DictConfig, env) -> Agent:
    """Networks and loss for ``cfg.algo`` (see the recipe's docstring for the algos), on
    ``cfg.device``.

    Built on the CPU, then moved: ``loss.to(device)`` moves the parameters in place (the loss
    holds the very tensors of the policy's networks, so the collector's policy keeps acting
    with the trained weights; ``SoftOptionCriticLoss._apply`` rebinds its critic ensembles),
    and ``policy.to(device)`` the policy's own buffers. Build optimizers after this.
    """
    agent = _build_agent(cfg, env)
    device = learner_device(cfg)
    agent.loss.to(device)
    agent.policy.to(device)
    for network in agent.networks.values():
        network.to(device)
    return agent


def _build_agent(cfg: DictConfig, env) -> Agent:
    obs_spec = env.observation_spec["observation"]
    obs_dim = obs_spec.shape[-1]
    action_spec = env.full_action_spec_unbatched["action"]
    num_cells = int(cfg.model.num_cells)
    read_features = actor_observation_features(cfg, env)
    if not is_option_algo(cfg.algo):
        actor = _sac_actor(obs_dim, action_spec, num_cells, read_features)
        qvalue = _sac_qvalue(obs_dim, action_spec.shape[-1], num_cells)
        loss = SACLoss(
            actor,
            qvalue,
            num_qvalue_nets=2,
            loss_function="l2",
            alpha_init=float(cfg.loss.alpha_init),
            fixed_alpha=bool(cfg.loss.fixed_alpha),
            action_spec=action_spec,
        )
        loss.make_value_estimator(gamma=float(cfg.loss.gamma))
        return Agent(policy=actor, loss=loss, selector=None, networks={"actor": actor})

    num_options = int(cfg.model.num_options)
    exploration = cfg.exploration
    selector_kwargs = {
        "eps_init": float(exploration.eps_init),
        "eps_end": float(exploration.eps_end),
        "annealing_num_steps": int(exploration.annealing_num_steps),
    }
    moe = {
        "num_experts": int(cfg.model.num_experts),
        "k": None if cfg.model.gate == "softmax" else int(cfg.model.k),
        "moe_kwargs": {"gate": str(cfg.model.gate)},
    }
    if cfg.modular:
        heads = make_modular_option_heads(
            obs_spec,
            action_spec,
            num_options,
            sharing=cfg.model.sharing,
            num_cells=num_cells,
            expert_hidden=int(cfg.model.expert_hidden),
            **moe,
        )
        actor, termination, option_value = heads.actor, heads.termination, heads.option_value_critic
        intra = make_intra_option_critic(obs_spec, action_spec, num_options, num_cells=num_cells)
        selector = OptionSelector(num_options, **selector_kwargs)
        policy = make_option_policy(actor, termination, option_value, selector, env=env)
    else:
        agent = make_option_agent(
            obs_spec,
            action_spec,
            num_options,
            actor_backbone="moe" if "moe" in cfg.algo else "per_option",
            num_cells=num_cells,
            env=env,
            actor_observation_features=read_features,
            **moe,
            **selector_kwargs,
        )
        actor, termination, option_value = agent.actor, agent.termination, agent.option_value_critic
        intra, selector, policy = agent.intra_option_critic, agent.selector, agent.policy
    loss = SoftOptionCriticLoss(
        actor,
        intra,
        option_value,
        termination,
        num_options=num_options,
        epsilon=selector,
        termination_reg=float(cfg.loss.termination_reg),
        alpha_init=float(cfg.loss.alpha_init),
        fixed_alpha=bool(cfg.loss.fixed_alpha),
        action_spec=action_spec,
        balancing_coef=float(cfg.loss.balancing_coef),
    )
    loss.make_value_estimator(gamma=float(cfg.loss.gamma))
    networks = {"actor": actor, "termination": termination, "option_value": option_value}
    return Agent(policy=policy, loss=loss, selector=selector, networks=networks)


# --- replay buffer ----------------------------------------------------------------------------


def make_replay_buffer(cfg: DictConfig) -> TensorDictReplayBuffer:
    """The replay memory of ``continual.replay`` (:func:`replay_kind`).

    ``reservoir``: a uniform sample of everything seen, of ``continual.memory_size`` (MER's
    memory, and Continual World's reservoir baseline for the other algos); ``perfect_memory``:
    the whole stream; ``fine_tuning``: FIFO of ``optim.buffer_size``, which the recipe empties
    at each task change.

    The storage lives on ``cfg.device`` (as in TorchRL's sota recipes): written batches are
    cast there and sampled batches come from there.
    """
    device = learner_device(cfg)
    if replay_kind(cfg) == "reservoir":
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(memory_capacity(cfg), device=device),
            writer=ReservoirWriter(seed=int(cfg.seed)),
            sampler=RandomSampler(),
            batch_size=int(cfg.optim.batch_size),
        )
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(memory_capacity(cfg), device=device),
        sampler=RandomSampler(),
        batch_size=int(cfg.optim.batch_size),
    )


def load_replay_buffer_state(buffer: TensorDictReplayBuffer, state: dict[str, Any]) -> None:
    """``buffer.load_state_dict(state)`` with the stored transitions on the storage's device.

    Checkpoints are loaded onto the CPU (``load_checkpoint``); an empty ``LazyTensorStorage``
    would keep the loaded tensors where they are, whatever its ``device``.
    """
    device = getattr(buffer.storage, "device", None)
    storage_state = state.get("_storage")
    if device is None or device == "auto" or not isinstance(storage_state, Mapping):
        buffer.load_state_dict(state)
        return

    def to_device(value: Any) -> Any:
        if isinstance(value, torch.Tensor):
            return value.to(device)
        if isinstance(value, dict):
            # copy.copy keeps a state dict's attributes (a TensorDict's batch size: _metadata)
            value = copy.copy(value)
            for key, item in value.items():
                value[key] = to_device(item)
        return value

    moved = to_device(storage_state["_storage"])
    buffer.load_state_dict({**state, "_storage": {**storage_state, "_storage": moved}})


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


# --- collector --------------------------------------------------------------------------------


def policy_compile_kwargs(cfg: DictConfig, policy: nn.Module) -> dict | None:
    """``torch.compile`` kwargs for the collection and evaluation policy (``None``: eager);
    on a CPU with inductor's C++ wrapper, as :class:`CompiledPolicy` compiles it."""
    return compile_kwargs(compiles(cfg), cfg.compile.compile_mode, module=policy)


def rollout_policy(cfg: DictConfig, policy: TensorDictModuleBase) -> TensorDictModuleBase:
    """The policy that collection and evaluation run: ``policy`` itself, or with
    ``compile.compile=true`` a :class:`CompiledPolicy` over it. Not TorchRL's
    ``Collector(compile_policy=...)``: that one compiles on the collector's carrier, whose key
    set changes over the first steps, and compiled four graphs of the option policy (about 20 s
    of a cold start); ``CompiledPolicy`` compiles one per exploration mode."""
    compiled = policy_compile_kwargs(cfg, policy)
    return policy if compiled is None else CompiledPolicy(policy, compile=compiled)


def make_collector(cfg: DictConfig, policy: nn.Module, *, start_frames: int, total_frames: int):
    """A TorchRL collector over the remaining frames of the continual schedule.

    ``collector.num_workers == 1``: a ``Collector``; more: a ``MultiSyncCollector`` with one
    process per worker (each worker holds ``1/num_workers`` of every task's frames).
    ``collector.backend=ray`` / ``distributed`` use TorchRL's ``RayCollector`` /
    ``DistributedCollector`` (those need ``ray`` / a torch.distributed launcher; see the README).
    """
    from torchrl.collectors import Collector, MultiSyncCollector

    workers = int(cfg.collector.num_workers)
    remaining = total_frames - start_frames
    plain = policy.policy if isinstance(policy, CompiledPolicy) else policy  # for other processes
    frames_per_batch = int(cfg.collector.frames_per_batch)
    factories = [
        functools.partial(
            make_env,
            cfg,
            seed=int(cfg.seed) + 1 + worker + start_frames,
            schedule=True,
            num_workers=workers,
            start_frames=start_frames,
        )  # fmt: skip
        for worker in range(workers)
    ]
    common = {"frames_per_batch": frames_per_batch, "total_frames": remaining}
    if cfg.collector.backend == "ray":
        from torchrl.collectors.distributed import RayCollector

        # sync=True: each batch holds frames_per_batch / num_workers frames from every worker (as
        # MultiSyncCollector), so the workers' task schedules switch task at the same frame.
        # No RAY_ADDRESS: a new local Ray runtime (even if a `ray start` cluster is up) with a CPU
        # per worker and no dashboard, shut down by collector.shutdown(); with RAY_ADDRESS the
        # workers are actors on that cluster. Workers unpickle make_env from this module, so they
        # get this folder on their PYTHONPATH.
        here = os.path.dirname(os.path.abspath(__file__))
        pythonpath = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
        ray_init = {
            "include_dashboard": False,
            "runtime_env": {"env_vars": {"PYTHONPATH": pythonpath}},
        }
        if not os.environ.get("RAY_ADDRESS"):
            ray_init.update(address="local", num_cpus=max(workers, os.cpu_count() or 1))
        gpus = 1.0 / workers if learner_device(cfg).type == "cuda" else 0
        collector = RayCollector(
            factories,
            plain,
            num_collectors=workers,
            sync=True,
            ray_init_config=ray_init,
            remote_configs={"num_cpus": 1, "num_gpus": gpus},
            **common,
        )
        collector.update_policy_weights_()  # starts the weight sync (else torchrl warns)
        return collector
    if cfg.collector.backend == "distributed":
        from torchrl.collectors.distributed import DistributedCollector

        # launcher "mp": processes on this machine over torch.distributed (gloo); "submitit":
        # SLURM jobs across machines (submitit: pip install -e ".[slurm]").
        return DistributedCollector(
            factories, plain, launcher=str(cfg.collector.launcher), sync=True, **common
        )
    # env, policy and collected batches all on cfg.device (the env is built there too), so the
    # collector neither copies the policy nor casts data between steps.
    device = learner_device(cfg)
    devices = {
        "device": device,
        "env_device": device,
        "policy_device": device,
        "storing_device": device,
    }
    # compile.compile: the caller passes rollout_policy(cfg, ...), a CompiledPolicy; at batch 1
    # the compiled graph replaces tensordict's per-module bookkeeping (benchmarks/collect.py).
    # Worker processes get the policy itself and compile it there with torchrl's compile_policy
    # (the CompiledPolicy path is the measured one, in this process).
    if workers == 1:
        return Collector(factories[0](), policy, **common, **devices)
    return MultiSyncCollector(
        factories, plain, compile_policy=policy_compile_kwargs(cfg, plain), **common, **devices
    )


def collector_checkpoint(collector: Any) -> dict[str, Any]:
    """``{"collector": runtime state}`` for a single-process collector; ``{}`` for the others
    (multi-process, Ray and distributed collectors keep their envs in their workers)."""
    try:
        return {"collector": collector_runtime_state(collector)}
    except NotImplementedError:
        return {}


# --- updaters: plain Adam steps or Meta-Experience Replay -------------------------------------

# Both expose updates(collected, num_updates) -> iterator of per-update scalar dicts (each one
# owns when the collected batch enters its buffer), reset_optimizer and state_dict /
# load_state_dict, so the loop and its checkpoints treat them alike; each moves the target
# networks (SoftUpdate) after every update, inside the compiled step for the plain updater.


class PlainUpdater:
    """One Adam step on the summed ``loss_*`` entries and the polyak update (the non-MER algos),
    one compiled function with ``compile.compile=true`` (:class:`UpdateStep`)."""

    def __init__(
        self,
        loss: LossModule,
        buffer: TensorDictReplayBuffer,
        target_updater: SoftUpdate,
        cfg: DictConfig,
    ) -> None:
        self.buffer = buffer
        self.batch_size = int(cfg.optim.batch_size)
        self.params = [p for p in loss.parameters() if p.requires_grad]
        compile_cfg = cfg.compile
        # capturable: the step count lives on the device, as CUDA graphs need; foreach: see
        # MERUpdater
        self.optimizer = torch.optim.Adam(
            self.params,
            lr=float(cfg.optim.lr),
            capturable=bool(compile_cfg.cudagraphs),
            foreach=True,
        )
        self.step = UpdateStep(
            loss,
            self.optimizer,
            target_updater,
            max_grad_norm=float(cfg.optim.max_grad_norm),
            compile=compiles(cfg),
            compile_mode=compile_cfg.compile_mode,
            cudagraphs=bool(compile_cfg.cudagraphs),
        )

    def updates(self, collected: TensorDictBase, num_updates: int) -> Iterator[dict[str, Tensor]]:
        """Write ``collected`` to the replay buffer, then ``num_updates`` updates on uniform
        samples of it (none while it holds less than one batch)."""
        self.buffer.extend(collected)
        if len(self.buffer) < self.batch_size:
            return
        for _ in range(num_updates):
            yield dict(self.step(self.buffer.sample()).items())

    def reset_optimizer(self) -> None:
        """Forget the optimizer state (Adam's moments and step counts), keep the parameters."""
        self.optimizer.state.clear()

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])


class MERUpdater:
    """Meta-Experience Replay updates: the current batch plus reservoir memories."""

    def __init__(
        self,
        loss: LossModule,
        buffer: TensorDictReplayBuffer,
        target_updater: SoftUpdate,
        cfg: DictConfig,
    ) -> None:
        mer_cfg = cfg.mer
        self.target_updater = target_updater
        self.batch_size = int(cfg.optim.batch_size)
        self.mer = MetaExperienceReplay(
            loss,
            buffer,
            inner_lr=float(mer_cfg.inner_lr),
            within_batch_meta_lr=float(mer_cfg.within_batch_meta_lr),
            across_batch_meta_lr=float(mer_cfg.across_batch_meta_lr),
            num_inner_batches=int(mer_cfg.num_inner_batches),
            inner_batch_steps=int(mer_cfg.inner_batch_steps),
            memory_batch_size=self.batch_size,
            max_grad_norm=float(cfg.optim.max_grad_norm),
            generator=torch.Generator().manual_seed(int(cfg.seed)),
            compile=compiles(cfg),
            compile_mode=cfg.compile.compile_mode,
            # Adam on the Reptile displacement, built by MER over its own parameters.
            # foreach=True: on a CPU torch's default is the per-tensor Python loop (1.1 ms a
            # step for the default agent's 25 tensors, 0.84 ms foreach); the same values bit
            # for bit. (fused=True is faster still but rounds differently.)
            meta_optimizer=(
                functools.partial(torch.optim.Adam, lr=float(cfg.optim.lr), foreach=True)
                if mer_cfg.meta_optimizer == "adam"
                else None
            ),
        )
        self.optimizer = self.mer.meta_optimizer

    def updates(self, collected: TensorDictBase, num_updates: int) -> Iterator[dict[str, Tensor]]:
        """MER's ordering (:meth:`MetaExperienceReplay.update_from`): current batches from
        ``collected``, memories from the reservoir as it was, the reservoir written after the
        last update; no update while the reservoir and ``collected`` hold less than one batch."""
        if len(self.mer.replay_buffer) + collected.shape[0] < self.batch_size:
            num_updates = 0
        for out in self.mer.update_from(
            collected, num_updates, self.batch_size, self.target_updater
        ):
            yield {key: value.detach() for key, value in out.items() if value.numel() == 1}

    def reset_optimizer(self) -> None:
        """Forget the meta-optimizer's state (the inner steps are plain SGD: they have none)."""
        if self.optimizer is not None:
            self.optimizer.state.clear()

    def state_dict(self) -> dict[str, Any]:
        return {
            "optimizer": self.optimizer.state_dict() if self.optimizer is not None else {},
            "generator": self.mer.generator.get_state(),  # where the current batch goes
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.optimizer is not None:
            self.optimizer.load_state_dict(state["optimizer"])
        self.mer.generator.set_state(state["generator"])


def make_updater(
    cfg: DictConfig, loss: LossModule, buffer: TensorDictReplayBuffer, target_updater: SoftUpdate
):
    """MER or plain updates; either moves the targets after each update."""
    if uses_mer(cfg.algo):
        return MERUpdater(loss, buffer, target_updater, cfg)
    return PlainUpdater(loss, buffer, target_updater, cfg)


def make_target_updater(cfg: DictConfig, loss: LossModule) -> SoftUpdate:
    """TorchRL's ``SoftUpdate`` in one foreach call (``ForeachSoftUpdate``: the same values,
    0.1 instead of 0.8 ms a step on a CPU)."""
    return ForeachSoftUpdate(loss, tau=float(cfg.loss.tau))


# --- evaluation -------------------------------------------------------------------------------


def evaluate(policy, eval_env, cfg, tasks: list[str]) -> dict[str, float]:
    """Deterministic mean return per task (greedy option, mean action)."""
    return evaluate_modes(
        policy,
        eval_env,
        tasks,
        num_episodes=int(cfg.eval.num_episodes),
        max_steps=int(cfg.env.max_episode_steps),
    )


def clean_expert_usage(agent, states, num_options: int) -> dict[str, torch.Tensor]:
    """The experts each option's gate routes ``states`` to, without gate noise (eval mode):
    every gate sees the same (at most 2048) states. ``{}`` when the actor has no MoE layer."""
    sample = states[: min(states.shape[0], 2048)].clone()
    sample["option"] = torch.arange(sample.shape[0], device=sample.device) % num_options
    with torch.no_grad(), eval_mode(agent.networks["actor"]):
        agent.networks["actor"](sample)
    return moe_expert_usage(agent.networks["actor"])


def record_episode_video(
    policy, eval_env, task: str, max_steps: int, size: int = 96
) -> torch.Tensor:
    """One deterministic episode on ``task``, rendered offscreen: ``[1, T, 3, H, W]`` uint8.

    Rendering uses MuJoCo's offscreen context (``MUJOCO_GL=egl`` on a headless machine).
    """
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


# --- logger -----------------------------------------------------------------------------------


def train_scalars(
    data: TensorDictBase,
    flat: TensorDictBase,
    logs: list[dict[str, torch.Tensor]],
    agent: Agent,
    state: dict[str, Any],
    task: int,
    num_options: int,
    device: torch.device,
) -> dict[str, float]:
    """The ``train/*`` scalars of a collected batch (``data``; ``flat``: its finite transitions)
    and of its updates (``logs``, averaged), and each MoE gate's largest expert share."""
    scalars = {
        "train/reward": data["next", "reward"].mean().item(),
        "train/non_finite_transitions": float(state.get("non_finite_transitions", 0)),
        "train/skipped_updates": float(state.get("skipped_updates", 0)),
        "train/task": float(task),
    }
    scalars["train/mode"] = (
        float(data["mode"].float().mean()) if "mode" in data.keys() else float("nan")
    )
    if logs:
        for key in logs[0]:
            scalars[f"train/{key}"] = (
                # an entry may be a CPU placeholder (e.g. NaN) among the device's tensors
                torch.stack([entry[key].detach().float().to(device) for entry in logs])
                .mean()
                .item()
            )
    if agent.selector is not None:
        scalars["train/epsilon"] = float(agent.selector.eps)
        scalars.update({f"train/{k}": v for k, v in option_log_dict(flat, num_options).items()})
    for name, usage in moe_expert_usage(agent.networks["actor"]).items():
        for gate, row in enumerate(usage):
            scalars[f"experts/{name or 'moe'}/gate{gate}_max_share"] = float(row.max())
    return scalars


def is_wandb_offline(cfg: DictConfig) -> bool:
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
            offline = is_wandb_offline(cfg)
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


# --- checkpoint and results files -------------------------------------------------------------


# Keys that cannot change a result: they may differ between a run and its resumption.
RESUMABLE_KEYS = ("run_dir", "resume", "logger", "eval.video")


def checkpoint_config(cfg: DictConfig) -> dict[str, Any]:
    """``cfg`` as a checkpoint keeps it: resolved, ``compile.compile=auto`` as the mode it
    chose (a compiled and an eager run of one seed differ, so a resume must not switch)."""
    config = OmegaConf.to_container(cfg, resolve=True)
    config["compile"]["compile"] = compiles(cfg)
    return config


def config_differences(saved: dict, cfg: DictConfig) -> list[str]:
    """``"key: saved -> now"`` for every result-changing key that differs from ``saved``
    (``compile.compile`` compared as the mode it resolves to: :func:`checkpoint_config`)."""

    def flat(tree, prefix=""):
        if isinstance(tree, dict):
            for key, value in tree.items():
                yield from flat(value, f"{prefix}{key}.")
        else:
            yield prefix[:-1], tree

    before = dict(flat(saved))
    now = dict(flat(checkpoint_config(cfg)))
    out = []
    for key in sorted(set(before) | set(now)):
        if any(key == k or key.startswith(k + ".") for k in RESUMABLE_KEYS):
            continue
        if before.get(key, "<absent>") != now.get(key, "<absent>"):
            out.append(f"{key}: {before.get(key, '<absent>')!r} -> {now.get(key, '<absent>')!r}")
    return out


def check_resumable(checkpoint: dict, cfg: DictConfig, tasks: list[str], run_dir: Path) -> None:
    """Raise :class:`ConfigError` unless ``checkpoint`` is of this run: the same tasks and no
    result-changing key changed (:data:`RESUMABLE_KEYS` may)."""
    saved_tasks = list(checkpoint["progress"]["curves"])
    if saved_tasks != tasks:
        raise ConfigError(
            f"resume=true: the checkpoint in {run_dir} was trained on tasks {saved_tasks}, "
            f"but env.tasks names {tasks}"
        )
    differing = config_differences(checkpoint.get("config", {}), cfg)
    if differing:
        raise ConfigError(
            f"resume=true: the config differs from the checkpoint's in {run_dir} in "
            + "; ".join(differing)
            + " (only run_dir, resume, logger.* and eval.video may change on resume)"
        )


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


def package_versions() -> dict[str, str | None]:
    """Python's and the installed versions of the packages a run's numbers depend on (the
    physics and the learning code), for ``results.json``: the same seed gives the same table
    only on the same versions (a new MuJoCo release changes the trajectories)."""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("torch", "torchrl", "tensordict", "mujoco", "dm-control", "numpy"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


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
