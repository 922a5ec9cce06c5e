"""Per-step overhead of the hidden-mode env over TorchRL's bare ``DMControlEnv``.

Goal (issue 5): ratio <= 1.10. Both envs run the same dm_control task and the same
deterministic action sequence through ``env.rollout`` (auto-reset on), interleaved in one
process over several repeats, timed in process CPU time; the ratio of the minimum times
(robust to load from other processes) and the median of the per-repeat ratios are printed.

Variants measured against the bare env:

- ``switch@reset``: 3 modes (task + physics), switching at episode boundaries (default);
- ``no mode key``: as ``switch@reset`` with ``mode_key=None`` (the mode is not written);
- ``switch@step``: 3 physics modes, a draw from X after every step with probability 0.1;
- ``reward mode``: a reward computed from the physics (``cartpole-balance_left``);
- ``stack``: the full builder stack (CatTensors, DoubleToFloat, InitTracker, StepCounter)
  of ``make_hidden_mode_env`` against the same stack over ``DMControlEnv``.

Run: ``python benchmarks/env_overhead.py [--quick] [--steps N] [--repeats R]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from torchrl.envs import DMControlEnv  # noqa: E402

from torchrl_options.envs import (  # noqa: E402
    HiddenModeDMControlEnv,
    make_dm_control_env,
    make_hidden_mode_env,
)

LOW_G = {"base": "cartpole-balance", "gravity": [0, 0, -4.9], "name": "low-g"}
HEAVY = {"base": "cartpole-balance", "body_mass_scale": 2.0, "name": "heavy"}


def _constant_policy(env):
    # Fixed, cheap, deterministic action: both envs do identical work per step.
    action = env.action_spec.zero() + 0.1

    def policy(td):
        return td.set("action", action.clone())

    return policy


def _time_rollout(env, steps: int) -> float:
    policy = _constant_policy(env)
    # CPU time of this process: on a shared 2-core machine, wall time mostly measures
    # how long the scheduler gave the core to someone else.
    start = time.process_time()
    env.rollout(steps, policy, break_when_any_done=False)
    return (time.process_time() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="steps per timed rollout")
    parser.add_argument("--repeats", type=int, default=9, help="interleaved repeats")
    parser.add_argument("--quick", action="store_true", help="short run (600 steps, 3 repeats)")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.repeats = 600, 3
    torch.set_num_threads(1)

    bare = DMControlEnv("cartpole", "balance")
    variants = {
        "switch@reset": (
            bare,
            HiddenModeDMControlEnv(["cartpole-balance", "cartpole-swingup", LOW_G], seed=0),
        ),
        "no mode key": (
            bare,
            HiddenModeDMControlEnv(
                ["cartpole-balance", "cartpole-swingup", LOW_G], mode_key=None, seed=0
            ),
        ),
        "switch@step": (
            bare,
            HiddenModeDMControlEnv(
                ["cartpole-balance", LOW_G, HEAVY], step_switch_prob=0.1, seed=0
            ),
        ),
        "reward mode": (
            bare,
            HiddenModeDMControlEnv(["cartpole-balance_left"], seed=0),
        ),
        "stack": (
            make_dm_control_env("cartpole", "balance", seed=0),
            make_hidden_mode_env(["cartpole-balance", "cartpole-swingup", LOW_G], seed=0),
        ),
    }
    # Warm-up (first calls build caches / validate specs).
    for reference, env in variants.values():
        _time_rollout(reference, 100)
        _time_rollout(env, 100)

    print(f"cartpole-balance, {args.steps} steps x {args.repeats} repeats, 1 thread, CPU time")
    # On a shared machine the minimum over repeats estimates the intrinsic cost best;
    # the median of per-repeat ratios is printed too.
    print(
        f"{'variant':<14} {'bare us/step':>13} {'mode us/step':>13} "
        f"{'ratio(min)':>11} {'ratio(median)':>14}"
    )
    for name, (reference, env) in variants.items():
        ratios, ref_times, env_times = [], [], []
        for _ in range(args.repeats):
            t_ref = _time_rollout(reference, args.steps)
            t_env = _time_rollout(env, args.steps)
            ref_times.append(t_ref)
            env_times.append(t_env)
            ratios.append(t_env / t_ref)
        print(
            f"{name:<14} {1e6 * min(ref_times):13.1f} {1e6 * min(env_times):13.1f} "
            f"{min(env_times) / min(ref_times):11.3f} {statistics.median(ratios):14.3f}"
        )
    print("goal: ratio <= 1.10")


if __name__ == "__main__":
    main()
