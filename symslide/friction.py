"""Sliding friction measured directly from a log: the FT sensor's lateral over axial force.

While the end-effector slides in full contact, the force-torque sensor between vehicle and
end-effector reads the contact force of the surface on the wheels (log format: ``ft_*`` at
(0, 0, h_ft) in B). Its component against the sliding velocity over its axial component is the
friction coefficient the wheels show in that direction,

    mu = sum_k -(f_t,k · v̂_k) / sum_k N_k,      N_k = -ft_fz,k  (z_B points at the surface),

a ratio of sums, which noise in N does not bias the way a mean of ratios would. Its confidence
interval comes from a moving-block bootstrap over the sliding samples (the samples are strongly
correlated in time; resampling them one by one would give an interval far too narrow).

This is the direct estimate against which a fitted friction (the discrepancy workflow's nuisance
fit, the synthesis's sets) is checked. It is what the wheels show along the direction of sliding:
with anisotropic wheels (rolling and lateral coefficients) it is a mix of the two that depends on
the layout and the direction, reported per direction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .io.log import Log, LogError

__all__ = ["FrictionEstimate", "sliding_friction", "sliding_samples", "full_contact", "tip_velocity_body", "DIRECTIONS"]

#: Sliding directions in the body frame, by the dominant axis of the tip's tangential velocity.
DIRECTIONS = ("+x", "-x", "+y", "-y")

_FT = ("ft_fx", "ft_fy", "ft_fz")


@dataclass
class FrictionEstimate:
    """The sliding friction coefficient of a log, overall and per direction, with intervals.

    Attributes
    ----------
    mu : float
        Ratio-of-sums estimate over every sliding sample.
    ci : tuple of float
        Its 95 % moving-block bootstrap interval.
    per_direction : dict
        For each of `DIRECTIONS` with samples: ``{"mu", "ci", "samples"}``.
    samples : int
        Sliding samples used.
    settings : dict
        The selection and bootstrap settings.
    """

    mu: float
    ci: tuple[float, float]
    per_direction: dict[str, dict[str, Any]]
    samples: int
    settings: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Return the estimate as plain JSON-ready data."""
        return {"mu": self.mu, "ci": list(self.ci), "samples": self.samples,
                "per_direction": {k: {**v, "ci": list(v["ci"])} for k, v in self.per_direction.items()},
                "settings": dict(self.settings)}


def _rotations(log: Log) -> np.ndarray:
    w, x, y, z = (log[c] for c in ("quat_w", "quat_x", "quat_y", "quat_z"))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def tip_velocity_body(log: Log) -> np.ndarray:
    """Return the velocity of the end-effector tip (0, 0, h) in B, (n, 3), from pose and twist."""
    rot = _rotations(log)
    v_w = np.stack([log["vel_x"], log["vel_y"], log["vel_z"]], -1)
    v_b = np.einsum("nji,nj->ni", rot, v_w)
    omega = np.stack([log["omega_x"], log["omega_y"], log["omega_z"]], -1)
    tip = np.array([0.0, 0.0, log.geometry.tip_height])
    return v_b + np.cross(omega, tip)


def sliding_samples(log: Log, min_speed: float = 0.02, min_push: float | None = None) -> np.ndarray:
    """Return the mask of samples where the tip slides in contact.

    Parameters
    ----------
    log : Log
        A log with ``ft_fx``, ``ft_fy``, ``ft_fz``.
    min_speed : float
        Smallest tangential tip speed that counts as sliding, m/s (below it the wheels may stick,
        and friction is then below its sliding value).
    min_push : float, optional
        Smallest axial contact force, N; by default half the median axial force of the samples
        that push at all.

    Returns
    -------
    numpy.ndarray of bool
    """
    log.require(*_FT, analysis="the sliding-friction estimate")
    push = -np.asarray(log["ft_fz"], dtype=float)
    if min_push is None:
        pushing = push[push > 0.5]
        min_push = 0.5 * float(np.median(pushing)) if pushing.size else np.inf
    speed = np.hypot(*tip_velocity_body(log)[:, :2].T)
    return (push >= min_push) & (speed >= min_speed) & full_contact(log)


def full_contact(log: Log, delta_F: float = 1.0) -> np.ndarray:
    """Return the mask of samples with every wheel loaded, by the best evidence the log has.

    The controller's ``contact_mask`` where it ever reports contact (a controller without
    contact sensing, such as the impedance baseline, logs 0 throughout); else the pressure
    sensors ``fn_i`` above `delta_F`; else every sample.
    """
    n = log.geometry.n_wheels
    if "contact_mask" in log.columns and np.any(log["contact_mask"]):
        return np.asarray(log["contact_mask"]).astype(int) == (1 << n) - 1
    pressure = [f"fn_{i}" for i in range(1, n + 1)]
    if log.has(*pressure):
        return np.all(np.stack([log[c] for c in pressure]) > delta_F, axis=0)
    return np.ones(len(log), dtype=bool)


