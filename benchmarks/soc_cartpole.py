"""Learning benchmark: SOC (2 options) against TorchRL's SACLoss on dm_control cartpole-balance.

Same budget for both (30k frames, one update per frame after a 1k-frame warm-up, batch 256,
Adam 1e-3, gamma 0.99, polyak tau 0.01 -- the DMC settings of SAC-AE/DrQ; ``--lr``/``--tau``
change both agents alike --, 256 x 2 networks, auto-tuned alpha), same seed, one
process. Prints the evaluation return (deterministic policy, 1000-step episodes) during
training and at the end. Goal (issue 4): SOC average evaluation return >= 800.

SOC runs in ``torchrl_options.envs.make_option_env`` (CatTensors, DoubleToFloat, InitTracker
and the ``option`` TensorDictPrimer) with the option modules of ``torchrl_options.modules``:
per-option dense actors, MLP critic/termination heads and the epsilon-greedy call-and-return
``OptionSelector``, whose live ``eps`` the loss reads.

    python benchmarks/soc_cartpole.py                   # both agents, 30k frames each
    python benchmarks/soc_cartpole.py --agents soc      # one agent
    python benchmarks/soc_cartpole.py --quick           # 3k frames, a wiring check
"""

from __future__ import annotations

import os
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from _common import make_parser, sac_actor, sac_qvalue, set_threads  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import LazyTensorStorage, ReplayBuffer  # noqa: E402
from torchrl.envs import CatTensors, Compose, DMControlEnv, DoubleToFloat, RewardSum, TransformedEnv  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.objectives import SACLoss, SoftUpdate  # noqa: E402

from torchrl_options.envs import make_option_env  # noqa: E402
from torchrl_options.modules import (  # noqa: E402
    OptionSelector,
    make_intra_option_actor,
    make_intra_option_critic,
    make_option_policy,
    make_option_value_critic,
    make_termination_head,
)
from torchrl_options.objectives import SoftOptionCriticLoss  # noqa: E402

warnings.filterwarnings("ignore", category=UserWarning)


def make_base_env(seed: int) -> DMControlEnv:
    env = DMControlEnv("cartpole", "balance")
    env.set_seed(seed)
    return env


def make_sac_env(seed: int) -> TransformedEnv:
    transforms = Compose(
        CatTensors(["position", "velocity"], "observation"), DoubleToFloat(), RewardSum()
    )
    return TransformedEnv(make_base_env(seed), transforms)


def make_soc_env(seed: int, num_options: int = 2) -> TransformedEnv:
    env = make_option_env(make_base_env(seed), num_options)
    env.append_transform(RewardSum())
    return env


def build_sac(seed: int, width: int):
    env = make_sac_env(seed)
    n_obs, spec = env.observation_spec["observation"].shape[-1], env.action_spec
    actor = sac_actor(n_obs, spec, num_cells=width, depth=2, spec_bounds=True)
    qvalue = sac_qvalue(n_obs, spec.shape[-1], num_cells=width, depth=2)
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2")
    loss.make_value_estimator(gamma=0.99)
    return env, actor, loss, lambda frames: None, make_sac_env(seed + 1000)


def build_soc(seed: int, width: int, num_options: int = 2):
    env = make_soc_env(seed, num_options)
    obs_spec, spec = env.observation_spec["observation"], env.action_spec
    actor = make_intra_option_actor(
        obs_spec, spec, num_options, backbone="per_option", depth=2, num_cells=width
    )
    heads = {"num_cells": width, "depth": 2}
    termination = make_termination_head(obs_spec, num_options, **heads)
    option_value = make_option_value_critic(obs_spec, num_options, **heads)
    intra = make_intra_option_critic(obs_spec, spec, num_options, **heads)
    selector = OptionSelector(num_options, eps_init=1.0, eps_end=0.05, annealing_num_steps=10_000)
    policy = make_option_policy(actor, termination, option_value, selector, env=env)
    loss = SoftOptionCriticLoss(
        actor, intra, option_value, termination, num_options=num_options, epsilon=selector
    )
    loss.make_value_estimator(gamma=0.99)
    return env, policy, loss, selector.step, make_soc_env(seed + 1000, num_options)


@torch.no_grad()
def evaluate(env, policy, episodes: int) -> float:
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(1000, policy, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum().item())
    return sum(returns) / len(returns)


def train(name: str, builder, args) -> dict:
    torch.manual_seed(args.seed)
    env, policy, loss, on_frames, eval_env = builder(args.seed, args.width)
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)
    updater = SoftUpdate(loss, tau=args.tau)
    buffer = ReplayBuffer(storage=LazyTensorStorage(args.frames), batch_size=args.batch)
    collector = Collector(
        env, policy, frames_per_batch=args.frames_per_batch, total_frames=args.frames
    )
    frames, updates, start, curve, train_return = 0, 0, time.perf_counter(), [], float("nan")
    next_eval = args.eval_every
    for data in collector:
        data = data.reshape(-1)
        frames += data.numel()
        on_frames(data.numel())
        done = data["next", "done"].squeeze(-1)
        if done.any():
            train_return = data["next", "episode_reward"][done].mean().item()
        buffer.extend(data.exclude("collector"))
        if frames >= args.warmup:
            for _ in range(data.numel()):
                out = loss(buffer.sample())
                optim.zero_grad(set_to_none=True)
                sum(v for k, v in out.items() if k.startswith("loss_")).backward()
                optim.step()
                updater.step()
                updates += 1
        if frames >= next_eval or frames >= args.frames:
            score = evaluate(eval_env, policy, args.eval_episodes)
            curve.append((frames, score))
            extra = ""
            if name == "SOC":
                extra = f" eps={float(out['epsilon']):.2f} beta={float(out['termination_prob_mean']):.2f} options_used={data['option'].unique().tolist()}"
            print(
                f"[{name}] frames={frames} updates={updates} eval_return={score:.1f} train_return={train_return:.1f} alpha={float(out['alpha']):.3f}{extra} ({time.perf_counter() - start:.0f}s)",
                flush=True,
            )
            next_eval += args.eval_every
    collector.shutdown()
    final = evaluate(eval_env, policy, args.final_episodes)
    print(
        f"[{name}] FINAL average eval return over {args.final_episodes} episodes: {final:.1f} ({time.perf_counter() - start:.0f}s)",
        flush=True,
    )
    return {"final": final, "curve": curve}


def main() -> None:
    parser = make_parser(__doc__, quick="3k frames, 1 eval episode")
    parser.add_argument("--agents", nargs="+", default=["soc", "sac"], choices=["soc", "sac"])
    parser.add_argument("--frames", type=int, default=30_000)
    parser.add_argument("--frames-per-batch", type=int, default=250)
    parser.add_argument("--warmup", type=int, default=1_000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--tau", type=float, default=0.01, help="polyak rate of the target critics")
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--eval-every", type=int, default=5_000)
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--final-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.quick:
        args.frames, args.warmup, args.eval_every, args.eval_episodes, args.final_episodes = (
            3_000,
            500,
            1_500,
            1,
            1,
        )
    set_threads(args.threads, seed=None)  # each agent is seeded by train()
    builders = {"soc": ("SOC", build_soc), "sac": ("SAC", build_sac)}
    results = {builders[a][0]: train(*builders[a], args) for a in args.agents}
    print(
        " | ".join(f"{name}: {r['final']:.1f}" for name, r in results.items()), "(goal: SOC >= 800)"
    )


if __name__ == "__main__":
    main()
