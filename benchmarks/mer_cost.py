"""Cost of one MER meta-update per incoming batch against one plain update (TorchRL SACLoss).

Plain update = SACLoss forward + backward + Adam step on one batch. MER runs s inner batches
of k minibatches (the current one + k-1 sampled from a reservoir buffer), so its cost should
be close to s*k plain updates plus the sampling and Reptile bookkeeping; the eq. 18 mode adds
double backward. All timings are taken side by side in one process and printed as ratios.

    python benchmarks/mer_cost.py            # full
    python benchmarks/mer_cost.py --quick    # a few seconds
"""

from __future__ import annotations

import warnings

import torch
from _common import (
    make_parser,
    sac_actor,
    sac_qvalue,
    seconds_per_call,
    set_threads,
    transition_batch,
)
from torchrl.data import Bounded, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.objectives import SACLoss

from torchrl_options.data import ReservoirWriter
from torchrl_options.objectives import MetaExperienceReplay

warnings.filterwarnings("ignore", message="No target network updater")

OBS, ACT = 5, 1  # cartpole-balance sizes


def make_loss(width: int) -> SACLoss:
    spec = Bounded(-1.0, 1.0, (ACT,))
    actor = sac_actor(OBS, spec, num_cells=width, depth=2)
    qvalue = sac_qvalue(OBS, ACT, num_cells=width, depth=2)
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, action_spec=spec)
    loss.make_value_estimator(gamma=0.99)
    return loss


def main() -> None:
    parser = make_parser(__doc__, quick="few iterations")
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--buffer", type=int, default=10_000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    set_threads(args.threads)
    iters, warmup = (5, 1) if args.quick else (args.iters, 3)

    batch = transition_batch(args.batch, OBS, ACT)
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
        rb.extend(transition_batch(args.buffer, OBS, ACT))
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
            best[name] = min(best[name], seconds_per_call(fn, iters, warmup=warmup))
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
