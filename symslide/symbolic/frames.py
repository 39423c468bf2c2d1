"""Frames and vectors in sympy: skew matrices, quaternions, projections and unit vectors."""

from __future__ import annotations

import sympy as sp

__all__ = [
    "vec",
    "skew",
    "quat_to_rot",
    "rot_y",
    "unit",
    "norm",
    "perp_projector",
    "axis_projector",
]


def vec(name: str, n: int = 3, **assumptions) -> sp.Matrix:
    """Return a column of n real symbols ``name_0 .. name_{n-1}`` (``x, y, z`` suffixes for n = 3)."""
    suffix = ("x", "y", "z") if n == 3 else tuple(str(i) for i in range(n))
    return sp.Matrix([sp.Symbol(f"{name}_{s}", real=True, **assumptions) for s in suffix])


def skew(v: sp.Matrix) -> sp.Matrix:
    """[v]x such that skew(v) * w == v x w."""
    return sp.Matrix([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def quat_to_rot(q: sp.Matrix) -> sp.Matrix:
    """Rotation matrix B -> W of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return sp.Matrix(
        [
            [1 - 2 * (y**2 + z**2), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x**2 + z**2), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x**2 + y**2)],
        ]
    )


def rot_y(angle: sp.Expr) -> sp.Matrix:
    """Rotation about +y by ``angle``."""
    c, s = sp.cos(angle), sp.sin(angle)
    return sp.Matrix([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def norm(v: sp.Matrix) -> sp.Expr:
    """Return the Euclidean norm of a column vector."""
    return sp.sqrt(sum(x**2 for x in v))


def unit(v: sp.Matrix) -> sp.Matrix:
    """V / ||v||, the paper's hat operator (for v != 0)."""
    return v / norm(v)


def perp_projector(a_hat: sp.Matrix) -> sp.Matrix:
    """I - a a^T: removes the component along the unit vector a."""
    return sp.eye(3) - a_hat * a_hat.T


def axis_projector(a_hat: sp.Matrix) -> sp.Matrix:
    """Return the projector a a^T, which keeps the component along the unit vector a."""
    return a_hat * a_hat.T
