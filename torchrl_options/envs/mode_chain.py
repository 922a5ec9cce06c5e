"""The Markov chain over hidden modes of an HM-MDP: transition matrix X and prior.

Paper §2 (HM-MDP, Choi & Zhang 1999): the mode transition function ``X`` moves mode ``m`` to
``n`` with probability ``x_mn``; the prior gives the first mode. :class:`ModeChain` is the
switching logic only (no environment); :class:`~torchrl_options.envs.HiddenModeTransform`
calls it at every reset and step, so tests of this class test the env's code path.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["ModeChain", "check_transition_matrix", "check_prior"]

_ATOL = 1e-6


def check_transition_matrix(transition_matrix: Any, num_modes: int) -> np.ndarray:
    """Validates a row-stochastic ``[num_modes, num_modes]`` matrix and returns it as float64.

    Raises:
        ValueError: naming ``transition_matrix`` and the problem (shape, negative entries,
            rows that do not sum to one, non-finite values).
    """
    matrix = np.asarray(transition_matrix, dtype=np.float64)
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
        raise ValueError(f"transition_matrix must be square, got shape {tuple(matrix.shape)}.")
    if matrix.shape[0] != num_modes:
        raise ValueError(
            f"transition_matrix must be {num_modes}x{num_modes} (one row per mode), "
            f"got {matrix.shape[0]}x{matrix.shape[1]}."
        )
    if not np.isfinite(matrix).all():
        raise ValueError("transition_matrix must be finite.")
    if (matrix < 0).any():
        raise ValueError(f"transition_matrix must be non-negative, got {matrix.tolist()}.")
    sums = matrix.sum(axis=1)
    if not np.allclose(sums, 1.0, atol=_ATOL):
        raise ValueError(
            f"transition_matrix must be row-stochastic (each row sums to 1), row sums: "
            f"{sums.tolist()}."
        )
    return matrix


def check_prior(prior: Any, num_modes: int) -> np.ndarray:
    """Validates a probability vector over ``num_modes`` modes and returns it as float64."""
    vector = np.asarray(prior, dtype=np.float64)
    if vector.shape != (num_modes,):
        raise ValueError(f"prior must have shape ({num_modes},), got {tuple(vector.shape)}.")
    if not np.isfinite(vector).all() or (vector < 0).any():
        raise ValueError(f"prior must be finite and non-negative, got {vector.tolist()}.")
    if not np.isclose(vector.sum(), 1.0, atol=_ATOL):
        raise ValueError(f"prior must sum to 1 (a distribution), got sum {vector.sum()}.")
    return vector


class ModeChain:
    """Markov chain over the hidden modes, with its own seeded random generator.

    The first reset draws the mode from ``prior``. Every later reset draws the next mode
    from row ``X[m]`` when ``switch_at_reset`` (the default: modes switch at episode
    boundaries), and every step does so with probability ``step_switch_prob``
    (``step_switch_prob=1`` with ``switch_at_reset=False`` is the per-step HM-MDP of the
    paper). Self-transitions ``X[m, m] > 0`` keep the mode.

    Args:
        num_modes (int): number of modes.

    Keyword Args:
        transition_matrix (array-like, optional): ``X``, square, non-negative,
            row-stochastic. Defaults to uniform rows (every switch draws a mode uniformly).
        prior (array-like, optional): distribution of the first mode. Defaults to uniform.
        switch_at_reset (bool): draw from ``X`` at every reset after the first. Defaults to ``True``.
        step_switch_prob (float): probability in [0, 1] of a draw from ``X`` after each step.
            Defaults to 0.
        seed (int, optional): seed of the generator (``numpy`` PCG64).

    Examples:
        >>> chain = ModeChain(2, transition_matrix=[[0.0, 1.0], [1.0, 0.0]], prior=[1.0, 0.0], seed=0)
        >>> [chain.on_reset() for _ in range(4)]
        [0, 1, 0, 1]
    """

    def __init__(
        self,
        num_modes: int,
        *,
        transition_matrix: Sequence[Sequence[float]] | np.ndarray | None = None,
        prior: Sequence[float] | np.ndarray | None = None,
        switch_at_reset: bool = True,
        step_switch_prob: float = 0.0,
        seed: int | None = None,
    ) -> None:
        if not isinstance(num_modes, int) or num_modes < 1:
            raise ValueError(f"num_modes must be a positive int, got {num_modes!r}.")
        self.num_modes = num_modes
        if transition_matrix is None:
            transition_matrix = np.full((num_modes, num_modes), 1.0 / num_modes)
        if prior is None:
            prior = np.full(num_modes, 1.0 / num_modes)
        self.transition_matrix = check_transition_matrix(transition_matrix, num_modes)
        self.prior = check_prior(prior, num_modes)
        step_switch_prob = float(step_switch_prob)
        if not 0.0 <= step_switch_prob <= 1.0:
            raise ValueError(f"step_switch_prob must be in [0, 1], got {step_switch_prob}.")
        self.switch_at_reset = bool(switch_at_reset)
        self.step_switch_prob = step_switch_prob
        # Cumulative rows: one uniform draw + searchsorted, much cheaper than rng.choice.
        self._cumulative = np.cumsum(self.transition_matrix, axis=1)
        self._cumulative_prior = np.cumsum(self.prior)
        self.current_mode: int | None = None
        self.seed(seed)

    def seed(self, seed: int | None) -> None:
        """Re-seeds the generator and forgets the current mode (next reset uses the prior)."""
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self.current_mode = None

    def _draw(self, cumulative: np.ndarray) -> int:
        index = int(np.searchsorted(cumulative, self._rng.random() * cumulative[-1], side="right"))
        return min(index, self.num_modes - 1)

    def on_reset(self) -> int:
        """Mode of the episode that starts now."""
        if self.current_mode is None:
            self.current_mode = self._draw(self._cumulative_prior)
        elif self.switch_at_reset:
            self.current_mode = self._draw(self._cumulative[self.current_mode])
        return self.current_mode

    def on_step(self) -> int:
        """Mode after a step (switches with probability ``step_switch_prob``)."""
        if self.current_mode is None:
            raise RuntimeError("ModeChain.on_step called before the first on_reset.")
        if self.step_switch_prob > 0 and self._rng.random() < self.step_switch_prob:
            self.current_mode = self._draw(self._cumulative[self.current_mode])
        return self.current_mode

    def state_dict(self) -> dict[str, Any]:
        """Current mode and generator state (plain Python objects, picklable)."""
        return {"current_mode": self.current_mode, "rng": self._rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores what :meth:`state_dict` returned."""
        self.current_mode = state["current_mode"]
        self._rng.bit_generator.state = state["rng"]
