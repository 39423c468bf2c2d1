"""Derive the spatial 6-DoF vehicle with N wheel contacts against a plane of arbitrary pose.

Writes the rigid-body terms M, C v, g (paper, eq. em), the forward dynamics, the kinematics, the
per-wheel contact terms (gap, normal, rolling tangents, contact Jacobians) and the static
normal-force distribution in full contact for layouts of 2 to 6 wheels.
"""

import sympy as sp

from symslide.symbolic.contact import unit_wrench, wheel_contact
from symslide.symbolic.dynamics import forward_dynamics
from symslide.symbolic.export import Derivation
from symslide.symbolic.frames import norm, quat_to_rot, vec
from symslide.symbolic.program import Program
from symslide.symbolic.rigid_body import newton_euler_program, spatial_rigid_body

__all__ = ["derivation", "rigid_body_program", "kinematics_program", "wheel_contact_program", "normal_force_program"]

INTRO = """
Body frame B at the nominal CoM, z_B toward the work surface; world frame W with z up and
gravity (0, 0, -g). The twist $\\nu = (v, \\omega)$ is that of O_B, in B. The true CoM sits at
$r_c$ in B. The equations of motion are $M \\dot\\nu + C(\\nu)\\nu + g = w_a + w_e$ with the
contact wrench $w_e = \\sum_i J_{n,i}^T f_{n,i} + J_{t,i}^T f_{t,i}$.
"""


def rigid_body_program() -> Program:
    """Build the spatial N-wheel rigid body's Newton-Euler terms: M, C nu and gravity."""
    return newton_euler_program(
        spatial_rigid_body(), "rigid_body_spatial", "quat",
        doc="Mass matrix M, Coriolis term C(nu) nu and gravity term g of the body-frame "
            "Newton-Euler equations M nu' + C nu + g = w, for the twist nu = (v, omega) of O_B "
            "in B, the attitude quaternion (w, x, y, z) B -> W, mass, inertia about the CoM "
            "(J_xx, J_yy, J_zz, J_xy, J_xz, J_yz), CoM offset r_c in B, and gravity g.")


def kinematics_program() -> Program:
    """Build the spatial N-wheel kinematics: the pose's rate from the body twist."""
    q = sp.Matrix(sp.symbols("quat_w quat_x quat_y quat_z", real=True))
    v, w = vec("v"), vec("omega")
    R = quat_to_rot(q)
    qw, qx, qy, qz = q
    # q' = 1/2 q (x) (0, omega), omega in B.
    quat_dot = sp.Rational(1, 2) * sp.Matrix([
        -qx * w[0] - qy * w[1] - qz * w[2],
        qw * w[0] + qy * w[2] - qz * w[1],
        qw * w[1] - qx * w[2] + qz * w[0],
        qw * w[2] + qx * w[1] - qy * w[0],
    ])
    P = Program("kinematics_spatial", [("quat", q), ("nu", sp.Matrix.vstack(v, w))],
                doc="Position rate p_W' = R v (in W) and quaternion rate q' = q (x) (0, omega) / 2, "
                    "and the rotation R (B -> W).")
    P.output("p_dot", R * v)
    P.output("quat_dot", quat_dot)
    P.output("R", R)
    return P


def wheel_contact_program() -> Program:
    """Build one wheel's contact with the plane: gap, normal, rolling tangent, contact Jacobian."""
    p, q = vec("p"), sp.Matrix(sp.symbols("quat_w quat_x quat_y quat_z", real=True))
    c, r, s, n = vec("c"), vec("r"), vec("s"), vec("n")
    rho = sp.Symbol("rho", positive=True)
    P = Program(
        "wheel_contact_spatial",
        [("p", p), ("quat", q), ("centre", c), ("rho", sp.Matrix([rho])), ("rolling", r),
         ("surface_point", s), ("surface_normal", n)],
        doc="Contact of one wheel (centre, rim radius rho and rolling direction in B) with the "
            "plane through surface_point with outward normal surface_normal (W, any length), "
            "for the vehicle at position p (W) and attitude quat: signed gap, outward normal n in "
            "B, contact point, rolling tangent t1 and lateral tangent t2 = n x t1 (in B), and the "
            "contact Jacobians J_n (gap rate = J_n nu) and J_t (slip velocity = J_t nu).",
    )
    R = P.let("R", quat_to_rot(q), "Rotation B -> W and the unit outward normal in W.")
    nhat = P.let("nhat", n / norm(n))
    wc = wheel_contact(p, R, c, rho, r, s, nhat, let=P.let)
    P.output("gap", wc.gap)
    P.output("normal", wc.normal)
    P.output("point", wc.point)
    P.output("tangent1", wc.tangent1)
    P.output("tangent2", wc.tangent2)
    P.output("J_n", wc.J_n.T)
    P.output("J_t", wc.J_t)
    return P


