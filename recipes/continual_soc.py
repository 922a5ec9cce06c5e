"""Continual hierarchical RL on hidden-mode dm_control tasks (*Sharing Skills in Continual Learning*).

Tasks arrive one after another on a continual schedule (one pass, never revisited); the agent is
evaluated on every task seen so far and on the next one. ``algo=`` picks the learner:

* ``sac`` — TorchRL's ``SACLoss``, plain fine-tuning (the baseline);
* ``sac_mer`` — SAC with Meta-Experience Replay over a reservoir memory;
* ``soc`` — Soft Option-Critic with dense per-option intra-option policies;
* ``soc_moe`` — SOC whose intra-option policies are one Mixture of Experts with a gate per option;
* ``soc_moe_mer`` — SOC + MoE + MER, the paper's method (the default).

``modular=true`` swaps the option heads for the modular option-critic network (paper §4.3).

Usage::

    python recipes/continual_soc.py                                # default: ~6 min on 2 CPU cores
    python recipes/continual_soc.py compile.compile=false          # eager (~9 min), no C++ compiler
    python recipes/continual_soc.py algo=sac seed=3
    python recipes/continual_soc.py --config-name benchmark        # the real comparison
    python recipes/continual_soc.py -m algo=sac,soc_moe_mer seed=0,1,2   # hydra multirun sweep
    python recipes/continual_soc.py run_dir=runs/x resume=true     # continue a killed run

Every run directory gets ``results.json`` (performance matrix, metrics, config, seed), PNG plots,
a CSV log, a W&B run (offline unless ``WANDB_API_KEY`` is set or ``logger.mode=online``) and
``checkpoint.pt``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering (before dm_control is imported)
# Launched jobs (hydra's submitit launcher, ray workers) unpickle this folder's modules.
os.environ["PYTHONPATH"] = os.pathsep.join(
    dict.fromkeys(  # this folder first, once
        p
        for p in (
            os.path.dirname(os.path.abspath(__file__)),
            *os.environ.get("PYTHONPATH", "").split(os.pathsep),
        )
        if p
    )
)

import json  # noqa: E402
import logging
import math
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
import tqdm
from continual_soc_schema import (
    ConfigError,
    compiles,
    composition_error_message,
    is_option_algo,
    memory_capacity,
    replay_kind,
    stream_frames,
    validate_config,
)
from continual_soc_utils import (
    RunLogger,
    buffer_fingerprint,
    check_resumable,
    checkpoint_config,
    clean_expert_usage,
    collector_checkpoint,
    evaluate,
    learner_device,
    load_replay_buffer_state,
    make_agent,
    make_collector,
    make_env,
    make_replay_buffer,
    make_target_updater,
    make_updater,
    method_label,
    package_versions,
    record_episode_video,
    rollout_policy,
    sequence_name,
    summary_table,
    task_names,
    train_scalars,
    write_json,
)
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf

from torchrl_options.checkpoint import (
    CheckpointError,
    get_rng_states,
    load_checkpoint,
    save_checkpoint,
    set_rng_states,
)
from torchrl_options.data import drop_non_finite
from torchrl_options.envs import (
    env_runtime_state,
    load_collector_runtime_state,
    load_env_runtime_state,
)
from torchrl_options.evaluation import (
    ContinualDiagnostics,
    continual_results,
    plot_expert_usage,
    plot_learning_curves,
    plot_performance_matrix,
)

log = logging.getLogger("continual_soc")


class TrainingDiverged(RuntimeError):
    """``optim.max_consecutive_skips`` updates in a row had a non-finite loss or gradient."""


def train(cfg: DictConfig, run_dir: Path) -> dict:
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / "checkpoint.pt"
    # the modes' own names (as the hidden-mode env gives them), also for physics-mode dicts
    tasks = task_names(cfg)
    frames_per_task = int(cfg.env.frames_per_task)
    total_frames = frames_per_task * len(tasks)
    device = learner_device(cfg)  # networks, loss, replay storage, collected batches
    # Small networks at batch 1-256: one thread is fastest, and never oversubscribes a small CPU.
    torch.set_num_threads(int(cfg.num_threads))
    torch.manual_seed(int(cfg.seed))
    np.random.seed(int(cfg.seed))

    # --- state that a checkpoint restores -------------------------------------------------
    state = {
        "frames": 0,
        "rows": {},
        "curves": {t: [] for t in tasks},
        # [frames, seconds in the training loop] of each evaluation point, across resumes
        "eval_wall_s": [],
        # training-loop seconds up to the checkpoint (a resume adds to it); both stay at their
        # defaults when a checkpoint from before them is resumed
        "loop_s": 0.0,
        "initial": None,
        "wandb_id": None,
        "next_eval": 0,
        "next_ckpt": int(cfg.checkpoint.interval_frames),
    }
    checkpoint = None
    if cfg.resume and ckpt_path.exists():
        checkpoint = load_checkpoint(ckpt_path)
        check_resumable(checkpoint, cfg, tasks, run_dir)  # the same tasks, the same config
        state.update(checkpoint["progress"])
        results_path = run_dir / "results.json"
        if state["frames"] >= total_frames and results_path.exists():
            log.info("resume=true: the run in %s is finished; nothing to do", run_dir)
            print(f"the run in {run_dir} is already finished ({state['frames']} frames)")
            return json.loads(results_path.read_text())
        log.info("resuming from %s at frame %d", ckpt_path, state["frames"])
    elif cfg.resume:
        log.warning("resume=true but no checkpoint in %s: starting from scratch", run_dir)

    eval_env = make_env(cfg, seed=int(cfg.seed) + 10_000)
    agent = make_agent(cfg, eval_env)
    buffer = make_replay_buffer(cfg)
    target_updater = make_target_updater(cfg, agent.loss)
    updater = make_updater(cfg, agent.loss, buffer, target_updater)
    # why the run forgot or transferred: options, experts and MER interference per task
    diagnostics = ContinualDiagnostics(
        tasks,
        int(cfg.model.num_options) if is_option_algo(cfg.algo) else None,
        task_boundaries=[i * frames_per_task for i in range(1, len(tasks))],
    )
    resume_info = {}
    if checkpoint is not None:
        agent.loss.load_state_dict(checkpoint["loss"])
        agent.policy.load_state_dict(checkpoint["policy"])
        updater.load_state_dict(checkpoint["updater"])
        load_replay_buffer_state(buffer, checkpoint["buffer"])  # onto the storage's device
        if "eval_env" in checkpoint:  # the eval episodes' initial states come from its streams
            load_env_runtime_state(eval_env, checkpoint["eval_env"])
        if "diagnostics" in checkpoint:  # checkpoints before the diagnostics have none
            diagnostics.load_state_dict(checkpoint["diagnostics"])
        resume_info = {
            "resumed_from_frames": state["frames"],
            "buffer_fingerprint_at_resume": buffer_fingerprint(buffer),
        }
    run_logger = RunLogger(cfg, run_dir, wandb_id=state["wandb_id"])
    state["wandb_id"] = run_logger.wandb_id

    # compile.compile: collection and evaluation run one CompiledPolicy (a graph per
    # exploration mode: random to collect, deterministic to evaluate)
    policy = rollout_policy(cfg, agent.policy)
    collector = make_collector(cfg, policy, start_frames=state["frames"], total_frames=total_frames)
    if checkpoint is not None:
        if "collector" in checkpoint:
            # the episode in progress, its physics and the envs' random streams: the resumed
            # run yields the batches the uninterrupted one would have (bit for bit on the CPU)
            load_collector_runtime_state(collector, checkpoint["collector"])
        else:
            log.info(
                "resume: the checkpoint has no collector state (multi-worker collectors keep "
                "it in their workers), so new episodes start from new random streams"
            )
        set_rng_states(checkpoint["rng"])  # last: building the collector and envs draws from it
    progress = tqdm.tqdm(
        total=total_frames,
        initial=state["frames"],
        desc=f"{cfg.algo}",
        unit="frame",
        file=sys.stderr,
    )

    def task_of(frames: int) -> int:
        return min(max(frames - 1, 0) // frames_per_task, len(tasks) - 1)

    def evaluation_point(frames: int) -> None:
        at_task_end = frames > 0 and frames % frames_per_task == 0
        seen = task_of(frames) + 1 if frames > 0 else 0
        names = tasks if (at_task_end or frames == 0) else tasks[: min(seen + 1, len(tasks))]
        returns = evaluate(policy, eval_env, cfg, names)
        for name, value in returns.items():
            state["curves"][name].append([frames, float(value)])
        state["eval_wall_s"].append([frames, loop_seconds()])
        if frames == 0:
            state["initial"] = returns
        if at_task_end:
            state["rows"][str(frames // frames_per_task - 1)] = returns
        run_logger.log_scalars({f"eval/{k}": v for k, v in returns.items()}, step=frames)
        log.info("frame %d eval %s", frames, {k: round(v, 1) for k, v in returns.items()})

    def task_change(next_task: int) -> None:
        """What ``continual.*`` does at a task change (Continual World's protocol)."""
        done = []
        if replay_kind(cfg) == "fine_tuning":
            buffer.empty()  # fine-tuning: the next task starts from an empty replay
            done.append("replay emptied")
        if cfg.continual.reset_optimizer:
            updater.reset_optimizer()
            done.append("optimizer state reset")
        if cfg.continual.reset_alpha and not cfg.loss.fixed_alpha:
            with torch.no_grad():
                agent.loss.log_alpha.fill_(math.log(float(cfg.loss.alpha_init)))
            done.append("alpha reset")
        if cfg.continual.reset_exploration:
            agent.selector.reset_eps()  # the schema allows it for option algos only
            done.append("option epsilon reset")
        log.info("task change to %s: %s", tasks[next_task], ", ".join(done) or "nothing reset")

    loop_s_before = state["loop_s"]  # this run's training-loop seconds before a resume
    started = None  # the training loop's start, in this process

    def loop_seconds() -> float:
        """Seconds in the training loop so far, those before a resume included (evaluations
        and checkpoints count: they are part of a run's cost)."""
        return loop_s_before + (0.0 if started is None else time.time() - started)

    if state["frames"] == 0 and state["initial"] is None:
        evaluation_point(0)
        state["next_eval"] = int(cfg.eval.interval_frames)

    started = time.time()
    for data in collector:
        frames_in_batch = data.numel()
        state["frames"] += frames_in_batch
        frames = state["frames"]
        flat, bad_keys = drop_non_finite(data.reshape(-1))  # never into a buffer or an update
        if bad_keys:
            if not state.get("non_finite_transitions"):  # the first time only
                log.warning("dropped transitions with non-finite values in %s", bad_keys)
            state["non_finite_transitions"] = state.get("non_finite_transitions", 0) + (
                frames_in_batch - flat.shape[0]
            )
        logs = []
        if flat.shape[0]:
            # the updater writes flat to its buffer (plain: before its updates; MER: after them)
            learning = frames >= int(cfg.optim.init_random_frames)
            num_updates = int(cfg.optim.updates_per_batch) if learning else 0
            for out in updater.updates(flat, num_updates):  # the targets move inside
                logs.append(out)
                if float(out["update_skipped"]):  # non-finite: not applied
                    state["skipped_updates"] = state.get("skipped_updates", 0) + 1
                    state["consecutive_skips"] = state.get("consecutive_skips", 0) + 1
                    if state["consecutive_skips"] >= int(cfg.optim.max_consecutive_skips):
                        progress.close()  # the error line starts a line of its own
                        raise TrainingDiverged(
                            f"{state['consecutive_skips']} consecutive updates had a non-finite loss or "
                            f"gradient at frame {frames} and were skipped; the last good "
                            f"checkpoint is {ckpt_path if ckpt_path.exists() else 'not written yet'}"
                        )
                else:
                    state["consecutive_skips"] = 0
        if agent.selector is not None:
            agent.selector.step(frames_in_batch)
        collector.update_policy_weights_()
        progress.update(frames_in_batch)

        scalars = train_scalars(  # train/* and experts/*
            data, flat, logs, agent, state, task_of(frames), int(cfg.model.num_options), device
        )
        if agent.selector is not None and flat.shape[0]:
            diagnostics.record_options(task_of(frames), flat["option"])
        if logs and "grad_cosine" in logs[0]:  # MER algos; NaN while the memory is empty
            diagnostics.record_grad_cosine(
                frames, torch.stack([e["grad_cosine"].float().cpu() for e in logs]).nanmean()
            )
        run_logger.log_scalars(scalars, step=frames)

        at_task_end = frames % frames_per_task == 0
        if at_task_end and flat.shape[0] and is_option_algo(cfg.algo):
            # this task's newest states: a MER reservoir mixes every task seen
            usage = clean_expert_usage(agent, flat, int(cfg.model.num_options))
            if usage:  # plain soc has no MoE layer
                diagnostics.record_expert_usage(task_of(frames), usage)
        if frames >= state["next_eval"] or at_task_end:
            evaluation_point(frames)
            while state["next_eval"] <= frames:
                state["next_eval"] += int(cfg.eval.interval_frames)
        if at_task_end and frames < total_frames:
            task_change(frames // frames_per_task)  # before the checkpoint: resume sees it done
        if frames >= state["next_ckpt"] or frames == total_frames:
            state["loop_s"] = loop_seconds()
            save_checkpoint(
                ckpt_path,
                {
                    "progress": state,
                    "loss": agent.loss.state_dict(),
                    "policy": agent.policy.state_dict(),
                    "updater": updater.state_dict(),
                    "buffer": buffer.state_dict(),
                    "rng": get_rng_states(),
                    "eval_env": env_runtime_state(eval_env),
                    **collector_checkpoint(collector),
                    "diagnostics": diagnostics.state_dict(),
                    "config": checkpoint_config(cfg),  # compile.compile=auto resolved
                },
            )
            while state["next_ckpt"] <= frames:
                state["next_ckpt"] += int(cfg.checkpoint.interval_frames)
    collector.shutdown()
    progress.close()

    results = finish(
        cfg,
        run_dir,
        agent,
        eval_env,
        buffer,
        state,
        run_logger,
        time.time() - started,
        diagnostics,
    )
    results.update(resume_info)
    write_json(run_dir / "results.json", results)
    run_logger.finish()
    return results


def finish(
    cfg,
    run_dir: Path,
    agent,
    eval_env,
    buffer,
    state,
    run_logger: RunLogger,
    wall_time: float,
    diagnostics: ContinualDiagnostics,
) -> dict:
    """Performance matrix, continual metrics, plots, summary table."""
    tasks = task_names(cfg)
    evaluations = [state["rows"][str(i)] for i in range(len(tasks))]
    results = continual_results(
        evaluations,
        tasks,
        curves=state["curves"],
        initial=state["initial"],
        frames_per_task=int(cfg.env.frames_per_task),
        episode_steps=int(cfg.env.max_episode_steps),
        frame_skip=int(cfg.env.frame_skip),
        reference_paths=list(cfg.eval.reference_paths),
    )
    step = state["frames"]
    memory = memory_capacity(cfg)
    if replay_kind(cfg) == "fine_tuning":  # emptied at each task change: the last task's frames
        memory = min(memory, int(cfg.env.frames_per_task))
    matrix_png = plot_performance_matrix(
        np.asarray(results["R"]), tasks, run_dir / "performance_matrix.png"
    )
    curves_png = plot_learning_curves(
        {t: (np.asarray(c)[:, 0], np.asarray(c)[:, 1]) for t, c in state["curves"].items() if c},
        run_dir / "learning_curves.png",
        task_boundaries=[i * int(cfg.env.frames_per_task) for i in range(1, len(tasks))],
        title=f"{cfg.algo}: evaluation return per task",
    )
    run_logger.log_image("plots/performance_matrix", matrix_png, step)
    run_logger.log_image("plots/learning_curves", curves_png, step)
    usage_png = None
    if len(buffer) and is_option_algo(cfg.algo):
        usage_png = plot_expert_usage(
            clean_expert_usage(agent, buffer[: min(len(buffer), 2048)], int(cfg.model.num_options)),
            run_dir / "expert_usage.png",
            "expert usage per option",
        )
        if usage_png is not None:
            run_logger.log_image("plots/expert_usage", usage_png, step)
    diagnostic_pngs = diagnostics.plot(run_dir)
    for png in diagnostic_pngs:
        run_logger.log_image(f"diagnostics/{png.stem}", png, step)
    if cfg.eval.video:
        for task in tasks:
            try:
                video = record_episode_video(
                    agent.policy, eval_env, task, int(cfg.env.max_episode_steps)
                )
            except Exception as err:  # no offscreen GL context on this machine
                log.warning("eval video for %s skipped: %s", task, err)
                continue
            run_logger.log_video(f"video/{task}", video, step)
    metrics = results["metrics"]
    run_logger.log_scalars(
        {f"final/{k}": v for k, v in metrics.items() if v is not None}, step=step
    )
    table = summary_table(tasks, np.asarray(results["R_raw"]), metrics)
    compiled = compiles(cfg)
    print(
        f"\n{cfg.algo}{' (modular)' if cfg.modular else ''} — {len(tasks)} tasks, {step} frames, {wall_time:.0f} s {'compiled' if compiled else 'eager'}\n{table}\n"
    )
    results.update(
        {
            "algo": cfg.algo,
            "method": method_label(cfg),
            "sequence": sequence_name(cfg),
            "compiled": compiled,  # compile.compile with auto resolved
            "continual": {
                "replay": replay_kind(cfg),
                "memory_size": memory,  # transitions replayable at the end of the stream
                "memory_fraction": memory / stream_frames(cfg),
                "reset_optimizer": bool(cfg.continual.reset_optimizer),
                "reset_alpha": bool(cfg.continual.reset_alpha),
                "reset_exploration": bool(cfg.continual.reset_exploration),
            },
            "seed": int(cfg.seed),
            "tasks": tasks,
            "frames": step,
            "wall_time_s": wall_time,
            # [frames, training-loop seconds] of each evaluation point (resumes included)
            "eval_wall_s": state["eval_wall_s"],
            "config": OmegaConf.to_container(cfg, resolve=True),
            # physics and learning both depend on these: a seed replays only on the same ones
            "versions": package_versions(),
            "plots": [
                str(p.name)
                for p in (matrix_png, curves_png, usage_png, *diagnostic_pngs)
                if p is not None
            ],
            "diagnostics": diagnostics.to_dict(),
            "wandb_id": state["wandb_id"],
        }
    )
    return results


@hydra.main(version_base="1.3", config_path="config", config_name="continual_soc")
def main(cfg: DictConfig) -> None:
    try:
        cfg = validate_config(cfg)  # typed by continual_soc_schema; reads the reference runs
        if compiles(cfg):
            # hydra's basic launcher runs a multirun's jobs one after another in this process,
            # each compiling new modules on the same code: dynamo would keep every job's graphs
            # (one more loss graph per job, measured) until its recompile limit (8) left the
            # later jobs eager. Inductor's FX-graph cache on disk still serves every job.
            torch._dynamo.reset()
        train(cfg, Path(cfg.run_dir))  # raises ConfigError on a checkpoint of other tasks
    except ConfigError as err:
        # One line and exit code 2, like a command-line usage error.
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except (TrainingDiverged, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)


def cli() -> None:
    """``main()``, with hydra's own config errors as one ``error:`` line and exit code 2 too.

    Hydra composes the config before ``main`` runs; an unknown key without ``+``,
    ``sequence=nope`` or an override it cannot parse would print several lines and exit 1.
    With ``HYDRA_FULL_ERROR`` set, hydra raises them instead: caught here. (So other errors
    show Python's full traceback; a user's own ``HYDRA_FULL_ERROR`` is left alone.)
    """
    if "HYDRA_FULL_ERROR" in os.environ:
        main()
        return
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        main()
    except HydraException as err:
        print(f"error: {composition_error_message(err)}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    cli()
