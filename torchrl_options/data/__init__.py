"""Replay components: the reservoir writer used by Meta-Experience Replay."""

from torchrl_options.data.reservoir import ReservoirWriter

__all__ = ["ReservoirWriter"]
