"""Derive the force-angle tip-over stability measure (paper, Sec. "Force-angle ...")."""

from symslide.symbolic.export import Derivation
from symslide.symbolic.force_angle import edge_measure_program

__all__ = ["derivation"]

INTRO = """
All vectors are in the body frame B (origin at the nominal CoM, z_B toward the surface).
Tip-over axis i joins contact point i to contact point i+1 (the last back to the first); for
the planar two-wheel system each axis runs through one wheel, normal to the plane of motion.
The whole-system measure is $\\alpha = \\min_i \\theta_i \\lVert d_i \\rVert \\lVert f_i^* \\rVert$,
with $f_r = f_a - g^B$ and $m_r = \\tau_a$ (paper, eq. fr_mr).
"""


def derivation() -> Derivation:
    """Build the force-angle derivation: the measure of one tip-over edge."""
    d = Derivation("force_angle", __file__, "Force-angle tip-over stability measure", INTRO)
    d.add(edge_measure_program())
    return d


if __name__ == "__main__":  # the same as `symslide derive --only force_angle`
    from symslide.cli import main

    raise SystemExit(main(["derive", "--only", "force_angle"]))
