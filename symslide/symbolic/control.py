"""Control laws as sympy expressions: contact sensing, the normal-force law, motion and force loops.

The paper's Sec. "Control Framework to Enhance Passive Sliding": contact conditions from the
pressure sensors with margin delta_F, the hybrid motion/force control (eqs. motion, force,
torque) and its three-wheel extension tau_2 = sum_i k_ni e_ni n_i, generalized here to any N.

Conventions: an "edge" joins wheel i to wheel i+1 (counter-clockwise about z_B). Its normal-force
error is e = f_{i+1} - f_i and its torque direction n = z_B x (p_{i+1} - p_i) / |...|: a positive
torque along n loads wheel i and unloads wheel i+1, so tau = k e n drives e to zero. For three
wheels the paper labels each plane by the wheel opposite it: e_n1 is edge 2->3, e_n2 edge 3->1,
e_n3 edge 1->2. The planar system has one plane: e_n = f_n1 - f_n2 and n = -y_B.
"""

from __future__ import annotations

import sympy as sp

from .frames import norm

__all__ = [
    "indicator",
    "contact_flags",
    "hysteresis_flags",
    "edge_errors",
    "torque_directions",
    "normal_force_torque",
    "clamp",
    "vee",
    "attitude_error",
]


def indicator(condition) -> sp.Expr:
    """1 where ``condition`` holds, else 0."""
    return sp.Piecewise((1, condition), (0, True))


def clamp(x: sp.Expr, limit: sp.Expr) -> sp.Expr:
    """X saturated to [-limit, limit]."""
    return sp.Max(-limit, sp.Min(limit, x))


def contact_flags(fn: sp.Matrix, delta_F: sp.Expr) -> tuple[list[sp.Expr], sp.Expr, sp.Expr]:
    """Normal-force criterion: per-wheel contact flags (f_ni >= delta_F), all-in-contact, none."""
    flags = [indicator(f >= delta_F) for f in fn]
    full = sp.Mul(*flags)
    none = sp.Mul(*[1 - c for c in flags])
    return flags, full, none


def hysteresis_flags(fn: sp.Matrix, delta_F: sp.Expr, band: sp.Expr, previous: sp.Matrix) -> list[sp.Expr]:
    """Per-wheel contact flags with hysteresis around delta_F.

    A wheel that was unloaded (``previous`` 0) loads at f >= delta_F + band; one that was loaded
    unloads at f < delta_F - band. With band = 0 this is the paper's test f >= delta_F.
    """
    return [p * indicator(f >= delta_F - band) + (1 - p) * indicator(f >= delta_F + band)
            for f, p in zip(fn, previous)]


def edge_errors(fn: sp.Matrix) -> sp.Matrix:
    """Normal-force differences, one per plane: f_{i+1} - f_i for N >= 3; f_1 - f_2 for N = 2."""
    n = len(fn)
    if n == 2:
        return sp.Matrix([fn[0] - fn[1]])
    return sp.Matrix([fn[(i + 1) % n] - fn[i] for i in range(n)])


def torque_directions(points: list[sp.Matrix]) -> list[sp.Matrix]:
    """Return the unit torque direction of each plane, in the (x_B, y_B) plane (paper's n_i)."""
    z = sp.Matrix([0, 0, 1])
    n = len(points)
    # N = 2: the plane's error is f_1 - f_2, so the direction is z x (p1 - p2); else f_{i+1} - f_i.
    pairs = [(1, 0)] if n == 2 else [(i, (i + 1) % n) for i in range(n)]
    dirs = []
    for j, k in pairs:
        d = points[k] - points[j]
        d = sp.Matrix([d[0], d[1], 0])
        dirs.append(z.cross(d) / norm(d))
    return dirs


def normal_force_torque(errors: sp.Matrix, gains: sp.Matrix, directions: list[sp.Matrix]) -> sp.Matrix:
    """tau_2 = sum_i k_ni e_ni n_i (3-vector in B; its z component is zero)."""
    out = sp.zeros(3, 1)
    for e, k, n in zip(errors, gains, directions):
        out += k * e * n
    return out


def vee(S: sp.Matrix) -> sp.Matrix:
    """Return the vector of a skew-symmetric matrix."""
    return sp.Matrix([S[2, 1], S[0, 2], S[1, 0]])


def attitude_error(R: sp.Matrix, R_d: sp.Matrix) -> sp.Matrix:
    """Geometric attitude error e_R = vee(R_d^T R - R^T R_d) / 2 (Lee, Leok, McClamroch 2010)."""
    return vee(R_d.T * R - R.T * R_d) / 2
