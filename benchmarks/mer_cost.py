"""Cost of one MER meta-update per incoming batch against one plain update (TorchRL SACLoss).

Plain update = SACLoss forward + backward + Adam step on one batch. MER runs s inner batches
of k minibatches (the current one + k-1 sampled from a reservoir buffer), so its cost should
be close to s*k plain updates plus the sampling and Reptile bookkeeping; the eq. 18 mode adds
double backward. All timings are taken side by side in one process and printed as ratios.

    python benchmarks/mer_cost.py            # full
    python benchmarks/mer_cost.py --quick    # a few seconds
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss

from torchrl_options.data import ReservoirWriter
from torchrl_options.objectives import MetaExperienceReplay

warnings.filterwarnings("ignore", message="No target network updater")

OBS, ACT = 5, 1  # cartpole-balance sizes


def make_loss(width: int) -> SACLoss:
    spec = Bounded(-1.0, 1.0, (ACT,))
    actor = ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(MLP(OBS, 2 * ACT, num_cells=[width, width]), NormalParamExtractor()),
            ["observation"],
            ["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    qvalue = ValueOperator(MLP(OBS + ACT, 1, num_cells=[width, width]), ["observation", "action"])
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, action_spec=spec)
    loss.make_value_estimator(gamma=0.99)
    return loss


def make_batch(n: int) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(n, OBS),
            "action": torch.rand(n, ACT) * 2 - 1,
            "next": {
                "observation": torch.randn(n, OBS),
                "reward": torch.randn(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def time_per_call(fn, iters: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - start) / iters


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--buffer", type=int, default=10_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="few iterations")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    iters, warmup = (5, 1) if args.quick else (args.iters, 3)

    batch = make_batch(args.batch)
    plain_loss = make_loss(args.width)
    optimizer = torch.optim.Adam(plain_loss.parameters(), lr=3e-4)

    def plain_update():
        out = plain_loss(batch.copy())
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        optimizer.step()
        optimizer.zero_grad()

    updates = {"plain (Adam, 1 step)": (plain_update, 1)}
    configs = [
        ("reptile", 1, 1, False),
        ("reptile", 1, 2, False),
        ("reptile", 1, 5, False),
        ("reptile", 2, 5, False),
        ("reptile", 1, 5, True),
        ("gradient_alignment", 1, 2, False),
    ]
    for objective, s, k, exact in configs:
        loss = make_loss(args.width)
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(args.buffer),
            writer=ReservoirWriter(seed=0),
            sampler=RandomSampler(),
        )
        rb.extend(make_batch(args.buffer))
        mer = MetaExperienceReplay(
            loss,
            rb,
            inner_lr=1e-3,
            within_batch_meta_lr=0.5 if k > 1 else 1.0,
            across_batch_meta_lr=0.5 if s > 1 else 1.0,
            num_inner_batches=s,
            inner_batch_steps=k,
            meta_objective=objective,
            alignment_coef=0.1 if objective == "gradient_alignment" else 0.0,
            exact_grad_cosine=exact,
        )
        name = f"MER {objective} s={s} k={k}" + (" exact_grad_cosine" if exact else "")
        updates[name] = (lambda mer=mer: mer.update(batch.clone()), s * k)

    # Interleaved rounds, best of each: the machine is shared and drifts.
    best = dict.fromkeys(updates, float("inf"))
    for _ in range(args.rounds):
        for name, (fn, _) in updates.items():
            best[name] = min(best[name], time_per_call(fn, iters, warmup))
    plain = best["plain (Adam, 1 step)"]
    print(f"SACLoss width {args.width}x2, batch {args.batch}, threads {args.threads}")
    print(f"{'update':44s} {'ms/batch':>9s} {'x plain':>8s} {'x plain/(s*k)':>14s}")
    for name, (_, minibatches) in updates.items():
        seconds = best[name]
        ratio = seconds / plain
        print(f"{name:44s} {seconds * 1e3:9.2f} {ratio:8.2f} {ratio / minibatches:14.2f}")
    print("last column: cost per minibatch seen; eq. 18 uses double backward (create_graph)")


if __name__ == "__main__":
    main()
