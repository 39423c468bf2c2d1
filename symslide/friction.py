"""Sliding friction measured directly from a log: the FT sensor's lateral over axial force.

While the end-effector slides in full contact, the force-torque sensor between vehicle and
end-effector reads the contact force of the surface on the wheels (log format: ``ft_*`` at
(0, 0, h_ft) in B). Rotated into W by the logged pose and split along the surface normal n (the
metadata's ``surface.normal``, pointing at the vehicle; without one, minus the mean z_B over the
full-contact samples), its tangential component against the tip's tangential velocity over its
normal component is the friction coefficient the wheels show in that direction,

    mu = sum_k -(f_t,k · v̂_k) / sum_k N_k,      f_k = R_k f_FT,k,  N_k = f_k · n,  f_t,k = f_k - N_k n,

a ratio of sums, which noise in N does not bias the way a mean of ratios would. The split is in the
surface's frame, not the body's: on a compliant board the body tilts in full contact (the friction
couple presses the wheels unevenly), and the body-frame lateral reading then carries tan(tilt) of
the push (a 0.5 deg pitch read 0.0696 on a MuJoCo board of 0.060, which the surface frame gives to
four digits). Its confidence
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

from .bootstrap import ratio_of_sums, time_blocks
from .io.log import Log, LogError

__all__ = ["FrictionEstimate", "sliding_friction", "sliding_samples", "full_contact", "tip_velocity_body",
           "surface_normal", "DIRECTIONS"]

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


def tip_velocity_body(log: Log) -> np.ndarray:
    """Return the velocity of the end-effector tip (0, 0, h) in B, (n, 3), from pose and twist."""
    v_b = np.einsum("nji,nj->ni", log.rotation(), log.velocity())  # R^T v_W
    tip = np.array([0.0, 0.0, log.geometry.tip_height])
    return v_b + np.cross(log.omega(), tip)


def surface_normal(log: Log, contact: np.ndarray) -> np.ndarray:
    """Return the unit surface normal in W, pointing at the vehicle.

    The metadata's ``surface.normal``, else minus the mean z_B over the samples of ``contact``
    (in full contact the body lies along the surface, to within the wheels' differential
    penetration, which averages out over the slide).
    """
    surface = log.meta.get("surface") or {}
    if "normal" in surface:
        n = np.asarray(surface["normal"], dtype=float)
    else:
        n = -log.rotation()[contact][:, :, 2].mean(axis=0)
    return n / np.linalg.norm(n)


def _surface_components(log: Log, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the friction force against the tip's tangential velocity and the normal force, N.

    Per sample: the FT force in W split along the surface normal.
    """
    R = log.rotation()
    n = surface_normal(log, mask)
    f = np.einsum("nij,nj->ni", R, np.stack([log[c] for c in _FT], -1))
    v = np.einsum("nij,nj->ni", R, tip_velocity_body(log))
    push = f @ n
    f_t = f - push[:, None] * n
    v_t = v - (v @ n)[:, None] * n
    unit = v_t / np.maximum(np.linalg.norm(v_t, axis=1, keepdims=True), 1e-12)
    return -np.einsum("ni,ni->n", f_t, unit), push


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
    resist, push = _surface_components(log, mask)
    rng = np.random.default_rng(seed)
    mu, ci = ratio_of_sums(resist, push, time_blocks(mask, log.t, block_s), rng, n_boot)
    v_body = tip_velocity_body(log)[:, :2]  # the direction labels are body axes
    axis = np.argmax(np.abs(v_body), axis=1)
    sign = np.sign(v_body[np.arange(len(v_body)), axis])
    per_direction = {}
    for name, (ax, sg) in zip(DIRECTIONS, ((0, 1), (0, -1), (1, 1), (1, -1))):
        sub = mask & (axis == ax) & (sign == sg)
        if sub.sum() >= min_samples:
            m, c = ratio_of_sums(resist, push, time_blocks(sub, log.t, block_s), rng, n_boot)
            per_direction[name] = {"mu": m, "ci": c, "samples": int(sub.sum())}
    settings = {"min_speed": min_speed, "min_push": min_push, "block_s": block_s, "n_boot": n_boot, "seed": seed}
    return FrictionEstimate(mu, ci, per_direction, int(mask.sum()), settings)
