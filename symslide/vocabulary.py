"""The shared vocabulary of every layer: the vehicle, rotations and the planar conventions.

The lowest layer of symslide (with :mod:`symslide.geometry` and :mod:`symslide.errors`): the
plant, the low-level blocks, the sensors, the controllers, the generated C and the closed loop
all speak it, so it imports nothing of symslide and needs only numpy (no derived model). The
old homes re-export these names (``symslide.sim.plant.Vehicle``,
``symslide.control.laws.planar_angle``, ``symslide.sim.lowlevel.to_planar``, ...), so code that
imports them from there keeps working.

Conventions (README): SI units, world frame z up, body frame B at the nominal CoM with z_B
toward the work surface. The planar system lives in the (x_B, z_B) plane; its angle, angular
rate and torque are positive about -y_B, so a spatial wrench (f_x, f_y, f_z, tau_x, tau_y,
tau_z) maps to the planar (f_x, f_z, -tau_y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Vehicle", "SPATIAL_AXES", "PLANAR_AXES", "to_planar", "from_planar", "planar_angle",
           "planar_quaternion", "quaternion_from_rotation", "shepperd_quaternion", "matvec"]

#: The six wrench axes, in B.
SPATIAL_AXES = ("f_x", "f_y", "f_z", "tau_x", "tau_y", "tau_z")
#: The planar system's three: tau about -y_B, as the planar model's omega.
PLANAR_AXES = ("f_x", "f_z", "tau")


@dataclass(frozen=True)
class Vehicle:
    """Mass properties. ``com_offset`` is the true CoM in B (the body frame is at the nominal one)."""

    mass: float = 4.04
    inertia: tuple = ((0.0784, 0.0, 0.0), (0.0, 0.0818, 0.0), (0.0, 0.0, 0.1534))
    com_offset: tuple = (0.0, 0.0, 0.0)
    gravity: float = 9.81

    def __post_init__(self):
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise ValueError(f"vehicle.mass: must be > 0, got {self.mass!r}")
        J = np.asarray(self.inertia, dtype=float)
        if J.shape != (3, 3) or not np.allclose(J, J.T) or np.any(np.linalg.eigvalsh(J) <= 0):
            raise ValueError(f"vehicle.inertia: must be a symmetric positive definite 3x3, got {self.inertia!r}")
        if not (np.isfinite(self.gravity) and self.gravity >= 0):
            raise ValueError(f"vehicle.gravity: must be >= 0, got {self.gravity!r}")

    @property
    def inertia_entries(self) -> np.ndarray:
        """(J_xx, J_yy, J_zz, J_xy, J_xz, J_yz) of the inertia tensor, the derived model's order."""
        J = np.asarray(self.inertia, dtype=float)
        return np.array([J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2]])


# --- the planar conventions ------------------------------------------------------------------
def to_planar(w6) -> np.ndarray:
    """(..., 6) spatial wrench in B -> (..., 3) planar (f_x, f_z, tau about -y_B) = (f_x, f_z, -tau_y).

    The sign follows the planar model, whose theta, omega and torque are about -y_B (DESIGN.md).
    """
    w6 = np.asarray(w6, dtype=float)
    return np.stack([w6[..., 0], w6[..., 2], -w6[..., 4]], axis=-1)


def from_planar(w3) -> np.ndarray:
    """(..., 3) planar wrench -> (..., 6) spatial wrench in B (zeros off the plane)."""
    w3 = np.asarray(w3, dtype=float)
    out = np.zeros(w3.shape[:-1] + (6,))
    out[..., 0], out[..., 2], out[..., 4] = w3[..., 0], w3[..., 1], -w3[..., 2]
    return out


def planar_angle(quat) -> float:
    """Planar body angle (about -y) of a quaternion that rotates about y only."""
    w, _, y, _ = np.asarray(quat, dtype=float)
    # libm's atan2 (math), as the generated C calls it: numpy's may use other (SIMD) variants.
    return float(-2.0 * math.atan2(float(y), float(w)))


def planar_quaternion(theta: float) -> np.ndarray:
    """Return the quaternion (w, x, y, z) of the planar angle ``theta`` (a rotation about -y_B)."""
    return np.array([np.cos(theta / 2), 0.0, -np.sin(theta / 2), 0.0])


# --- rotations -------------------------------------------------------------------------------
def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Return the unit quaternion (w, x, y, z) of a rotation matrix, with w >= 0."""
    q = shepperd_quaternion(np.asarray(R, float))
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def shepperd_quaternion(R: np.ndarray) -> np.ndarray:
    """Return the quaternion (w, x, y, z) of a rotation matrix by Shepperd's method, as computed.

    Neither normalized nor given the sign w >= 0 (:func:`quaternion_from_rotation` does both).
    """
    t = np.trace(R)
    if t > 0:
        s = 2 * np.sqrt(1 + t)
        return np.array([s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2 * np.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
    q = np.empty(4)
    q[0] = (R[k, j] - R[j, k]) / s
    q[1 + i] = s / 4
    q[1 + j] = (R[j, i] + R[i, j]) / s
    q[1 + k] = (R[k, i] + R[i, k]) / s
    return q


def matvec(A, x) -> np.ndarray:
    """Return A x summed left to right per row, as the compiled closed loop sums it.

    A BLAS matrix-vector product may fuse or reorder the sums, which moves the last bit.
    """
    return (np.asarray(A, dtype=float) * np.asarray(x, dtype=float)).sum(axis=-1)
