"""rliable interval estimates over seeds: mean and IQM with stratified-bootstrap CIs, the
probability of improvement over a baseline, and the pointwise CI band of a mean curve.

Agarwal et al. 2021, "Deep RL at the Edge of the Statistical Precipice", via ``rliable``
(``pip install 'torchrl-options[compare]'``). Bootstraps are seeded (``seed``): the same
inputs give the same numbers. An undefined CI (fewer than two seeds) is ``[nan, nan]``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

__all__ = ["improvement_probability", "interval_estimates", "mean_band", "seeded_global_numpy"]

_NAN_CI = [math.nan, math.nan]


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError as err:
        raise ImportError(
            f"compare needs rliable ({err}): pip install 'torchrl-options[compare]'"
        ) from err
    return library, metrics


@contextlib.contextmanager
def seeded_global_numpy(seed: int) -> Iterator[None]:
    """Seeds numpy's global RNG for the block, then restores its state.

    ``rliable``'s stratified bootstraps draw their indices from ``np.random`` (not from their
    ``random_state``), so this is what makes their CIs reproducible.

    Examples:
        >>> with seeded_global_numpy(0):
        ...     a = np.random.rand()
        >>> with seeded_global_numpy(0):
        ...     b = np.random.rand()
        >>> a == b
        True
    """
    state = np.random.get_state()
    np.random.seed(seed % 2**32)
    try:
        yield
    finally:
        np.random.set_state(state)


def _finite_array(scores: Sequence[float | None]) -> np.ndarray:
    """The scores as floats, ``None`` and non-finite values left out."""
    return np.asarray([float(v) for v in scores if v is not None and math.isfinite(v)])


def _mean_and_iqm(scores: np.ndarray) -> np.ndarray:
    _, metrics = _rliable()
    return np.array([metrics.aggregate_mean(scores), metrics.aggregate_iqm(scores)])


def interval_estimates(
    scores: Sequence[float | None], *, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> dict[str, Any]:
    """Mean and IQM of one method's per-seed scores, with stratified-bootstrap CIs (rliable).

    ``None`` and NaN scores (a metric a run does not define) are left out. With fewer than two
    scores the CIs are undefined (``NaN``): the bootstrap of one seed is that seed.

    Args:
        scores: one value per seed.

    Keyword Args:
        reps: bootstrap replications.
        confidence: coverage of the intervals.
        seed: seed of the bootstrap.

    Returns:
        ``{"n", "values", "mean", "mean_ci": [low, high], "iqm", "iqm_ci": [low, high]}``.

    Examples:
        >>> out = interval_estimates([0.2, 0.4, 0.6, 0.8], reps=200)
        >>> round(out["mean"], 3), out["n"], out["mean_ci"][0] < 0.5 < out["mean_ci"][1]
        (0.5, 4, True)
        >>> interval_estimates([0.7])["mean_ci"]
        [nan, nan]
    """
    values = _finite_array(scores)
    out: dict[str, Any] = {"n": int(values.size), "values": values.tolist()}
    out.update(mean=math.nan, mean_ci=list(_NAN_CI), iqm=math.nan, iqm_ci=list(_NAN_CI))
    if values.size == 0:
        return out
    if values.size == 1:
        out.update(mean=float(values[0]), iqm=float(values[0]))
        return out
    library, _ = _rliable()
    with seeded_global_numpy(seed):
        point, interval = library.get_interval_estimates(
            {"x": values.reshape(-1, 1)},
            _mean_and_iqm,
            reps=reps,
            confidence_interval_size=confidence,
        )
    (mean, iqm), ci = point["x"], interval["x"]
    out.update(mean=float(mean), iqm=float(iqm))
    out.update(
        mean_ci=[float(ci[0, 0]), float(ci[1, 0])], iqm_ci=[float(ci[0, 1]), float(ci[1, 1])]
    )
    return out


def improvement_probability(
    scores: Sequence[float | None],
    baseline_scores: Sequence[float | None],
    *,
    lower_is_better: bool = False,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """``P(X > Y)``: the probability that a seed of method X beats a seed of the baseline Y
    (``rliable.metrics.probability_of_improvement``), with a stratified-independent-bootstrap
    CI; computed on the negated scores when ``lower_is_better`` (forgetting).

    ``None`` / NaN scores are left out. The CI is undefined (``NaN``) unless both sides have two
    scores or more; the value is ``NaN`` when a side has none.

    Examples:
        >>> improvement_probability([0.9, 0.8, 0.95], [0.1, 0.2, 0.3], reps=200)
        {'value': 1.0, 'ci': [1.0, 1.0]}
        >>> improvement_probability([0.1, 0.2], [0.5, 0.6], lower_is_better=True, reps=200)
        {'value': 1.0, 'ci': [1.0, 1.0]}
    """
    sign = -1.0 if lower_is_better else 1.0
    x, y = (sign * _finite_array(s) for s in (scores, baseline_scores))
    if x.size == 0 or y.size == 0:
        return {"value": math.nan, "ci": list(_NAN_CI)}
    library, metrics = _rliable()
    x, y = x.reshape(-1, 1), y.reshape(-1, 1)
    if x.size < 2 or y.size < 2:
        return {"value": float(metrics.probability_of_improvement(x, y)), "ci": list(_NAN_CI)}
    with seeded_global_numpy(seed):
        point, interval = library.get_interval_estimates(
            {"x,y": [x, y]},
            lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
            reps=reps,
            confidence_interval_size=confidence,
        )
    ci = interval["x,y"]
    return {"value": float(point["x,y"][0]), "ci": [float(ci[0, 0]), float(ci[1, 0])]}


def mean_band(
    values: np.ndarray, *, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Pointwise stratified-bootstrap CI of the mean over seeds (rows) of ``values``.

    rliable's stratified bootstrap resamples the seeds of each column (a point of the curve)
    on its own, so the band is the CI of each point, as rliable draws its learning curves.

    Args:
        values: ``[seeds, points]`` curves on a common grid.

    Keyword Args:
        reps: bootstrap replications.
        confidence: coverage of the band.
        seed: seed of the bootstrap.

    Returns:
        ``(low, high)``, each ``[points]``.

    Examples:
        >>> low, high = mean_band(np.array([[0.0, 1.0], [1.0, 2.0], [2.0, 3.0]]), reps=100)
        >>> bool((low <= [1.0, 2.0]).all() and ([1.0, 2.0] <= high).all())
        True
    """
    library, _ = _rliable()
    with seeded_global_numpy(seed):
        _, interval = library.get_interval_estimates(
            {"curve": values},
            lambda scores: np.mean(scores, axis=0),
            reps=reps,
            confidence_interval_size=confidence,
        )
    return interval["curve"][0], interval["curve"][1]
