"""Wheel-plane point contacts: gaps, normals, rolling tangents, contact Jacobians, static loads.

Each wheel is a sphere-like rim of radius rho around its centre c (in B); the work surface is a
plane through s with outward normal n (in W, pointing from the surface toward the vehicle).
The gap is the signed distance from the rim to the plane, the contact point is the rim point
nearest the plane, and the force the surface exerts on the vehicle is f_n n + f_t1 t1 + f_t2 t2,
with t1 the wheel's rolling direction projected on the plane and t2 = n x t1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import sympy as sp

from .frames import norm, skew

__all__ = ["WheelContact", "wheel_contact", "unit_wrench", "point_jacobian"]


@dataclass
class WheelContact:
    """Contact terms of one wheel, all in B except ``gap`` (a distance)."""

    gap: sp.Expr
    normal: sp.Matrix  # outward surface normal n, in B
    point: sp.Matrix  # contact point on the rim, in B
    tangent1: sp.Matrix  # rolling direction on the plane
    tangent2: sp.Matrix  # lateral direction n x t1
    J_n: sp.Matrix  # 1x6: gap rate = J_n nu
    J_t: sp.Matrix  # 2x6: tangential slip velocity = J_t nu


def point_jacobian(point: sp.Matrix) -> sp.Matrix:
    """3x6 map from the body twist (v, omega) to the velocity of a body point: v + omega x p."""
    return sp.Matrix.hstack(sp.eye(3), -skew(point))


def unit_wrench(point: sp.Matrix, direction: sp.Matrix) -> sp.Matrix:
    """Wrench at O_B of a unit force along ``direction`` at ``point``: (d, p x d) = J^T d."""
    return point_jacobian(point).T * direction


def _identity(name, value, note=""):
    return value


def wheel_contact(p_w: sp.Matrix, R: sp.Matrix, centre: sp.Matrix, rho: sp.Expr,
                  rolling: sp.Matrix, s_w: sp.Matrix, n_w: sp.Matrix,
                  let: Callable = _identity) -> WheelContact:
    """Contact of a wheel (centre, radius, rolling direction in B) with a plane (s, n in W).

    ``p_w`` and ``R`` are the position of O_B and the rotation B -> W; ``n_w`` is a unit normal.
    ``let(name, value, note)`` names intermediates (``Program.let``) so that documents and
    generated code show the derivation step by step; by default expressions are inlined.
    """
    n_b = let("nB", R.T * n_w, "Outward normal in B, gap, and the contact point (rim point nearest the plane).")
    gap = let("gap", n_w.dot(p_w + R * centre - s_w) - rho)
    point = let("x", centre - rho * n_b)
    t1 = let("u", rolling - n_b * n_b.dot(rolling), "Rolling tangent: the rolling direction projected on the plane; "
                                                    "lateral tangent t2 = n x t1.")
    t1 = let("t1", t1 / norm(t1))
    t2 = let("t2", n_b.cross(t1))
    Jp = point_jacobian(point)
    J_n = let("Jn", n_b.T * Jp, "Contact Jacobians: rows n^T, t1^T, t2^T of the contact-point velocity v + omega x x.")
    J_t = let("Jt", sp.Matrix.vstack(t1.T * Jp, t2.T * Jp))
    return WheelContact(gap=gap, normal=n_b, point=point, tangent1=t1, tangent2=t2, J_n=J_n, J_t=J_t)