def normal_force_program(n_wheels: int) -> Program:
    """Return static normal forces in full contact: the contact balances the wrench (f_r, m_r).

    In full contact the tip plane lies on the surface, so every normal is -z_B. Normal forces
    and the resultant tangential force T (acting at the contact points' centroid) must balance
    the net non-contact wrench w = (f_r, m_r) at the CoM; the yaw moment is carried by how the
    tangential forces share out, which does not affect the normals, so its row is left out.
    N = 3: five equations, five unknowns, one solution. N = 2: the normals cannot balance a
    moment about the wheel line; least squares, the residual is reported. N >= 4: statically
    indeterminate; the minimum-norm solution, which is the one of equal, linear wheel
    compliances under a rigid tip (forces affine in the contact coordinates).
    """
    pts = [vec(f"p{i + 1}") for i in range(n_wheels)]
    w = sp.Matrix(list(vec("f_r")) + list(vec("m_r")))
    P = Program(
        f"normal_forces_{n_wheels}",
        [("points", sp.Matrix.vstack(*pts)), ("wrench", w)],
        doc=f"Static normal forces f_n ({n_wheels}) and tangential resultant T (2) in full contact "
            f"for contact points (x, y, z per wheel, in B) and the net non-contact wrench "
            f"(f_r, m_r) at the CoM; residual is the unbalanced (F_z, M_x, M_y) (zero unless N = 2).",
    )
    down = sp.Matrix([0, 0, -1])
    centroid = P.let("centroid", sum(pts, sp.zeros(3, 1)) / n_wheels, "Centroid of the contact points.")
    cols = [unit_wrench(p, down) for p in pts]
    tx, ty = unit_wrench(centroid, sp.Matrix([1, 0, 0])), unit_wrench(centroid, sp.Matrix([0, 1, 0]))
    T = P.let("T", sp.Matrix([-w[0], -w[1]]), "Tangential resultant from the lateral balance.")
    rows = [2, 3, 4]  # F_z, M_x, M_y
    B = sp.Matrix([[col[r] for col in cols] for r in rows])
    b = sp.Matrix([-w[r] - tx[r] * T[0] - ty[r] * T[1] for r in rows])
    B = P.let("B", B, "Normal-force equilibrium B f_n = b (rows F_z, M_x, M_y).")
    b = P.let("b", b, latex="B")
    if n_wheels == 3:
        fn = B.adjugate() * b / B.det(method="berkowitz")
    elif n_wheels == 2:
        BtB = P.let("BtB", B.T * B, "Least squares: f_n = (B^T B)^{-1} B^T b.")
        fn = BtB.adjugate() * (B.T * b) / BtB.det(method="berkowitz")
    else:
        BBt = P.let("BBt", B * B.T, "Minimum norm: f_n = B^T (B B^T)^{-1} b.")
        fn = B.T * (BBt.adjugate() * b) / BBt.det(method="berkowitz")
    fn = P.let("fn", fn, "Normal forces.")
    P.output("f_n", fn)
    P.output("T", T)
    P.output("residual", B * fn - b)
    return P


def derivation() -> Derivation:
    """Build the spatial N-wheel derivation: rigid body, kinematics, contacts, normal forces."""
    d = Derivation("spatial", __file__, "Spatial vehicle with N wheel contacts", INTRO)
    rb = d.add(rigid_body_program())
    # Forward dynamics nu' = M^-1 (w - C nu - g), composed in casadi from the derived terms.
    d.add_function(forward_dynamics(rb, "forward_dynamics_spatial"),
                   "Forward dynamics $\\dot\\nu = M^{-1}(w - C\\nu - g)$ for the total applied "
                   "wrench w (actuation + contact) at O_B, in B.")
    d.add(kinematics_program())
    d.add(wheel_contact_program())
    for n in range(2, 7):
        d.add(normal_force_program(n))
    return d


if __name__ == "__main__":  # the same as `symslide derive --only spatial`
    from symslide.cli import main

    raise SystemExit(main(["derive", "--only", "spatial"]))
