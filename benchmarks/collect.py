"""Collection speed: the option policy vs a SAC actor vs raw dm_control stepping (DESIGN.md §6).

Frames/s, one process, measured side by side (absolute numbers drift on shared machines):

* raw ``dm_control`` ``suite.load("cartpole", "balance")`` stepping with random actions;
* a TorchRL ``Collector`` running a SAC actor (``ProbabilisticActor`` + ``TanhNormal``, MLP
  ``depth`` x ``num_cells``) over ``DMControlEnv`` + ``CatTensors`` + ``DoubleToFloat``, and the
  same SAC actor over the option env (+ ``InitTracker`` + option primer), which isolates the
  policy cost;
* the same ``Collector`` running the option policy (termination head, option-value critic,
  ``OptionSelector``, MoE intra-option actor with ``num_options`` gates over ``K`` experts,
  top-``k``) over the option env;
* with ``--compile``, the option policy and the SAC actor compiled by the ``Collector``
  (``compile_policy=True``: ``torch.compile`` of the policy; the first batch, which compiles,
  is timed apart).

Usage::

    python benchmarks/collect.py            # 4 options, K=16, k=2, 256 cells, 3000 frames x 3
    python benchmarks/collect.py --quick    # short run
    python benchmarks/collect.py --compile  # also compiled
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from dm_control import suite  # noqa: E402
from tensordict.nn import NormalParamExtractor, TensorDictModule  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import (  # noqa: E402
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    SerialEnv,
    TransformedEnv,
)
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal  # noqa: E402

from torchrl_options.envs import make_option_env  # noqa: E402
from torchrl_options.modules import make_option_agent  # noqa: E402

# Process CPU time, not wall time: one thread, no waiting on I/O, so CPU time is the cost of
# a frame and is much less disturbed than wall time by other jobs on a shared machine.
clock = time.process_time
THREADS = 1


def raw_dm_control(frames: int, num_envs: int) -> float:
    envs = [suite.load("cartpole", "balance", task_kwargs={"random": i}) for i in range(num_envs)]
    spec = envs[0].action_spec()
    rng = np.random.default_rng(0)
    for env in envs:
        env.reset()
    steps = frames // num_envs
    start = clock()
    for _ in range(steps):
        for env in envs:
            if env.step(rng.uniform(spec.minimum, spec.maximum, spec.shape)).last():
                env.reset()
    return steps * num_envs / (clock() - start)


def sac_actor(
    observation_dim: int,
    action_spec,
    num_cells: int,
    depth: int,
) -> ProbabilisticActor:
    net = nn.Sequential(
        MLP(
            in_features=observation_dim,
            out_features=2 * action_spec.shape[-1],
            num_cells=num_cells,
            depth=depth,
            activation_class=nn.ReLU,
        ),
        NormalParamExtractor(),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=True,
    )


FIRST_BATCH_S: dict[str, float] = {}  # label -> wall seconds of the first (compiling) batch


def collector_fps(
    make_env,
    policy,
    frames: int,
    frames_per_batch: int,
    compile_policy: bool = False,
    label: str | None = None,
) -> float:
    collector = Collector(
        make_env(),  # a fresh env: shutdown() closes it
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        auto_register_policy_transforms=False,
        compile_policy=compile_policy or None,  # torchrl's own switch: torch.compile(policy)
    )
    it = iter(collector)
    started = time.perf_counter()
    next(it)  # warm-up batch (compiles a compiled policy)
    if label is not None and label not in FIRST_BATCH_S:
        FIRST_BATCH_S[label] = time.perf_counter() - started
    # Closing a batched env (previous runs' shutdown) raises torch's thread count by its
    # number of workers (torchrl BatchedEnvBase.close): restore it before timing.
    torch.set_num_threads(THREADS)
    done = 0
    start = clock()
    while done < frames:
        done += next(it).numel()
    elapsed = clock() - start
    collector.shutdown()
    return done / elapsed


def per_call_us(module, td, n: int = 300) -> float:
    """Best-of-5 CPU microseconds per call of ``module`` on a copy of ``td``."""
    for _ in range(20):
        module(td.copy())
    best = float("inf")
    for _ in range(5):
        start = clock()
        for _ in range(n):
            module(td.copy())
        best = min(best, (clock() - start) / n * 1e6)
    return best


def policy_breakdown(agent, sac, env) -> dict[str, float]:
    """CPU microseconds per call of each part of the option policy, at the env's batch size."""
    td = env.reset()
    for module in agent.policy.module[:3]:
        td = module(td)
    moe = agent.actor.module[0].module.backbone.moe
    obs, option = td["observation"], td["option"]
    return {
        "SAC actor": per_call_us(sac, td),
        "option policy": per_call_us(agent.policy, td),
        "  termination head": per_call_us(agent.termination, td),
        "  option-value critic": per_call_us(agent.option_value_critic, td),
        "  OptionSelector": per_call_us(agent.selector, td),
        "  intra-option actor": per_call_us(agent.actor, td),
        "    MixtureOfExperts": per_call_us(lambda _: moe(obs, option), td),
        "    MoE gate": per_call_us(
            lambda _: moe.gate(obs.reshape(-1, obs.shape[-1]), option.reshape(-1)), td
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--frames-per-batch", type=int, default=240)
    parser.add_argument("--num-envs", type=int, default=1, help=">1: SerialEnv of that many")
    parser.add_argument("--num-options", type=int, default=4)
    parser.add_argument("--num-experts", type=int, default=16)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--num-cells", type=int, default=256)
    parser.add_argument("--depth", type=int, default=2, help="SAC actor hidden layers")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repetitions, best kept")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="600 frames, 1 repeat")
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also run the option policy and the SAC actor compiled by the Collector",
    )
    args = parser.parse_args()
    if args.quick:
        args.frames, args.repeats = 600, 1
    global THREADS
    THREADS = args.threads
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    def base_env():
        if args.num_envs == 1:
            return DMControlEnv("cartpole", "balance")
        return SerialEnv(args.num_envs, lambda: DMControlEnv("cartpole", "balance"))

    def plain_env():
        return TransformedEnv(
            base_env(),
            Compose(
                CatTensors(in_keys=["position", "velocity"], out_key="observation"),
                DoubleToFloat(),
            ),
        )

    def option_env():
        return make_option_env(base_env(), args.num_options)

    specs = option_env()
    obs_dim = specs.observation_spec["observation"].shape[-1]
    action_spec = specs.action_spec[(0,) * (specs.action_spec.ndim - 1)]
    sac = sac_actor(obs_dim, action_spec, args.num_cells, args.depth)
    agent = make_option_agent(
        specs.observation_spec["observation"],
        action_spec,
        args.num_options,
        num_experts=args.num_experts,
        k=args.k,
        num_cells=args.num_cells,
        env=specs,
    )
    runs = {
        "raw dm_control": lambda: raw_dm_control(args.frames, args.num_envs),
        "SAC actor, plain env": lambda: collector_fps(
            plain_env, sac, args.frames, args.frames_per_batch
        ),
        "SAC actor, option env": lambda: collector_fps(
            option_env, sac, args.frames, args.frames_per_batch
        ),
        "option policy": lambda: collector_fps(
            option_env, agent.policy, args.frames, args.frames_per_batch
        ),
    }
    if args.compile:
        # The first compiled batch (the warm-up one) pays the compilation; timed apart.
        runs["SAC actor, compiled"] = lambda: collector_fps(
            plain_env, sac, args.frames, args.frames_per_batch, True, "SAC actor, compiled"
        )
        runs["option policy, compiled"] = lambda: collector_fps(
            option_env, agent.policy, args.frames, args.frames_per_batch, True,
            "option policy, compiled",
        )  # fmt: skip
    best = dict.fromkeys(runs, 0.0)
    per_repetition = []  # runs within one repetition are measured under the same load
    with torch.no_grad():
        for _ in range(args.repeats):  # interleaved so that machine load hits every run alike
            fps = {name: run() for name, run in runs.items()}
            per_repetition.append(fps)
            for name, value in fps.items():
                best[name] = max(best[name], value)
    print(
        f"cartpole/balance, {args.num_options} options, MoE K={args.num_experts} k={args.k}, "
        f"{args.num_cells} cells, {args.num_envs} env(s), {args.frames} frames x {args.repeats}, "
        f"threads={args.threads}, frames per CPU-second (best of repeats)"
    )
    for name, fps in best.items():
        print(f"  {name:<30s} {fps:9.0f} frames/s")
    option = best["option policy"]
    pair_ratios = [r["option policy"] / r["SAC actor, plain env"] for r in per_repetition]
    print(f"  option / SAC (plain env)  {option / best['SAC actor, plain env']:.2f}x")
    print(f"  option / SAC (option env) {option / best['SAC actor, option env']:.2f}x")
    print(
        f"  option / SAC per repetition {', '.join(f'{r:.2f}' for r in pair_ratios)}  "
        f"(median {float(np.median(pair_ratios)):.2f}x)"
    )
    if args.compile:
        print(
            f"  compiled option / compiled SAC {best['option policy, compiled'] / best['SAC actor, compiled']:.2f}x"
        )
        print(
            "  first (compiling) batch, wall s: "
            + ", ".join(f"{name} {seconds:.1f}" for name, seconds in FIRST_BATCH_S.items())
        )
    for name in best:
        if name.startswith("option policy, "):
            per_rep = [r[name] / r["option policy"] for r in per_repetition]
            print(
                f"  {name} / option policy  {best[name] / option:.2f}x   (per repetition "
                f"{', '.join(f'{r:.2f}' for r in per_rep)}; CPU us per frame "
                f"{1e6 / best[name] - 1e6 / option:+.0f})"
            )
    print(f"  option / raw dm_control   {option / best['raw dm_control']:.2f}x")
    print(
        f"  SAC    / raw dm_control   {best['SAC actor, plain env'] / best['raw dm_control']:.2f}x"
    )
    torch.set_num_threads(THREADS)  # closing the batched envs above raised it (see collector_fps)
    with torch.no_grad():
        breakdown = policy_breakdown(agent, sac, specs)
    print(f"policy call breakdown, CPU us per call at batch {args.num_envs}:")
    for name, us in breakdown.items():
        print(f"  {name:<24s} {us:7.0f}")


if __name__ == "__main__":
    main()
