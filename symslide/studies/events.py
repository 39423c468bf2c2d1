"""Intervals of boolean time series and event-level scores of a prediction against a truth."""

from __future__ import annotations

import numpy as np

__all__ = [
    "intervals_from_mask",
    "mask_from_intervals",
    "merge_intervals",
    "drop_short",
    "events",
    "interval_times",
    "overlap_matrix",
    "event_scores",
    "sample_scores",
    "coverage",
    "ratio",
]


def _as_intervals(intervals) -> np.ndarray:
    arr = np.asarray(intervals, dtype=np.int64).reshape(-1, 2)
    if np.any(arr[:, 1] <= arr[:, 0]):
        raise ValueError(f"intervals: every stop must exceed its start, got {arr.tolist()}")
    return arr


def intervals_from_mask(mask) -> np.ndarray:
    """Return runs of True in a boolean sequence, as half-open sample-index intervals.

    Parameters
    ----------
    mask : (T,) array_like of bool

    Returns
    -------
    (K, 2) int array
        Row k is ``[start, stop)``: ``mask[start:stop]`` is all True and maximal.
    """
    m = np.asarray(mask, dtype=bool).ravel()
    # Pad with False so runs touching either end still produce a rising and a falling edge.
    edges = np.flatnonzero(np.diff(np.concatenate([[False], m, [False]]).astype(np.int8)))
    return edges.reshape(-1, 2).astype(np.int64)


def mask_from_intervals(intervals, n: int) -> np.ndarray:
    """Return the boolean sequence of length ``n`` that is True inside the given intervals."""
    mask = np.zeros(n, dtype=bool)
    for start, stop in _as_intervals(intervals):
        mask[max(start, 0):min(stop, n)] = True
    return mask


def merge_intervals(intervals, max_gap: int) -> np.ndarray:
    """Join intervals separated by at most ``max_gap`` samples (0 joins only touching ones).

    Parameters
    ----------
    intervals : (K, 2) array_like of int
        Half-open ``[start, stop)`` intervals, in any order, possibly overlapping.
    max_gap : int
        Largest number of samples between two intervals that still joins them.

    Returns
    -------
    (K', 2) int array, sorted and disjoint, separated by more than ``max_gap`` samples.
    """
    if max_gap < 0:
        raise ValueError(f"max_gap: must be >= 0, got {max_gap}")
    arr = _as_intervals(intervals)
    if len(arr) == 0:
        return arr
    arr = arr[np.argsort(arr[:, 0], kind="stable")]
    merged = [arr[0].copy()]
    for start, stop in arr[1:]:
        if start - merged[-1][1] <= max_gap:
            merged[-1][1] = max(merged[-1][1], stop)
        else:
            merged.append(np.array([start, stop]))
    return np.array(merged, dtype=np.int64)


def drop_short(intervals, min_samples: int) -> np.ndarray:
    """Keep only intervals that span at least ``min_samples`` samples."""
    arr = _as_intervals(intervals)
    return arr[(arr[:, 1] - arr[:, 0]) >= min_samples]


def events(mask, max_gap: int = 0, min_samples: int = 1) -> np.ndarray:
    """Return runs of True, merged across gaps of at most ``max_gap`` samples, then the short ones dropped.

    Merging comes first so that a run broken by a one-sample dropout counts as one event, and
    the length rule then applies to the merged event (whose span includes the gaps it bridged).
    """
    return drop_short(merge_intervals(intervals_from_mask(mask), max_gap), min_samples)


def interval_times(intervals, t) -> np.ndarray:
    """Time spans ``[t[start], t[stop])`` of index intervals; each sample covers one period.

    The stop time of an interval that ends with the last sample is that sample's time plus the
    last sample period, so a one-sample event lasts one period rather than zero.
    """
    t = np.asarray(t, dtype=float)
    arr = _as_intervals(intervals)
    dt_last = t[-1] - t[-2] if len(t) > 1 else 1.0
    t_ext = np.append(t, t[-1] + dt_last)
    return np.column_stack([t_ext[arr[:, 0]], t_ext[arr[:, 1]]]) if len(arr) else np.zeros((0, 2))


