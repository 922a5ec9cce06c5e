"""Switch off the package's batch-1 direct paths, so that a benchmark can time the stock
TorchRL / tensordict code paths beside them (issue 13: keep a fast path only where it pays).

Inside :func:`stock_modules` every module that has a direct path runs its parent's code:

* ``FastWriteModule`` -> ``TensorDictModule.forward`` and ``_write_to_tensordict``;
* ``SquashedGaussianActor`` -> ``ProbabilisticActor.forward`` (``TanhNormal`` built and sampled
  by torchrl, so ``DirectTanhNormal`` is never reached);
* ``OptionHeadNet``'s ``_mlp_forward`` -> the ``MLP`` module call;
* ``OptionPolicy`` -> ``TensorDictSequential.forward``.

The results are the same (the direct paths are exact re-implementations; the log-probability
agrees to float rounding): only the time differs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import ProbabilisticActor

from torchrl_options.modules import heads
from torchrl_options.modules._tdmodule import FastWriteModule
from torchrl_options.modules.builder import OptionPolicy
from torchrl_options.modules.option_actor import SquashedGaussianActor


def _module_call(mlp, x):
    return mlp(x)


# name -> (owner, attribute, stock value) for each direct path
PATHS = {
    "write": [
        (FastWriteModule, "forward", TensorDictModule.forward),
        (FastWriteModule, "_write_to_tensordict", TensorDictModule._write_to_tensordict),
    ],
    "actor": [(SquashedGaussianActor, "forward", ProbabilisticActor.forward)],
    "sequential": [(OptionPolicy, "forward", TensorDictSequential.forward)],
    "mlp": [(heads, "_mlp_forward", _module_call)],
}


@contextlib.contextmanager
def stock_modules(enabled: bool = True, paths: tuple[str, ...] = tuple(PATHS)) -> Iterator[None]:
    """Within the block, the direct paths named in ``paths`` (all by default; see ``PATHS``)
    are off; ``enabled=False`` is a no-op, for loops over both settings."""
    unknown = set(paths) - set(PATHS)
    if unknown:
        raise ValueError(f"unknown direct paths {sorted(unknown)}; accepted: {list(PATHS)}")
    patches = [patch for name in paths for patch in PATHS[name]] if enabled else []
    saved = [(owner, name, getattr(owner, name)) for owner, name, _ in patches]
    for owner, name, value in patches:
        setattr(owner, name, value)
    try:
        yield
    finally:
        for owner, name, value in saved:
            setattr(owner, name, value)
