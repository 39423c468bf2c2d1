"""The force-angle tip-over stability measure about one tip-over axis, as a symbolic program.

Follows the paper's Sec. "Force-angle tip-over stability measure" (after Papadopoulos and Rey)
term by term, keeping the equivalent moment couple and the ||d|| ||f*|| weighting.

References
----------
E. G. Papadopoulos, D. A. Rey, "A new measure of tipover stability margin for mobile
manipulators", ICRA 1996.
"""

from __future__ import annotations

import sympy as sp

from .frames import norm, vec
from .program import Program

__all__ = ["edge_measure_program"]

# Below this resultant magnitude the direction of f* is undefined (and its squared norm would
# underflow); dividing by the floor instead makes theta, ||d|| ||f*|| and the measure 0 there.
TINY = sp.Float(1e-150)


def edge_measure_program() -> Program:
    """Derive the force-angle terms about the tip-over axis from ``q0`` to ``q1``.

    Inputs are the axis end points ``q0 = p_i`` and ``q1 = p_{i+1}`` in B, the resultant force
    ``f_r = f_a - g^B`` and moment ``m_r = tau_a`` at the CoM, in B.
    """
    q0, q1, f_r, m_r = vec("q0"), vec("q1"), vec("f_r"), vec("m_r")
    P = Program(
        "edge_measure",
        [("q0", q0), ("q1", q1), ("f_r", f_r), ("m_r", m_r)],
        doc=(
            "Force-angle measure about the tip-over axis a = q1 - q0 for the resultant force "
            "f_r and moment m_r at the CoM (all in B): theta, its sign sigma, ||d||, ||f*|| and "
            "the axis' contribution theta ||d|| ||f*|| to alpha = min over axes."
        ),
    )
    a = P.let("a", q1 - q0, "Tip-over axis $a_i = p_{i+1} - p_i$ and its unit vector.")
    a_hat = P.let("ahat", a / norm(a), latex="a")
    l_vec = P.let("l", q1 - a_hat * a_hat.dot(q1), "Normal from the CoM to the axis, "
                                                   "$l_i = (I - \\hat a_i \\hat a_i^T) p_{i+1}$.")
    l_norm = P.let("lnorm", norm(l_vec), latex="l")
    l_hat = P.let("lhat", l_vec / l_norm, latex="l")
    f = P.let("f", f_r - a_hat * a_hat.dot(f_r), "Force and moment components that act about the axis: $f_i = (I - "
                                                 "\\hat a \\hat a^T) f_r$, $m_i = \\hat a \\hat a^T m_r$.")
    m = P.let("m", a_hat * a_hat.dot(m_r), latex="f")
    f_m = P.let("fm", l_hat.cross(m) / l_norm, "Member at the CoM of the couple equivalent to $m_i$: $f_{mi} = \\hat "
                                               "l_i \\times m_i / \\lVert l_i \\rVert$.")
    f_star = P.let("fstar", f + f_m, "Resultant about the axis, $f_i^* = f_i + f_{mi}$.")
    f_star_norm = P.let("fstarnorm", norm(f_star), latex="fstar")
    f_hat = P.let("fhat", f_star / sp.Max(f_star_norm, TINY), latex="fstar")
    side = P.let("side", f_hat.cross(l_hat).dot(a_hat), "Sign: $\\sigma_i = +1$ where $(\\hat f_i^* \\times \\hat "
                                                        "l_i) \\cdot \\hat a_i > 0$ (inside the support pattern), "
                                                        "$-1$ otherwise.")
    sigma = P.let("sigma", sp.Piecewise((1, side > 0), (-1, True)), latex="side")
    cos_angle = P.let("cosang", f_hat.dot(l_hat), "The paper's candidate angle $\\theta_i = \\sigma_i "
                                                  "\\cos^{-1}(\\hat f_i^* \\cdot \\hat l_i)$; since $f_i^*$ and "
                                                  "$l_i$ are both normal to $a_i$, the same angle is "
                                                  "$\\operatorname{atan2}((f_i^* \\times l_i) \\cdot \\hat a_i,\\ "
                                                  "f_i^* \\cdot l_i)$, which keeps full precision next to the "
                                                  "critical angle 0.")
    theta_paper = P.let("thetapaper", sigma * sp.acos(sp.Max(-1, sp.Min(1, cos_angle))), latex="cosang")
    theta = P.let("theta", sp.atan2(f_star.cross(l_vec).dot(a_hat), f_star.dot(l_vec)), latex="cosang")
    d = P.let("d", -l_vec + f_hat * l_vec.dot(f_hat),
              "Shortest vector from the axis to the line of $f_i^*$, $d_i = -l_i + (l_i^T \\hat f_i^*) \\hat f_i^*$, "
              "and the axis' measure $\\theta_i \\lVert d_i \\rVert \\lVert f_i^* \\rVert$; $\\alpha = \\min_i$ of it.")
    d_norm = P.let("dnorm", norm(d), latex="d")
    measure = P.let("measure", theta * d_norm * f_star_norm, latex="d")
    for name, value in [
        ("theta", theta), ("sigma", sigma), ("d_norm", d_norm), ("f_star_norm", f_star_norm),
        ("measure", measure), ("theta_paper", theta_paper), ("l", l_vec), ("f_star", f_star),
        ("f_m", f_m),
    ]:
        P.output(name, value)
    return P
