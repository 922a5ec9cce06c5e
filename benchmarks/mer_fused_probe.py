"""Does one compiled graph per MER inner step beat MER's compiled loss? (issue 13, a probe)

``MetaExperienceReplay(compile=True)`` compiles the loss (forward and, through AOTAutograd, its
backward) and runs ``torch.autograd.grad``, the clipping and the SGD step around it. This probe
fuses the whole inner step — loss, ``torch.autograd.grad`` (traced with
``torch._dynamo.config.trace_autograd_ops``), the clipped SGD step and its non-finite skip (a
``torch.where`` instead of a branch) — into one ``torch.compile``'d function, and times eager,
compiled and fused MER side by side (SOC + MoE, K=16, k=2, 4 options, s=1, k=2 inner steps,
rounds interleaved, median of per-round ratios). It first checks that a fused and an eager
meta-update from identical state give the same parameters (the fused function traced by the
``aot_eager`` backend, so that the sampled actions are eager's random numbers).

    python benchmarks/mer_fused_probe.py            # 5 rounds x 60 updates
"""

from __future__ import annotations

import statistics
import time
import warnings

import torch
from _common import format_ratios, make_parser, round_ratios, set_threads
from update_speed import Runner, make_soc, transition_batch

from torchrl_options.objectives import MetaExperienceReplay
from torchrl_options.objectives._mer_utils import global_norm
from torchrl_options.objectives.update_step import with_training_passes

warnings.filterwarnings("ignore", message="No target network updater")


class FusedInnerStepMER(MetaExperienceReplay):
    """MER (Reptile objective) whose every inner step is one compiled function."""

    compile_kwargs: dict = {}  # torch.compile's (the check: aot_eager, eager's random numbers)
    _fused = None

    def _fused_step(self):
        if self._fused is None:

            def step(batch):
                # MER's own loss and gradients, traced; only the SGD step differs from
                # _sgd_step: a torch.where instead of its non-finite branch (one graph)
                total, out = self._loss(batch)
                grads = self._grads(total)
                with torch.no_grad():
                    norm = global_norm(grads)
                    finite = torch.isfinite(norm)
                    scale = (self.max_grad_norm / (norm + 1e-6)).clamp(max=1.0) * self.inner_lr
                    for p, g in zip(self.params, grads):  # unrolled by dynamo: no run-time loop
                        p.copy_(torch.where(finite, p - scale * g, p))
                return total.detach(), out.detach(), grads, finite

            # the joint-graph pass MER's own compiled loss gets (inductor only)
            self._fused = torch.compile(step, **with_training_passes(self.compile_kwargs))
        return self._fused

    def _reptile_inner_batch(self, batch, memory, log) -> None:
        fused = self._fused_step()
        position = self._current_index(len(memory))
        sequence = list(memory)
        sequence.insert(position, batch)
        current_grads = memory_grads = None
        for index, minibatch in enumerate(sequence):
            # one key set for current and memory batches (as MER's compiled loss selects)
            total, out, grads, finite = fused(minibatch.select(*self._loss_in_keys, strict=False))
            log.add(out, total, index == position)
            log.skipped_steps += int(not bool(finite))
            if index == position:
                current_grads = grads
            elif memory_grads is None:
                memory_grads = grads
        if memory:
            with torch.no_grad():
                log.add_alignment(current_grads, memory_grads)


def _runner(batch, compiled: bool, fused: bool, **fused_compile) -> Runner:
    torch.manual_seed(0)
    runner = Runner(make_soc(5, 1, 4, 128, 2, moe=True), batch, compiled, mer=True)
    if fused:
        runner.mer.__class__ = FusedInnerStepMER  # same state, the inner step replaced
        runner.mer.compile_kwargs = fused_compile
    return runner


def check_same_update(batch) -> None:
    # built from the same seed: the same parameters and the same memory
    # (aot_eager: the same graph as the timed one, without inductor's own random numbers)
    eager, fused = _runner(batch, False, False), _runner(batch, False, True, backend="aot_eager")
    for runner in (eager, fused):
        torch.manual_seed(1)  # the same memory batches
        runner.mer.update(batch.clone())
    for a, b in zip(eager.mer.params, fused.mer.params):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=60)
    args = parser.parse_args()
    set_threads(args.threads)
    torch._dynamo.config.trace_autograd_ops = True  # autograd.grad inside the fused graph
    batch = transition_batch(128, 5, 1, 4)
    check_same_update(batch)
    print("fused and eager meta-updates agree (rtol 1e-4)")
    runners = {
        "eager": _runner(batch, False, False),
        "compiled loss": _runner(batch, True, False),
        "fused inner step": _runner(batch, False, True),
    }
    for name, runner in runners.items():
        started = time.perf_counter()
        runner.warmup(10)
        print(f"{name:18s} warm-up {time.perf_counter() - started:.0f} s", flush=True)
    rates = {name: [] for name in runners}
    for _ in range(args.rounds):
        for name, runner in runners.items():
            rates[name].append(runner.rate(args.updates))
    for name, values in rates.items():
        rounds = ", ".join(f"{v:.1f}" for v in values)
        print(f"{name:18s} {statistics.median(values):6.1f} updates/s (rounds: {rounds})")
    for a, b in (("compiled loss", "eager"), ("fused inner step", "eager"),
                 ("fused inner step", "compiled loss")):  # fmt: skip
        ratios = round_ratios(rates[a], rates[b])
        print(f"ratio {a} / {b} = {statistics.median(ratios):.2f} ({format_ratios(ratios)})")


if __name__ == "__main__":
    main()
