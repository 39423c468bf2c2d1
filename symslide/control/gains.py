"""Controller gains and limits, with the paper's values as defaults."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import numpy as np

__all__ = ["Gains"]


@dataclass(frozen=True)
class Gains:
    """Gains of the hybrid motion/force law and the baseline impedance.

    Motion, force and attitude gains follow the baseline impedance controller of the paper's
    platform (the virtual experiment's metadata); k_n = 0.5, tau_max = 5 N m and delta_F = 1 N
    are the paper's. The extended law's terms (issue 16) default to the paper's law:
    ``k_n_recovery`` (k_n in tip-over; None: k_n), ``k_rate`` (tilt-rate damping in contact,
    N m s/rad), ``k_In`` (integral of e_n per plane, anti-windup at tau_max, 1/s), ``mu_hat``
    (friction-couple feedforward h mu_hat f_d (e_z x v_hat)), ``slide_speed_eps`` (m/s, the smoothing
    of v_hat = v_t / sqrt(|v_t|^2 + eps^2)) and ``hysteresis`` (N, the band around delta_F).
    """

    k_p: tuple = (20.0, 20.0, 30.0)
    k_d: tuple = (12.0, 12.0, 15.0)
    k_R: tuple = (6.0, 6.0, 3.0)
    k_w: tuple = (0.8, 0.8, 0.5)
    k_f: float = 0.4
    k_I: float = 2.0
    k_n: float | tuple = 0.5
    tau_max: float | tuple = 5.0
    delta_F: float = 1.0
    k_n_recovery: float | tuple | None = None
    k_rate: float = 0.0
    k_In: float = 0.0
    mu_hat: float = 0.0
    slide_speed_eps: float = 0.02
    hysteresis: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            if getattr(self, f.name) is None:  # k_n_recovery: the same as k_n
                continue
            v = np.atleast_1d(np.asarray(getattr(self, f.name), dtype=float))
            if not np.all(np.isfinite(v)):
                raise ValueError(f"controller.{f.name}: must be finite, got {getattr(self, f.name)!r}")
            if f.name != "delta_F" and np.any(v < 0):
                raise ValueError(f"controller.{f.name}: gains must be >= 0, got {getattr(self, f.name)!r}")
            if f.name in ("k_p", "k_d", "k_R", "k_w") and v.size != 3:
                raise ValueError(f"controller.{f.name}: three values (x, y, z), got {getattr(self, f.name)!r}")
        if np.any(np.atleast_1d(self.tau_max) <= 0):
            raise ValueError(f"controller.tau_max: must be > 0, got {self.tau_max!r}")
        if not self.slide_speed_eps > 0:
            raise ValueError(f"controller.slide_speed_eps: must be > 0 (m/s), got {self.slide_speed_eps!r}")

    def per_plane(self, n_planes: int) -> np.ndarray:
        """Return k_n for each of ``n_planes`` planes (one gain broadcast, or one per plane).

        Raises
        ------
        ValueError
            When k_n has another number of gains.
        """
        return _broadcast("k_n", self.k_n, n_planes)

    def recovery_per_plane(self, n_planes: int) -> np.ndarray:
        """Return the tip-over (recovery) k_n per plane: ``k_n_recovery``, or k_n where it is None.

        Raises
        ------
        ValueError
            When k_n_recovery has another number of gains.
        """
        if self.k_n_recovery is None:
            return self.per_plane(n_planes)
        return _broadcast("k_n_recovery", self.k_n_recovery, n_planes)

    def torque_limit(self) -> np.ndarray:
        """Return the torque saturation (3,) per body axis, N m."""
        return np.broadcast_to(np.asarray(self.tau_max, dtype=float), (3,)).copy()

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "controller") -> "Gains":
        """Build gains from a mapping (a scenario's ``[controller]`` table; lists become tuples).

        Raises
        ------
        ValueError
            On an unknown key (``where`` names the table).
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)

    def to_dict(self) -> dict:
        """Return the gains as a plain mapping (tuples as lists), the inverse of :meth:`from_dict`."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items() if v is not None}


def _broadcast(name: str, value, n_planes: int) -> np.ndarray:
    k = np.atleast_1d(np.asarray(value, dtype=float))
    if k.size == 1:
        return np.full(n_planes, k[0])
    if k.size != n_planes:
        raise ValueError(f"controller.{name}: {k.size} gains for {n_planes} planes")
    return k
