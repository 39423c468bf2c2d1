"""The controller block: what a high-level controller sees, what it returns, and its shell."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Measurements", "ControlOutput", "Controller"]


@dataclass
class Measurements:
    """What the high-level controller receives at one tick (spatial convention).

    Pose and twist come from the state estimator; ``est_wrench`` from the low-level system's
    external wrench estimator (in B); ``pressure`` from the wheel sensors (N,), possibly noisy
    or non-finite; references in W.
    """

    t: float
    position: np.ndarray  # (3,) W
    quaternion: np.ndarray  # (4,) B -> W
    velocity: np.ndarray  # (3,) W
    omega: np.ndarray  # (3,) B
    est_wrench: np.ndarray  # (6,) B
    pressure: np.ndarray  # (N,)
    ref_position: np.ndarray
    ref_velocity: np.ndarray
    ref_acceleration: np.ndarray
    ref_quaternion: np.ndarray
    ref_force: float


@dataclass
class ControlOutput:
    """The wrench (6,) in B about O_B, gravity compensation included, and what the controller decided."""

    wrench: np.ndarray
    mode: int  # 0 free flight, 1 tip-over (recovery), 2 full contact (avoidance)
    contact_mask: int  # bit i-1 set where wheel i is judged in contact
    fault: bool = False  # some input was not finite: outputs computed with it replaced
    info: dict = field(default_factory=dict)


class Controller:
    """Base of the controllers: holds the integral state and sanitizes inputs (the shell).

    Subclasses implement ``_law(meas, fault) -> ControlOutput`` with the derived expressions.
    """

    name = "controller"
    rate_hz = 100.0

    def reset(self) -> None:
        """Zero the integral state."""
        self.integral = 0.0

    def __call__(self, meas: Measurements) -> ControlOutput:
        """Run one control step: sanitize ``meas`` (faults flagged), then the control law."""
        fields = ("position", "quaternion", "velocity", "omega", "est_wrench", "pressure",
                  "ref_position", "ref_velocity", "ref_acceleration", "ref_quaternion")
        fault = False
        clean = {}
        for key in fields:
            value = np.asarray(getattr(meas, key), dtype=float)
            bad = ~np.isfinite(value)
            if bad.any():
                fault = True
                # A reading we cannot trust counts as no load (pressure) or no information (0).
                value = np.where(bad, 0.0, value)
                if key in ("quaternion", "ref_quaternion") and not np.any(value):
                    value = np.array([1.0, 0, 0, 0])
            clean[key] = value
        ref_force = float(meas.ref_force) if np.isfinite(meas.ref_force) else 0.0
        fault |= not np.isfinite(meas.ref_force)
        sanitized = Measurements(t=meas.t, ref_force=ref_force, **clean)
        return self._law(sanitized, fault)

    def _law(self, meas: Measurements, fault: bool) -> ControlOutput:  # pragma: no cover
        raise NotImplementedError
