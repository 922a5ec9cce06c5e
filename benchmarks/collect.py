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
  (``compile_policy=True``: ``torch.compile`` of the policy), and the option policy as the
  recipe compiles it (``CompiledPolicy``: compiled on its ``in_keys`` only, inductor's C++
  wrapper on a CPU) and the same with inductor's Python wrapper (``cpp_wrapper=False``); the
  first batch, which compiles, is timed apart.

Usage::

    python benchmarks/collect.py            # 4 options, K=16, k=2, 256 cells, 3000 frames x 3
    python benchmarks/collect.py --quick    # short run
    python benchmarks/collect.py --compile  # also compiled
"""

from __future__ import annotations

import functools
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import (  # noqa: E402
    format_ratios,
    make_parser,
    round_ratios,
    sac_actor,
    seconds_per_call,
    set_threads,
)
from dm_control import suite  # noqa: E402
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

from torchrl_options.envs import make_option_env  # noqa: E402
from torchrl_options.modules import CompiledPolicy, make_option_agent  # noqa: E402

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

    def call():
        return module(td.copy())

    seconds_per_call(call, 20)  # warm-up
    return min(seconds_per_call(call, n, clock=clock) for _ in range(5)) * 1e6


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
    parser = make_parser(__doc__, quick="600 frames, 1 repeat")
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--frames-per-batch", type=int, default=240)
    parser.add_argument("--num-envs", type=int, default=1, help=">1: SerialEnv of that many")
    parser.add_argument("--num-options", type=int, default=4)
    parser.add_argument("--num-experts", type=int, default=16)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--num-cells", type=int, default=256)
    parser.add_argument("--depth", type=int, default=2, help="SAC actor hidden layers")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repetitions, best kept")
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
    set_threads(args.threads)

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
    sac = sac_actor(
        obs_dim,
        action_spec,
        num_cells=args.num_cells,
        depth=args.depth,
        activation_class=nn.ReLU,
        spec_bounds=True,
    )
    agent = make_option_agent(
        specs.observation_spec["observation"],
        action_spec,
        args.num_options,
        num_experts=args.num_experts,
        k=args.k,
        num_cells=args.num_cells,
        env=specs,
    )
    collected = [  # (label, env, policy, compiled by the Collector, compiled at all)
        ("SAC actor, plain env", plain_env, sac, False, False),
        ("SAC actor, option env", option_env, sac, False, False),
        ("option policy", option_env, agent.policy, False, False),
    ]
    if args.compile:  # the first compiled batch (the warm-up one) pays the compilation: timed apart
        collected += [
            ("SAC actor, compiled", plain_env, sac, True, True),
            ("option policy, compiled", option_env, agent.policy, True, True),
            (
                "option policy, CompiledPolicy",
                option_env,
                CompiledPolicy(agent.policy),
                False,
                True,
            ),
            (
                "option policy, CompiledPolicy, Python wrapper",
                option_env,
                CompiledPolicy(agent.policy, compile={"options": {"cpp_wrapper": False}}),
                False,
                True,
            ),
        ]
    runs = {"raw dm_control": lambda: raw_dm_control(args.frames, args.num_envs)}
    for label, make_env, policy, by_collector, compiled in collected:
        runs[label] = functools.partial(
            collector_fps,
            make_env,
            policy,
            args.frames,
            args.frames_per_batch,
            by_collector,
            label if compiled else None,
        )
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
        print(f"  {name:<46s} {fps:9.0f} frames/s")
    option = best["option policy"]
    pair_ratios = round_ratios(
        [r["option policy"] for r in per_repetition],
        [r["SAC actor, plain env"] for r in per_repetition],
    )
    print(f"  option / SAC (plain env)  {option / best['SAC actor, plain env']:.2f}x")
    print(f"  option / SAC (option env) {option / best['SAC actor, option env']:.2f}x")
    print(
        f"  option / SAC per repetition {format_ratios(pair_ratios)}  "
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
            per_rep = round_ratios(
                [r[name] for r in per_repetition], [r["option policy"] for r in per_repetition]
            )
            print(
                f"  {name} / option policy  {best[name] / option:.2f}x   (per repetition "
                f"{format_ratios(per_rep)}; CPU us per frame vs eager "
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
