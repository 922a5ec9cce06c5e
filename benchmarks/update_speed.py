"""Updates/s of SoftOptionCriticLoss (dense heads; MoE actor trunk; modular) and MER against
TorchRL's SACLoss, eager and compiled.

One process, one thread, same widths (256 x 2), batch (256) and optimizer (Adam over
``loss.parameters()``, zero_grad + backward + step + SoftUpdate all timed, through
``UpdateStep``; MER variants: one meta-update with s=1, k=2). Rounds are interleaved so that
machine drift hits every variant alike; the median round is reported, and the median of the
per-round ratios (DESIGN.md §6). With ``--compile`` every variant also runs compiled
(``torch.compile`` of the whole step; for MER, of the loss), compile time reported apart;
``--without-relu-pass`` adds each variant compiled without ``ReluBackwardAsSign`` (the
joint-graph pass ``UpdateStep`` and MER install), side by side. SAC's networks use ReLU, as
the recipe's and the option networks do. ``--python-wrapper`` adds each variant compiled with
inductor's Python wrapper (``cpp_wrapper=False``; on a CPU the package compiles with its C++
wrapper, ``default_inductor_options``), side by side.

    python benchmarks/update_speed.py                    # eager: 5 rounds x 100 updates
    python benchmarks/update_speed.py --quick --compile  # 3 rounds x 20, eager and compiled
"""

from __future__ import annotations

import statistics
import warnings

import torch
from _common import (
    format_ratios,
    make_parser,
    round_ratios,
    sac_actor,
    sac_qvalue,
    seconds_per_call,
    set_threads,
    transition_batch,
)
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_options.modules import make_modular_option_heads
from torchrl_options.modules.heads import (
    make_intra_option_critic,
    make_option_value_critic,
    make_termination_head,
)
from torchrl_options.modules.option_actor import make_intra_option_actor
from torchrl_options.objectives import MetaExperienceReplay, SoftOptionCriticLoss, UpdateStep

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
    # ReLU, as the recipe's SAC and every option network here (TorchRL's MLP default is Tanh)
    mlp = {"num_cells": width, "depth": depth, "activation_class": nn.ReLU}
    actor = sac_actor(n_obs, Bounded(-1.0, 1.0, (n_act,)), **mlp)
    qvalue = sac_qvalue(n_obs, n_act, **mlp)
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


def make_modular(
    n_obs: int, n_act: int, n_opt: int, width: int, dispatch: str = "auto"
) -> SoftOptionCriticLoss:
    spec = Bounded(-1.0, 1.0, (n_act,))
    heads = make_modular_option_heads(
        n_obs, spec, n_opt, num_cells=width, num_experts=16, k=2, expert_hidden=64,
        moe_kwargs={"dispatch": dispatch},
    )  # fmt: skip
    return SoftOptionCriticLoss(
        heads.actor,
        make_intra_option_critic(n_obs, spec, n_opt, num_cells=width),
        heads.option_value_critic,
        heads.termination,
        num_options=n_opt,
        epsilon=0.1,
    )


class Runner:
    """One update (forward, backward, Adam, SoftUpdate) per step, eager or compiled; with
    ``mer`` the step is a MER meta-update (s=1, k=2, SGD inner steps) plus the SoftUpdate."""

    def __init__(self, loss, batch: TensorDict, compile: bool, mer: bool = False) -> None:
        self.loss, self.batch = loss, batch
        updater = SoftUpdate(loss, tau=0.005)
        if mer:
            memory = TensorDictReplayBuffer(
                storage=LazyTensorStorage(4 * batch.shape[0]), sampler=RandomSampler()
            )
            memory.extend(batch.clone())
            self.mer = MetaExperienceReplay(
                loss, memory, inner_lr=1e-3, across_batch_meta_lr=0.3, max_grad_norm=10.0,
                extend_buffer=False, compile=compile,
                meta_optimizer=None,
            )  # fmt: skip

            def step(td):
                out = self.mer.update(td)
                updater.step()
                return out

            self.step_fn = step
        else:
            optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
            self.step_fn = UpdateStep(loss, optim, updater, max_grad_norm=10.0, compile=compile)
        self.compile_seconds = 0.0

    def _update(self) -> None:
        self.step_fn(self.batch.clone(False))

    def warmup(self, calls: int) -> None:
        self.compile_seconds = seconds_per_call(self._update, calls) * calls

    def rate(self, updates: int) -> float:
        return 1.0 / seconds_per_call(self._update, updates)


