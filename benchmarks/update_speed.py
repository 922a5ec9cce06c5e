"""Updates/s of SoftOptionCriticLoss (dense heads; MoE actor trunk) against TorchRL's SACLoss.

One process, one thread, same widths (256 x 2), batch (256) and optimizer (Adam over
``loss.parameters()``, zero_grad + backward + step + SoftUpdate all timed). Rounds are
interleaved (SAC, SOC, SOC+MoE, SAC, ...) so that machine drift hits every variant alike;
the median round is reported, and the median of the per-round ratios (DESIGN.md §6).

    python benchmarks/update_speed.py            # full: 5 rounds x 100 updates
    python benchmarks/update_speed.py --quick    # 3 rounds x 20 updates
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_options.modules.heads import (
    make_intra_option_critic,
    make_option_value_critic,
    make_termination_head,
)
from torchrl_options.modules.option_actor import make_intra_option_actor
from torchrl_options.objectives import SoftOptionCriticLoss

warnings.filterwarnings("ignore", message="No target network updater")


class DenseOptionActorNet(nn.Module):
    """Shared MLP trunk, one (loc, scale) head per option: the dense-head intra-option actor."""

    def __init__(self, n_obs: int, n_act: int, n_opt: int, width: int, depth: int) -> None:
        super().__init__()
        self.n_opt, self.out = n_opt, 2 * n_act
        self.mlp = MLP(
            in_features=n_obs, out_features=n_opt * 2 * n_act, depth=depth, num_cells=width
        )
        self.extract = NormalParamExtractor()

    def forward(self, obs: torch.Tensor, option: torch.Tensor):
        out = self.mlp(obs).unflatten(-1, (self.n_opt, self.out))
        out = out.gather(-2, option[..., None, None].expand(*option.shape, 1, self.out)).squeeze(-2)
        return self.extract(out)


def make_sac(n_obs: int, n_act: int, width: int, depth: int) -> SACLoss:
    spec = Bounded(-1.0, 1.0, (n_act,))
    actor_net = nn.Sequential(
        MLP(in_features=n_obs, out_features=2 * n_act, depth=depth, num_cells=width),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal, return_log_prob=True,
    )  # fmt: skip
    qvalue = ValueOperator(
        MLP(in_features=n_obs + n_act, out_features=1, depth=depth, num_cells=width),
        ["observation", "action"],
    )
    return SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2")


def make_soc(
    n_obs: int, n_act: int, n_opt: int, width: int, depth: int, moe: bool
) -> SoftOptionCriticLoss:
    spec = Bounded(-1.0, 1.0, (n_act,))
    if moe:
        actor = make_intra_option_actor(
            n_obs, spec, n_opt, backbone="moe", num_experts=16, k=2, num_cells=width
        )
    else:
        actor = ProbabilisticActor(
            TensorDictModule(DenseOptionActorNet(n_obs, n_act, n_opt, width, depth), ["observation", "option"], ["loc", "scale"]),
            in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal, return_log_prob=True,
        )  # fmt: skip
    heads = {"num_cells": width, "depth": depth}
    return SoftOptionCriticLoss(
        actor,
        make_intra_option_critic(n_obs, spec, n_opt, **heads),
        make_option_value_critic(n_obs, n_opt, **heads),
        make_termination_head(n_obs, n_opt, **heads),
        num_options=n_opt,
        epsilon=0.1,
    )


def make_batch(batch: int, n_obs: int, n_act: int, n_opt: int) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(batch, n_obs),
            "option": torch.randint(n_opt, (batch,)),
            "action": torch.rand(batch, n_act) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, n_obs),
                "reward": torch.randn(batch, 1),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        [batch],
    )


class Runner:
    def __init__(self, loss, batch: TensorDict) -> None:
        self.loss, self.batch = loss, batch
        self.optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
        self.updater = SoftUpdate(loss, tau=0.005)

    def step(self) -> None:
        out = self.loss(self.batch.clone(False))
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        self.optim.step()
        self.updater.step()

    def rate(self, updates: int) -> float:
        start = time.perf_counter()
        for _ in range(updates):
            self.step()
        return updates / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 rounds x 20 updates")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=100, help="updates per round")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--depth", type=int, default=2)
    parser.add_argument("--obs", type=int, default=5, help="observation width (cartpole: 5)")
    parser.add_argument("--act", type=int, default=1)
    parser.add_argument("--options", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    if args.quick:
        args.rounds, args.updates = 3, 20
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    n_obs, n_act, n_opt, w, d = args.obs, args.act, args.options, args.width, args.depth
    runners = {
        "SAC": Runner(make_sac(n_obs, n_act, w, d).to(device), make_batch(args.batch, n_obs, n_act, 1).to(device)),
        "SOC": Runner(make_soc(n_obs, n_act, n_opt, w, d, moe=False).to(device), make_batch(args.batch, n_obs, n_act, n_opt).to(device)),
        "SOC+MoE": Runner(make_soc(n_obs, n_act, n_opt, w, d, moe=True).to(device), make_batch(args.batch, n_obs, n_act, n_opt).to(device)),
    }  # fmt: skip
    for runner in runners.values():  # warm-up (allocator, vmap caches)
        runner.rate(max(3, args.updates // 10))
    rates = {name: [] for name in runners}
    for _ in range(args.rounds):
        for name, runner in runners.items():
            if device.type == "cuda":
                torch.cuda.synchronize()
            rates[name].append(runner.rate(args.updates))
    print(
        f"device={device} threads={args.threads} batch={args.batch} width={w}x{d} obs={n_obs} act={n_act} options={n_opt}"
    )
    median = {name: statistics.median(r) for name, r in rates.items()}
    for name, value in median.items():
        print(
            f"{name:8s} {value:8.1f} updates/s   (rounds: {', '.join(f'{r:.1f}' for r in rates[name])})"
        )
    # Ratios per round (variants measured back to back), then the median: robust to load drift.
    for name, goal in (("SOC", 0.6), ("SOC+MoE", 0.4)):
        ratios = [a / b for a, b in zip(rates[name], rates["SAC"])]
        print(
            f"ratio {name} / SAC = {statistics.median(ratios):.2f} "
            f"(per round: {', '.join(f'{r:.2f}' for r in ratios)}; goal >= {goal})"
        )


if __name__ == "__main__":
    main()
