"""Where the model and the measurement disagree: residuals per channel and region vs the noise floor.

A residual channel's *gap* is the RMS of its multi-step-ahead prediction error; divided by the
channel's noise floor (estimated from the data, :func:`~symslide.discrepancy.base.noise_floor`)
it is a z-like ratio: about 1 where the model explains the channel down to its noise, larger
where it does not. :func:`localize` breaks the ratio down by region: time segments, contact
modes (free flight, partial contact, full contact), static vs sliding, acceleration level.
:func:`window_regimes` labels whole prediction windows by contact regime (a touch-down or
lift-off inside the window, free flight, partial contact, full contact static or sliding), for
the workflow's regime-aware time-series split.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..io.log import Log

__all__ = ["regions", "localize", "gap_per_channel", "window_regimes", "REGIMES"]


#: Tangential speed (m/s) from which full contact counts as sliding.
SLIDE_SPEED = 0.02


def _tangential_speed(log: Log) -> np.ndarray:
    """Per sample: speed in the body's x-y plane (the tip plane), m/s."""
    v_b = np.einsum("tji,tj->ti", log.rotation(), log.velocity())
    return np.hypot(v_b[:, 0], v_b[:, 1])


def regions(log: Log, n_segments: int = 6, delta_F: float = 1.0) -> dict[str, np.ndarray]:
    """Boolean masks over the log's samples: time segments, contact modes, sliding, acceleration."""
    T = log.n_samples
    t = log.t
    out: dict[str, np.ndarray] = {}
    edges = np.linspace(t[0], t[-1], n_segments + 1)
    for i in range(n_segments):
        out[f"t {edges[i]:.1f}-{edges[i + 1]:.1f} s"] = (t >= edges[i]) & (t <= edges[i + 1])
    names = [f"fn_{i + 1}" for i in range(log.n_wheels)]
    if log.has(*names):
        fn = log.normal_forces()
        loaded = fn > delta_F
        out["free flight"] = np.asarray(~loaded.any(axis=1))
        out["partial contact"] = np.asarray(loaded.any(axis=1) & ~loaded.all(axis=1))
        full = np.asarray(loaded.all(axis=1))
        out["full contact"] = full
    else:
        full = np.ones(T, bool)
    speed = _tangential_speed(log)
    out["contact, static"] = full & (speed < SLIDE_SPEED)
    out["contact, sliding"] = full & (speed >= SLIDE_SPEED)
    acc = np.gradient(log.velocity(), t, axis=0)
    a = np.linalg.norm(acc, axis=1)
    out["|a| < 0.3 m/s^2"] = a < 0.3
    out["|a| 0.3-1 m/s^2"] = (a >= 0.3) & (a < 1.0)
    out["|a| >= 1 m/s^2"] = a >= 1.0
    return out


#: Window regimes of :func:`window_regimes`, in the order they are reported.
REGIMES = ("touch-down / lift-off", "free flight", "partial contact", "contact, static", "contact, sliding",
           "contact, load change")

#: Rows averaged at each end of a window to tell a load change from pressure noise.
_END_ROWS = 5


def window_regimes(log: Log, starts, horizon: int, delta_F: float = 1.0, v_slide: float = SLIDE_SPEED) -> list[str]:
    """Return the contact regime of each prediction window (log rows ``start .. start + horizon``).

    ``touch-down / lift-off``: some wheel's pressure reading is below ``delta_F`` and above
    ``2 delta_F`` inside the window (it lands or lifts; the factor 2 keeps a reading that noise
    moves around ``delta_F`` from counting); otherwise the wheels' loading decides ("free
    flight": none above ``delta_F``, "partial contact": some) and, with every wheel loaded, the
    median tangential speed of the window ("contact, sliding" from ``v_slide`` m/s, else
    "contact, static"), unless some wheel's load moves by more than ``delta_F`` from the window's
    first rows to its last (the means of :data:`_END_ROWS` rows; "contact, load change": a push
    onset, a slide starting, reversing or stopping, where contact damping and a pressure delay
    act, so that the split holds some of them out). A log without pressure columns is taken to be
    in contact throughout.
    """
    starts = np.asarray(starts, dtype=int)
    names = [f"fn_{i + 1}" for i in range(log.n_wheels)]
    fn = log.normal_forces() if log.has(*names) else None
    speed = _tangential_speed(log)
    out = []
    for s in starts:
        rows = slice(int(s), int(s) + int(horizon) + 1)
        if fn is not None:
            f = fn[rows]
            if np.any((f.min(axis=0) < delta_F) & (f.max(axis=0) > 2 * delta_F)):
                out.append(REGIMES[0])
                continue
            loaded = np.median(f, axis=0) > delta_F
            if not loaded.any():
                out.append(REGIMES[1])
                continue
            if not loaded.all():
                out.append(REGIMES[2])
                continue
            if np.any(np.abs(f[-_END_ROWS:].mean(axis=0) - f[:_END_ROWS].mean(axis=0)) > delta_F):
                out.append(REGIMES[5])
                continue
        out.append(REGIMES[4] if np.median(speed[rows]) >= v_slide else REGIMES[3])
    return out


def gap_per_channel(residuals: dict[str, np.ndarray]) -> dict[str, float]:
    """RMS of each channel's residuals (any shape), in the channel's units."""
    return {c: float(np.sqrt(np.mean(np.asarray(r) ** 2))) for c, r in residuals.items()}


def localize(log: Log, residuals: dict[str, np.ndarray], samples: np.ndarray, floors: dict[str, float],
             threshold: float = 3.0, min_samples: int = 20, window_weights=None) -> dict:
    """Per channel and region: gap / noise floor over the scored samples in the region.

    Parameters
    ----------
    residuals : {channel: (W, h)} residuals of one parameter vector
    samples : (W, h) log rows of those residuals
    floors : {channel: noise floor}
    threshold : float
        Ratio above which the disagreement counts as significant.
    window_weights : (W,) array, optional
        Weights of the windows in ``overall`` (the workflow's: each window's compressed / plain
        held-out cost, :func:`~symslide.discrepancy.fit.window_weights`); the per-region table and
        ``overall_unweighted`` are not weighted.

    Returns
    -------
    dict
        ``table`` {region: {channel: ratio}} (regions with fewer than ``min_samples`` scored
        samples left out), ``significant`` [{channel, region, ratio}] sorted by ratio,
        ``overall`` {channel: ratio} (windows weighted), ``overall_unweighted``.
    """
    masks = regions(log)
    rows = samples.ravel()
    table: dict[str, dict[str, float]] = {}
    for name, mask in masks.items():
        sel = mask[rows]
        if sel.sum() < min_samples:
            continue
        table[name] = {c: float(np.sqrt(np.mean(np.asarray(r).ravel()[sel] ** 2)) / floors[c])
                       for c, r in residuals.items()}
    raw = {c: float(np.sqrt(np.mean(np.asarray(r) ** 2)) / floors[c]) for c, r in residuals.items()}
    overall = raw
    if window_weights is not None:
        w = np.asarray(window_weights, float)
        w = w / w.mean()
        overall = {c: float(np.sqrt(np.mean(w[:, None] * np.asarray(r) ** 2)) / floors[c])
                   for c, r in residuals.items()}
    found: list[dict[str, Any]] = [{"channel": c, "region": reg, "ratio": v}
                                   for reg, row in table.items() for c, v in row.items() if v > threshold]
    significant = sorted(found, key=lambda d: -d["ratio"])
    return {"table": table, "significant": significant, "overall": overall, "overall_unweighted": raw,
            "threshold": threshold}
