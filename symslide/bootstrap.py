"""Ratio-of-sums estimates from time series, with a moving-block bootstrap interval.

A log's samples are correlated in time, and the samples an estimate uses (sliding, static,
in contact) come in short runs with gaps between them. Resampling samples one by one would
give an interval far too narrow; the blocks here are consecutive windows of *time*, so that the
neighbours of a gap stay together. The estimate is ``sum(num) / sum(den)`` over the selected
samples (a mean when ``den`` is one), the interval the percentiles of the same ratio over
blocks drawn with replacement.
"""

from __future__ import annotations

import numpy as np

__all__ = ["time_blocks", "ratio_of_sums"]


def time_blocks(mask: np.ndarray, t: np.ndarray, block_s: float) -> list[np.ndarray]:
    """Group the indices where `mask` holds by consecutive time windows of `block_s` seconds.

    Examples
    --------
    >>> [b.tolist() for b in time_blocks(np.array([1, 1, 0, 1, 1, 1], bool), np.arange(6.0), 2.0)]
    [[0, 1], [3], [4, 5]]
    """
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    window = np.floor((t[idx] - t[0]) / block_s).astype(np.int64)
    return np.split(idx, np.flatnonzero(np.diff(window)) + 1)


def ratio_of_sums(num: np.ndarray, den: np.ndarray, blocks: list[np.ndarray], rng: np.random.Generator,
                  n_boot: int = 2000, level: float = 0.95) -> tuple[float, tuple[float, float]]:
    """Return ``sum(num) / sum(den)`` over `blocks` and its moving-block bootstrap interval.

    Parameters
    ----------
    num, den : numpy.ndarray
        Per-sample numerator and denominator (the whole series; `blocks` index into it).
    blocks : list of numpy.ndarray
        Index blocks, e.g. from :func:`time_blocks`.
    rng : numpy.random.Generator
        The bootstrap's random numbers.
    n_boot : int
        Resamples.
    level : float
        Coverage of the percentile interval.

    Returns
    -------
    estimate : float
    interval : tuple of float

    Examples
    --------
    >>> t = np.arange(100.0)
    >>> est, (lo, hi) = ratio_of_sums(2.0 * t, t, time_blocks(t > 0, t, 10.0), np.random.default_rng(0))
    >>> est, round(lo, 12), round(hi, 12)
    (2.0, 2.0, 2.0)
    """
    sums = np.array([[num[b].sum(), den[b].sum()] for b in blocks])
    estimate = float(sums[:, 0].sum() / sums[:, 1].sum())
    picked = sums[rng.integers(0, len(blocks), size=(n_boot, len(blocks)))]  # (n_boot, n_blocks, 2)
    boot = picked[..., 0].sum(1) / picked[..., 1].sum(1)
    tail = 50.0 * (1.0 - level)
    lo, hi = np.percentile(boot, [tail, 100.0 - tail])
    return estimate, (float(lo), float(hi))
