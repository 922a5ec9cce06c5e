"""What the benchmark scripts share: their command line, torch's thread setup, call timing,
the per-round ratios they print, and the TorchRL SAC pieces they measure against.

The scripts are run as files (``python benchmarks/<script>.py``), which puts this folder on
``sys.path``: they import this module as ``_common``.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

__all__ = [
    "EAGER",
    "RECIPE",
    "ROOT",
    "format_ratios",
    "make_parser",
    "one_thread_env",
    "round_ratios",
    "sac_actor",
    "sac_qvalue",
    "seconds_per_call",
    "set_threads",
    "transition_batch",
]

ROOT = Path(__file__).resolve().parents[1]  # the repository
RECIPE = ROOT / "recipes" / "continual_soc.py"  # what the sweep and end-to-end scripts run
# Their eager runs name it, whatever the yaml's default (a later compile.compile=true wins)
EAGER = ["compile.compile=false"]


def one_thread_env(**extra: str) -> dict[str, str]:
    """This process's environment for a recipe subprocess with one thread (two such runs use
    both cores of a 2-core machine), plus ``extra`` variables."""
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", **extra)


def make_parser(
    doc: str, *, quick: str | None = None, threads: bool = True, full_doc: bool = False
) -> argparse.ArgumentParser:
    """A script's parser: described by the first line of its docstring ``doc`` (all of it,
    verbatim, with ``full_doc``), with ``--threads`` (torch threads, default 1) and, when
    ``quick`` is its help text, ``--quick``."""
    if full_doc:
        parser = argparse.ArgumentParser(
            description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
        )
    else:
        parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    if threads:
        parser.add_argument("--threads", type=int, default=1)
    if quick is not None:
        parser.add_argument("--quick", action="store_true", help=quick)
    return parser


def set_threads(threads: int, seed: int | None = 0) -> None:
    """One process, ``threads`` torch threads (1: timings unaffected by the other cores'
    load); seeds torch with ``seed`` unless ``None``."""
    torch.set_num_threads(threads)
    if seed is not None:
        torch.manual_seed(seed)


def seconds_per_call(
    fn: Callable[[], object],
    calls: int = 1,
    *,
    warmup: int = 0,
    clock: Callable[[], float] = time.perf_counter,
) -> float:
    """Seconds per call of ``fn()`` over ``calls`` calls, after ``warmup`` untimed calls.

    ``clock=time.process_time`` measures this process's CPU time: with one thread and no
    I/O, the cost of the work, much less disturbed by other jobs than wall time.
    """
    for _ in range(warmup):
        fn()
    start = clock()
    for _ in range(calls):
        fn()
    return (clock() - start) / calls


def round_ratios(numerators: Sequence[float], denominators: Sequence[float]) -> list[float]:
    """The ratio of each round's pair: two variants measured back to back see the same load,
    so the median of these ratios is robust to the machine's drift."""
    return [x / y for x, y in zip(numerators, denominators)]


def format_ratios(ratios: Sequence[float]) -> str:
    """``"r1, r2, ..."``, two decimals each."""
    return ", ".join(f"{r:.2f}" for r in ratios)


def sac_actor(
    n_obs: int,
    action_spec,
    *,
    num_cells: int,
    depth: int,
    activation_class: type[nn.Module] = nn.Tanh,
    spec_bounds: bool = False,
) -> ProbabilisticActor:
    """TorchRL's SAC actor: an MLP (``depth`` x ``num_cells``) to ``(loc, scale)``, a
    ``TanhNormal`` (over the spec's bounds with ``spec_bounds``, else over [-1, 1])."""
    net = nn.Sequential(
        MLP(
            in_features=n_obs,
            out_features=2 * action_spec.shape[-1],
            num_cells=num_cells,
            depth=depth,
            activation_class=activation_class,
        ),
        NormalParamExtractor(),
    )
    kwargs = {}
    if spec_bounds:
        kwargs["distribution_kwargs"] = {
            "low": action_spec.space.low,
            "high": action_spec.space.high,
        }
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        return_log_prob=True,
        **kwargs,
    )


def sac_qvalue(
    n_obs: int,
    n_act: int,
    *,
    num_cells: int,
    depth: int,
    activation_class: type[nn.Module] = nn.Tanh,
) -> ValueOperator:
    """TorchRL's SAC Q-value network: an MLP of ``(observation, action)``."""
    mlp = MLP(
        in_features=n_obs + n_act,
        out_features=1,
        depth=depth,
        num_cells=num_cells,
        activation_class=activation_class,
    )
    return ValueOperator(mlp, ["observation", "action"])


def transition_batch(
    batch: int, n_obs: int, n_act: int, num_options: int | None = None
) -> TensorDict:
    """A random batch of ``batch`` transitions (never done), with an ``option`` entry drawn
    from ``num_options`` options unless ``None``."""
    data = {"observation": torch.randn(batch, n_obs)}
    if num_options is not None:
        data["option"] = torch.randint(num_options, (batch,))
    data["action"] = torch.rand(batch, n_act) * 2 - 1
    data["next"] = {
        "observation": torch.randn(batch, n_obs),
        "reward": torch.randn(batch, 1),
        "done": torch.zeros(batch, 1, dtype=torch.bool),
        "terminated": torch.zeros(batch, 1, dtype=torch.bool),
    }
    return TensorDict(data, [batch])