def overlap_matrix(a, b, tolerance: float = 0.0) -> np.ndarray:
    """(Ka, Kb) bool: time span ``a[i]`` overlaps ``b[j]`` dilated by ``tolerance`` on both sides.

    Spans are half-open, so with zero tolerance two spans that only touch do not overlap.
    """
    a = np.asarray(a, dtype=float).reshape(-1, 2)
    b = np.asarray(b, dtype=float).reshape(-1, 2)
    if tolerance < 0:
        raise ValueError(f"tolerance: must be >= 0, got {tolerance}")
    return (a[:, None, 0] < b[None, :, 1] + tolerance) & (b[None, :, 0] - tolerance < a[:, None, 1])


def ratio(num: int, den: int) -> float | None:
    """Num / den, or None where nothing was there to score (reported as JSON null)."""
    return float(num) / float(den) if den else None


def event_scores(predicted, truth, tolerance: float = 0.2) -> dict:
    """Event-level precision and recall of predicted time spans against true ones.

    A predicted span is a true positive if it overlaps some true span dilated by ``tolerance``;
    a true span is detected if some predicted span dilated by ``tolerance`` overlaps it (the
    same relation, read from the other side). Precision = true-positive predictions / all
    predictions; recall = detected true spans / all true spans; either is None if undefined.

    Parameters
    ----------
    predicted, truth : (K, 2) array_like of float
        Half-open time spans, s.
    tolerance : float
        Time tolerance, s.

    Returns
    -------
    dict
        ``n_predicted``, ``n_true``, ``tp_predicted``, ``tp_true``, ``precision``, ``recall``.
    """
    hit = overlap_matrix(predicted, truth, tolerance)
    n_pred, n_true = hit.shape
    tp_pred = int(hit.any(axis=1).sum()) if n_true else 0
    tp_true = int(hit.any(axis=0).sum()) if n_pred else 0
    return {
        "n_predicted": int(n_pred), "n_true": int(n_true),
        "tp_predicted": tp_pred, "tp_true": tp_true,
        "precision": ratio(tp_pred, n_pred), "recall": ratio(tp_true, n_true),
    }


def sample_scores(predicted, truth, valid=None) -> dict:
    """Sample-level confusion counts, precision and recall of two boolean sequences.

    Parameters
    ----------
    predicted, truth : (T,) array_like of bool
    valid : (T,) array_like of bool, optional
        Samples to score; the others are ignored.

    Returns
    -------
    dict
        ``tp``, ``fp``, ``fn``, ``tn``, ``precision``, ``recall`` (None if undefined).
    """
    p = np.asarray(predicted, dtype=bool)
    y = np.asarray(truth, dtype=bool)
    v = np.ones_like(p) if valid is None else np.asarray(valid, dtype=bool)
    tp = int((p & y & v).sum())
    fp = int((p & ~y & v).sum())
    fn = int((~p & y & v).sum())
    tn = int((~p & ~y & v).sum())
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn,
            "precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn)}


def coverage(spans, t, tolerance: float = 0.0, valid=None) -> float | None:
    """Fraction of the ``valid`` samples whose time lies in some span dilated by ``tolerance``.

    For the true spans this is the precision a prediction placed at random times in the valid
    samples would reach: the chance level against which an event precision must be read.
    """
    t = np.asarray(t, dtype=float)
    v = np.ones(len(t), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    spans = np.asarray(spans, dtype=float).reshape(-1, 2)
    inside = ((t[:, None] >= spans[None, :, 0] - tolerance)
              & (t[:, None] < spans[None, :, 1] + tolerance)).any(axis=1)
    return ratio(int((inside & v).sum()), int(v.sum()))
