"""Builders for ``recipes/continual_soc.py``: config checks, envs, agents, buffers, updaters.

Split as in TorchRL's sota-implementations (``sac.py`` + ``utils.py``): the loop lives in the
recipe, the construction of each part here. Reusable parts come from the package.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from continual_soc_io import load_reference_curves
from continual_soc_schema import (  # noqa: F401  (the constants: re-exported)
    ALGOS,
    COMPILE_MODES,
    GATES,
    REPLAY_KINDS,
    SHARING,
    ConfigError,
    check_schema,
)
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor
from torchrl.objectives import LossModule, SACLoss

from torchrl_options.data import ReservoirWriter
from torchrl_options.envs import (
    ContinualSchedule,
    Mode,
    make_hidden_mode_env,
    parse_mode,
    parse_modes,
)
from torchrl_options.modules import (
    make_intra_option_critic,
    make_modular_option_heads,
    make_option_agent,
    make_option_policy,
)
from torchrl_options.modules.option_actor import squashed_gaussian_actor
from torchrl_options.modules.option_selector import OptionSelector
from torchrl_options.modules.option_state import make_option_primer
from torchrl_options.objectives import SoftOptionCriticLoss
from torchrl_options.objectives.update_step import compile_kwargs

logger = logging.getLogger(__name__)


def is_option_algo(algo: str) -> bool:
    return algo.startswith("soc")


def uses_mer(algo: str) -> bool:
    return algo.endswith("_mer")


def uses_moe(cfg: DictConfig) -> bool:
    return "moe" in cfg.algo or bool(cfg.modular)


def default_replay_kind(algo: str) -> str:
    """What ``continual.replay=auto`` means: ``reservoir`` for MER algos (their memory),
    ``fine_tuning`` otherwise (Continual World's fine-tuning baseline)."""
    return "reservoir" if uses_mer(algo) else "fine_tuning"


def replay_kind(cfg: DictConfig) -> str:
    """``continual.replay`` with ``auto`` resolved (:func:`default_replay_kind`)."""
    kind = str(cfg.continual.replay)
    return default_replay_kind(cfg.algo) if kind == "auto" else kind


def memory_capacity(cfg: DictConfig) -> int:
    """Transitions the replay memory can hold: the stream for ``perfect_memory``, else the cap."""
    kind = replay_kind(cfg)
    if kind == "reservoir":
        return int(cfg.continual.memory_size)
    if kind == "perfect_memory":
        return stream_frames(cfg)
    return int(cfg.optim.buffer_size)


def stream_frames(cfg: DictConfig) -> int:
    return int(cfg.env.frames_per_task) * len(task_descriptions(cfg))


def method_label(cfg: DictConfig) -> str:
    """The name a comparison gives this run's method: the algo, then what differs from the
    algo's default protocol, e.g. ``sac``, ``sac+perfect_memory``, ``sac+reservoir``,
    ``sac+oracle`` (observable mode), ``sac_mer+context`` (transition context), ``soc_moe_mer+modular``, ``sac+reset_optimizer``."""
    parts = [str(cfg.algo)]
    if bool(cfg.modular):
        parts.append("modular")
    if replay_kind(cfg) != default_replay_kind(cfg.algo):
        parts.append(replay_kind(cfg))
    if bool(cfg.env.observable_mode):
        parts.append("oracle")
    if bool(cfg.env.transition_context):
        parts.append("context")
    for key in ("reset_optimizer", "reset_alpha"):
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


def task_descriptions(cfg: DictConfig) -> list[Any]:
    """``env.tasks`` as plain Python (str / dict / list), as :func:`parse_mode` takes them."""
    tasks = cfg.env.tasks
    if OmegaConf.is_config(tasks):
        tasks = OmegaConf.to_container(tasks, resolve=True)
    if isinstance(tasks, (str, Mapping)) or not isinstance(tasks, (list, tuple)):
        raise ConfigError(
            f"env.tasks must be a list of tasks, e.g. [cartpole-balance], got {tasks!r}"
        )
    return list(tasks)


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


def _check_device(value: Any) -> None:
    try:
        device = torch.device(str(value))
    except (RuntimeError, TypeError, ValueError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(f"device={value!r} is not a torch device: {reason}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(
                f"device={value} but CUDA is not available (torch.cuda.is_available() is False); "
                "use device=cpu"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(
                f"device={value} but only {torch.cuda.device_count()} CUDA device(s) are visible"
            )
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device={value} but MPS is not available; use device=cpu")


def validate_config(cfg: DictConfig) -> DictConfig:
    """Raise :class:`ConfigError` naming the first bad key and its accepted values, before any
    training; return ``cfg`` typed by the schema (``continual_soc_schema.RecipeConfig``).

    Each key's type and range: :func:`~continual_soc_schema.check_schema`. Here the checks that
    relate keys, and those that read the world: the device, the dm_control tasks (one domain,
    no repeat) and every ``eval.reference_runs`` file (read now, not after the whole run).
    """
    cfg = check_schema(cfg)
    if cfg.modular and not is_option_algo(cfg.algo):
        raise ConfigError(
            f"modular=true needs an option algo (soc, soc_moe, soc_moe_mer), got algo={cfg.algo}"
        )
    _check_device(cfg.device)
    names = _check_tasks(cfg)
    workers, per_batch = cfg.collector.num_workers, cfg.collector.frames_per_batch
    if cfg.env.frames_per_task % (per_batch) or per_batch % workers:
        raise ConfigError(
            f"env.frames_per_task={cfg.env.frames_per_task} must be a multiple of collector.frames_per_batch="
            f"{per_batch}, itself a multiple of collector.num_workers={workers}"
        )
    if cfg.compile.cudagraphs and (
        torch.device(str(cfg.device)).type != "cuda" or uses_mer(cfg.algo)
    ):
        raise ConfigError(
            f"compile.cudagraphs=true needs device=cuda and a plain algo (sac, soc, soc_moe), "
            f"got device={cfg.device} algo={cfg.algo}"
        )
    model = cfg.model
    if uses_moe(cfg) and model.gate != "softmax" and model.top_k > model.num_experts:
        raise ConfigError(
            f"model.top_k must be in [1, model.num_experts={model.num_experts}], got {model.top_k}"
        )
    _validate_continual(cfg)
    if cfg.exploration.eps_end > cfg.exploration.eps_init:
        raise ConfigError(
            "exploration: need 0 <= eps_end <= eps_init <= 1, got "
            f"eps_init={cfg.exploration.eps_init}, eps_end={cfg.exploration.eps_end}"
        )
    _check_reference_runs(cfg, names)
    return cfg


def _check_tasks(cfg: DictConfig) -> list[str]:
    """``env.tasks``'s mode names: parsed, none repeated, all of one dm_control domain."""
    tasks = task_descriptions(cfg)
    if not tasks:
        raise ConfigError("env.tasks must list at least one task, e.g. [cartpole-balance]")
    try:
        modes = [parse_mode(task) for task in tasks]
    except (ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"env.tasks: {err}") from None
    names = [mode.name for mode in modes]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        # compared by mode name: two spellings of one mode are one task
        raise ConfigError(
            f"env.tasks must not repeat a task (one pass, never revisited), got {names}; "
            f"repeated: {repeated}"
        )
    domains = sorted({mode.domain for mode in modes})
    if len(domains) > 1:
        # else the hidden-mode env refuses them at its construction, with a traceback
        raise ConfigError(
            f"env.tasks must all be tasks of one dm_control domain (one env, one observation "
            f"and action space), got the domains {domains} in {names}"
        )
    return names


def _check_reference_runs(cfg: DictConfig, names: list[str]) -> None:
    """Reads every ``eval.reference_runs`` file as the results will (``load_reference_curves``)."""
    for index, path in enumerate(cfg.eval.reference_runs):
        key = f"eval.reference_runs[{index}]={path!r}"
        try:
            ((task, (frames, _)),) = load_reference_curves([str(path)], []).items()
        except OSError as err:
            reason = err.strerror or type(err).__name__
        except json.JSONDecodeError as err:
            reason = f"not JSON ({err.msg}, line {err.lineno})"
        except KeyError as err:
            reason = f"no key {err} (a results.json holds tasks, curves and config)"
        except (IndexError, TypeError, ValueError, AttributeError) as err:
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        else:
            if frames.size:
                if task not in names:
                    logger.warning("%s is a run of %s, not one of env.tasks %s", key, task, names)
                continue
            reason = f"its curve of {task} holds no evaluation during that task"
        raise ConfigError(f"{key} must be a readable results.json of a single-task run: {reason}")


def _validate_continual(cfg: DictConfig) -> None:
    continual = cfg.continual
    memory = continual.memory_size
    if continual.reset_optimizer and cfg.compile.cudagraphs:
        raise ConfigError(
            "continual.reset_optimizer=true clears the optimizer state that compile.cudagraphs=true "
            "captured; use one or the other"
        )
    kind = replay_kind(cfg)
    if kind == "fine_tuning" and uses_mer(cfg.algo):
        raise ConfigError(
            f"continual.replay=fine_tuning empties the replay at each task change, but {cfg.algo} "
            "replays memories of past tasks: use reservoir (its default) or perfect_memory"
        )
    stream = stream_frames(cfg)
    if kind == "perfect_memory" and not uses_mer(cfg.algo) and cfg.optim.buffer_size < stream:
        raise ConfigError(
            f"continual.replay=perfect_memory keeps the whole stream ({stream} frames), but "
            f"optim.buffer_size={cfg.optim.buffer_size} is smaller; raise it to >= {stream}"
        )
    batch = cfg.optim.batch_size
    capacity_key = {"reservoir": "continual.memory_size", "fine_tuning": "optim.buffer_size"}
    if kind in capacity_key and memory_capacity(cfg) < batch:
        raise ConfigError(
            f"{capacity_key[kind]}={memory_capacity(cfg)} must be >= optim.batch_size={batch}: "
            f"the {kind} replay of {cfg.algo} samples batches of optim.batch_size from it"
        )
    if kind == "reservoir" and memory >= stream:
        logger.warning(
            "continual.memory_size=%d holds the whole stream (%d frames): the reservoir is a "
            "perfect memory",
            memory,
            stream,
        )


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


@dataclasses.dataclass
class Agent:
    """What the loop needs from an agent, whatever the algo."""

    policy: nn.Module  # collector policy (exploration)
    loss: LossModule
    selector: OptionSelector | None  # epsilon schedule of the policy over options
    networks: dict[str, nn.Module]  # for expert-usage logging


def _sac_actor(obs_dim: int, action_spec, hidden: int) -> ProbabilisticActor:
    action_dim = action_spec.shape[-1]
    net = nn.Sequential(
        MLP(
            in_features=obs_dim,
            out_features=2 * action_dim,
            num_cells=[hidden, hidden],
            activation_class=nn.ReLU,
        ),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0"),
    )
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return squashed_gaussian_actor(module, action_spec)


def _sac_qvalue(obs_dim: int, action_dim: int, hidden: int) -> TensorDictModule:
    net = MLP(
        in_features=obs_dim + action_dim,
        out_features=1,
        num_cells=[hidden, hidden],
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
    hidden = int(cfg.model.hidden)
    if not is_option_algo(cfg.algo):
        actor = _sac_actor(obs_dim, action_spec, hidden)
        qvalue = _sac_qvalue(obs_dim, action_spec.shape[-1], hidden)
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
        "annealing_num_steps": int(exploration.annealing_frames),
    }
    moe = {
        "num_experts": int(cfg.model.num_experts),
        "k": None if cfg.model.gate == "softmax" else int(cfg.model.top_k),
        "moe_kwargs": {"gate": str(cfg.model.gate)},
    }
    if cfg.modular:
        heads = make_modular_option_heads(
            obs_spec,
            action_spec,
            num_options,
            sharing=cfg.model.sharing,
            num_cells=hidden,
            expert_hidden=int(cfg.model.expert_hidden),
            **moe,
        )
        actor, termination, option_value = heads.actor, heads.termination, heads.option_value_critic
        intra = make_intra_option_critic(obs_spec, action_spec, num_options, num_cells=hidden)
        selector = OptionSelector(num_options, **selector_kwargs)
        policy = make_option_policy(actor, termination, option_value, selector, env=env)
    else:
        agent = make_option_agent(
            obs_spec,
            action_spec,
            num_options,
            actor_backbone="moe" if "moe" in cfg.algo else "per_option",
            num_cells=hidden,
            env=env,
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


def policy_compile_kwargs(cfg: DictConfig) -> dict | None:
    """``torch.compile`` kwargs for the collection and evaluation policy (``None``: eager)."""
    return compile_kwargs(bool(cfg.compile.compile), cfg.compile.compile_mode)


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
        import os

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
            policy,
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
            factories, policy, launcher=str(cfg.collector.launcher), sync=True, **common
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
    # compile.compile: the collector compiles its policy too (torchrl's compile_policy); at batch
    # 1 the compiled graph replaces tensordict's per-module bookkeeping (benchmarks/collect.py).
    compiled = policy_compile_kwargs(cfg)
    if workers == 1:
        return Collector(factories[0](), policy, compile_policy=compiled, **common, **devices)
    return MultiSyncCollector(factories, policy, compile_policy=compiled, **common, **devices)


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
