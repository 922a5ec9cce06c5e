"""Per-step overhead of hidden modes (``HiddenModeTransform``) over TorchRL's bare ``DMControlEnv``.

Goal (issues 5, 16): ratio <= 1.10. Both envs run the same dm_control task and the same
deterministic action sequence through ``env.rollout`` (auto-reset on), interleaved in one
process over several repeats, timed in process CPU time; the ratio of the minimum times
(robust to load from other processes) and the median of the per-repeat ratios are printed.

Rows, each against its reference measured in the same repeats:

- ``TransformedEnv()``: ``TransformedEnv(DMControlEnv, Compose())``, no transform at all: the
  cost of TorchRL's ``TransformedEnv`` layer itself, which any appended transform pays;
- ``switch@reset``: ``TransformedEnv(DMControlEnv, HiddenModeTransform(...))``, 3 modes (task +
  physics), switching at episode boundaries (default);
- ``no mode key``: as ``switch@reset`` with ``mode_key=None`` (the mode is not written);
- ``switch@step``: 3 physics modes, a draw from X after every step with probability 0.1;
- ``reward mode``: a reward computed from the physics (``cartpole-balance_left``);
- ``stack``: ``make_hidden_mode_env`` (DMControlEnv + HiddenModeTransform + CatTensors,
  DoubleToFloat, InitTracker, StepCounter, one TransformedEnv) against the same stack over
  ``DMControlEnv`` (``make_dm_control_env``): what hidden modes cost in a training env.

The single-transform rows are printed against the bare ``DMControlEnv`` and (last column)
against ``TransformedEnv()``, which isolates the transform's own cost.

Run: ``python benchmarks/env_overhead.py [--quick] [--steps N] [--repeats R]``.
"""

from __future__ import annotations

import logging
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from _common import make_parser, round_ratios, seconds_per_call, set_threads  # noqa: E402
from torchrl.envs import Compose, DMControlEnv, TransformedEnv  # noqa: E402

from torchrl_options.envs import (  # noqa: E402
    HiddenModeTransform,
    make_dm_control_env,
    make_hidden_mode_env,
)

logger = logging.getLogger(__name__)

LOW_G = {"base": "cartpole-balance", "gravity": [0, 0, -4.9], "name": "low-g"}
HEAVY = {"base": "cartpole-balance", "body_mass_scale": 2.0, "name": "heavy"}
TASKS = ["cartpole-balance", "cartpole-swingup", LOW_G]


def _hidden(modes, **kwargs):
    env = TransformedEnv(DMControlEnv("cartpole", "balance"), HiddenModeTransform(modes, **kwargs))
    env.set_seed(0)
    return env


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
    rollout = seconds_per_call(
        lambda: env.rollout(steps, policy, break_when_any_done=False), clock=time.process_time
    )
    return rollout / steps


def main() -> None:
    parser = make_parser(__doc__, quick="short run (600 steps, 3 repeats)", threads=False)
    parser.add_argument("--steps", type=int, default=3000, help="steps per timed rollout")
    parser.add_argument("--repeats", type=int, default=9, help="interleaved repeats")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s", force=True)
    if args.quick:
        args.steps, args.repeats = 600, 3
    set_threads(1, seed=None)

    bare = DMControlEnv("cartpole", "balance")
    no_op = TransformedEnv(DMControlEnv("cartpole", "balance"), Compose())
    # name: (reference, env, wrapper reference of the single-transform rows)
    variants = {
        "TransformedEnv()": (bare, no_op, None),
        "switch@reset": (bare, _hidden(TASKS), no_op),
        "no mode key": (bare, _hidden(TASKS, mode_key=None), no_op),
        "switch@step": (
            bare,
            _hidden(["cartpole-balance", LOW_G, HEAVY], step_switch_prob=0.1),
            no_op,
        ),
        "reward mode": (bare, _hidden(["cartpole-balance_left"]), no_op),
        "stack": (
            make_dm_control_env("cartpole", "balance", seed=0),
            make_hidden_mode_env(TASKS, seed=0),
            None,
        ),
    }
    # Warm-up (first calls build caches / validate specs).
    for env in {
        id(e): e for variant in variants.values() for e in variant if e is not None
    }.values():
        _time_rollout(env, 100)

    logger.info(
        "cartpole-balance, %d steps x %d repeats, 1 thread, CPU time", args.steps, args.repeats
    )
    # On a shared machine the minimum over repeats estimates the intrinsic cost best;
    # the median of per-repeat ratios is printed too.
    logger.info(
        f"{'variant':<17} {'ref us/step':>12} {'env us/step':>12} "
        f"{'ratio(min)':>11} {'ratio(median)':>14} {'vs TransformedEnv()':>20}"
    )
    for name, (reference, env, wrapper) in variants.items():
        ref_times, env_times, wrap_times = [], [], []
        for _ in range(args.repeats):
            ref_times.append(_time_rollout(reference, args.steps))
            env_times.append(_time_rollout(env, args.steps))
            if wrapper is not None:
                wrap_times.append(_time_rollout(wrapper, args.steps))
        ratios = round_ratios(env_times, ref_times)
        vs_wrapper = f"{min(env_times) / min(wrap_times):20.3f}" if wrap_times else f"{'':>20}"
        logger.info(
            f"{name:<17} {1e6 * min(ref_times):12.1f} {1e6 * min(env_times):12.1f} "
            f"{min(env_times) / min(ref_times):11.3f} {statistics.median(ratios):14.3f} {vs_wrapper}"
        )
    logger.info(
        "goal: ratio <= 1.10 (stack: against the same stack without modes; single-transform "
        "rows: last column, TorchRL's TransformedEnv layer being the TransformedEnv() row)"
    )


if __name__ == "__main__":
    main()