def _blocks(mask: np.ndarray, t: np.ndarray, block_s: float) -> list[np.ndarray]:
    """Group the samples where `mask` holds by consecutive time windows of `block_s` seconds.

    Windows of time, not runs of samples: the sliding samples come in short runs (the speed dips
    below the threshold at every reversal, a wheel's contact flickers), and the noise is correlated
    across those gaps, so a block must keep the neighbours of a gap together.
    """
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    window = np.floor((t[idx] - t[0]) / block_s).astype(np.int64)
    return np.split(idx, np.flatnonzero(np.diff(window)) + 1)


def _ratio(resist: np.ndarray, push: np.ndarray, blocks: list[np.ndarray], rng: np.random.Generator,
           n_boot: int) -> tuple[float, tuple[float, float]]:
    sums = np.array([[resist[b].sum(), push[b].sum()] for b in blocks])
    mu = float(sums[:, 0].sum() / sums[:, 1].sum())
    draws = rng.integers(0, len(blocks), size=(n_boot, len(blocks)))
    picked = sums[draws]  # (n_boot, n_blocks, 2)
    boot = picked[..., 0].sum(1) / picked[..., 1].sum(1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return mu, (float(lo), float(hi))


def sliding_friction(log: Log, *, min_speed: float = 0.02, min_push: float | None = None,
                     block_s: float = 0.5, n_boot: int = 2000, seed: int = 0,
                     min_samples: int = 20) -> FrictionEstimate:
    """Estimate the sliding friction coefficient from the FT sensor while sliding.

    Parameters
    ----------
    log : Log
        A log in the symslide format with the FT sensor's columns.
    min_speed : float
        Smallest tangential tip speed that counts as sliding, m/s.
    min_push : float, optional
        Smallest axial contact force, N (default: half the median push).
    block_s : float
        Length of the bootstrap's blocks, s (longer than the correlation time of the noise).
    n_boot : int
        Bootstrap resamples.
    seed : int
        Seed of the bootstrap.
    min_samples : int
        Fewest sliding samples for an estimate (overall and per direction).

    Returns
    -------
    FrictionEstimate

    Raises
    ------
    LogError
        When the log lacks the FT columns or has fewer than `min_samples` sliding samples; the
        message says how many there were and what the selection asked for.

    Examples
    --------
    >>> import symslide as ss
    >>> est = ss.sliding_friction(ss.data.virtual_experiment())
    >>> 0.0 < est.mu < 0.2 and est.ci[0] <= est.mu <= est.ci[1]
    True
    """
    mask = sliding_samples(log, min_speed=min_speed, min_push=min_push)
    if mask.sum() < min_samples:
        where = str(log.path) if log.path is not None else "<in-memory log>"
        raise LogError(f"{where}: {int(mask.sum())} samples slide in full contact (tip speed >= "
                       f"{min_speed} m/s, axial force >= min_push); the friction estimate needs {min_samples}")
    v_t = tip_velocity_body(log)[:, :2]
    unit = v_t / np.maximum(np.linalg.norm(v_t, axis=1, keepdims=True), 1e-12)
    f_t = np.stack([log["ft_fx"], log["ft_fy"]], -1)
    resist = -np.einsum("ni,ni->n", f_t, unit)
    push = -np.asarray(log["ft_fz"], dtype=float)
    rng = np.random.default_rng(seed)
    mu, ci = _ratio(resist, push, _blocks(mask, log.t, block_s), rng, n_boot)
    axis = np.argmax(np.abs(unit), axis=1)
    sign = np.sign(unit[np.arange(len(unit)), axis])
    per_direction = {}
    for name, (ax, sg) in zip(DIRECTIONS, ((0, 1), (0, -1), (1, 1), (1, -1))):
        sub = mask & (axis == ax) & (sign == sg)
        if sub.sum() >= min_samples:
            m, c = _ratio(resist, push, _blocks(sub, log.t, block_s), rng, n_boot)
            per_direction[name] = {"mu": m, "ci": c, "samples": int(sub.sum())}
    settings = {"min_speed": min_speed, "min_push": min_push, "block_s": block_s, "n_boot": n_boot, "seed": seed}
    return FrictionEstimate(mu, ci, per_direction, int(mask.sum()), settings)