def main() -> None:
    parser = make_parser(__doc__, quick="3 rounds x 20 updates")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=100, help="updates per round")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--depth", type=int, default=2)
    parser.add_argument("--obs", type=int, default=5, help="observation width (cartpole: 5)")
    parser.add_argument("--act", type=int, default=1)
    parser.add_argument("--options", type=int, default=4)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--compile", action="store_true", help="also run each variant compiled (UpdateStep / MER)"
    )
    parser.add_argument("--only", default="", help="comma-separated variants, e.g. SAC,SOC+MoE")
    parser.add_argument(
        "--without-relu-pass",
        action="store_true",
        help="with --compile, also run each variant compiled without ReluBackwardAsSign",
    )
    parser.add_argument(
        "--python-wrapper",
        action="store_true",
        help="with --compile, also run each variant compiled with inductor's Python wrapper",
    )
    args = parser.parse_args()
    if args.quick:
        args.rounds, args.updates = 3, 20
    set_threads(args.threads)
    device = torch.device(args.device)
    n_obs, n_act, n_opt, w, d = args.obs, args.act, args.options, args.width, args.depth
    batch1 = transition_batch(args.batch, n_obs, n_act, 1).to(device)
    batch_n = transition_batch(args.batch, n_obs, n_act, n_opt).to(device)
    builders = {
        "SAC": (lambda: make_sac(n_obs, n_act, w, d), batch1, False),
        "SAC+MER": (lambda: make_sac(n_obs, n_act, w, d), batch1, True),
        "SOC": (lambda: make_soc(n_obs, n_act, n_opt, w, d, moe=False), batch_n, False),
        "SOC+MoE": (lambda: make_soc(n_obs, n_act, n_opt, w, d, moe=True), batch_n, False),
        "SOC+MoE+MER": (lambda: make_soc(n_obs, n_act, n_opt, w, d, moe=True), batch_n, True),
        "modular": (lambda: make_modular(n_obs, n_act, n_opt, w), batch_n, False),
        # the per-sample weight gathers that dispatch="auto" replaces at K=16
        "modular-sparse": (lambda: make_modular(n_obs, n_act, n_opt, w, "sparse"), batch_n, False),
    }
    names = [n for n in builders if not args.only or n in args.only.split(",")]
    modes = {"": False}
    if args.compile:
        modes[" compiled"] = True
        if args.without_relu_pass:  # the joint-graph pass turned off (see with_training_passes)
            modes[" compiled-no-pass"] = {"options": {"joint_custom_pre_pass": None}}
        if args.python_wrapper:  # inductor's Python wrapper (see default_inductor_options)
            modes[" compiled-python-wrapper"] = {"options": {"cpp_wrapper": False}}
    runners = {}
    for name in names:
        make, batch, mer = builders[name]
        for suffix, compiled in modes.items():
            torch.manual_seed(0)
            runners[f"{name}{suffix}"] = Runner(make().to(device), batch, compiled, mer)
    for runner in runners.values():  # warm-up (allocator, vmap caches; compilation)
        runner.warmup(max(3, args.updates // 10))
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
        compile_note = (
            f", warm-up incl. compile {runners[name].compile_seconds:.0f} s"
            if "compiled" in name
            else ""
        )
        print(
            f"{name:22s} {value:8.1f} updates/s   (rounds: {', '.join(f'{r:.1f}' for r in rates[name])}{compile_note})"
        )

    # Ratios per round (variants measured back to back), then the median: robust to load drift.
    def ratio(a: str, b: str) -> str:
        ratios = round_ratios(rates[a], rates[b])
        return f"{statistics.median(ratios):.2f} (per round: {format_ratios(ratios)})"

    base = "SAC compiled" if "SAC compiled" in rates else "SAC"
    for name in rates:
        if name.endswith(" compiled") and name[: -len(" compiled")] in rates:
            print(f"ratio {name} / eager = {ratio(name, name[: -len(' compiled')])}")
        if f"{name}-no-pass" in rates:
            print(f"ratio {name} / {name}-no-pass = {ratio(name, name + '-no-pass')}")
        if f"{name}-python-wrapper" in rates:
            print(f"ratio {name} / {name}-python-wrapper = {ratio(name, name + '-python-wrapper')}")
    if base in rates:
        for name in rates:
            if name != base and name.endswith("compiled") == base.endswith("compiled"):
                print(f"ratio {name} / {base} = {ratio(name, base)}")


if __name__ == "__main__":
    main()
