"""Replay components: the reservoir writer used by Meta-Experience Replay, the non-finite filter."""

from torchrl_options.data.finite import drop_non_finite
from torchrl_options.data.reservoir import ReservoirWriter

__all__ = ["ReservoirWriter", "drop_non_finite"]
