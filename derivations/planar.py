"""Derive the paper's planar two-wheel system (eq. 2wheelmodel) and its contacts.

The planar model is the spatial one restricted to the (x_B, z_B) plane, so both share every
equation; the planar angle theta and torque are positive about -y_B (see
``symslide.symbolic.rigid_body.PLANAR_SELECTION``), which makes tau_1 = k_n e_n restoring.
"""

import sympy as sp

from symslide.symbolic.contact import unit_wrench, wheel_contact
from symslide.symbolic.dynamics import forward_dynamics
from symslide.symbolic.export import Derivation
from symslide.symbolic.frames import norm, rot_y
from symslide.symbolic.program import Program
from symslide.symbolic.rigid_body import PLANAR_SELECTION, newton_euler_program, planar_rigid_body

__all__ = ["derivation", "rigid_body_program", "kinematics_program", "wheel_contact_program", "normal_force_program"]

INTRO = """
Planar twist $\\nu_S = (v_x, v_z, \\omega)$ of O_B in B, with $\\omega$ about $-y_B$; the
world plane is (x, z) of W, gravity along $-z$; the body angle $\\theta$ is about $-y$. Wheel 1
sits at $x_B = -r_d$, wheel 2 at $x_B = +r_d$. The equations of motion are
$M_S \\dot\\nu_S + C_S \\nu_S + g_S = w_B + w_C$ (the paper neglects gravity in this model;
here it is a parameter, set g = 0 to match).
"""

S = PLANAR_SELECTION


def rigid_body_program() -> Program:
    """Build the planar two-wheel rigid body's Newton-Euler terms: M, C nu and gravity."""
    return newton_euler_program(
        planar_rigid_body(), "rigid_body_planar", "theta",
        doc="Planar M_S, C_S nu_S and gravity term for the twist (v_x, v_z, omega) in B, body "
            "angle theta (about -y), mass, inertia J_yy about the CoM, CoM offset (r_c_x, r_c_z) "
            "in B and gravity g.")


def kinematics_program() -> Program:
    """Build the planar two-wheel kinematics: the pose's rate from the body twist."""
    theta = sp.Symbol("theta", real=True)
    nu = sp.Matrix(sp.symbols("v_x v_z omega", real=True))
    R = rot_y(-theta)
    v_w = R * (PLANAR_SELECTION * nu)[:3, :]
    P = Program("kinematics_planar", [("theta", sp.Matrix([theta])), ("nu", nu)],
                doc="Pose rate (x', z', theta') in the world plane for the planar twist in B.")
    P.output("pose_dot", sp.Matrix([v_w[0], v_w[2], nu[2]]))
    return P


def _spatial_pose(x, z, theta):
    return sp.Matrix([x, 0, z]), rot_y(-theta)


def wheel_contact_program() -> Program:
    """Build one wheel's contact with the plane: gap, normal, rolling tangent, contact Jacobian."""
    x, z, theta = sp.symbols("x z theta", real=True)
    cx, cz, sx, sz, nx, nz = sp.symbols("c_x c_z s_x s_z n_x n_z", real=True)
    rho = sp.Symbol("rho", positive=True)
    P = Program(
        "wheel_contact_planar",
        [("pose", sp.Matrix([x, z, theta])), ("centre", sp.Matrix([cx, cz])),
         ("rho", sp.Matrix([rho])), ("surface_point", sp.Matrix([sx, sz])),
         ("surface_normal", sp.Matrix([nx, nz]))],
        doc="Planar contact of one wheel (centre (x, z) in B, rim radius rho) with the surface "
            "line through surface_point with outward normal surface_normal (world plane): gap, "
            "outward normal and contact point in B (x, z), tangent along the line, and the "
            "Jacobians J_n and J_t (1 x 3, for nu_S).",
    )
    p, R = _spatial_pose(x, z, theta)
    n3 = sp.Matrix([nx, 0, nz])
    nhat = P.let("nhat", n3 / norm(n3), "Unit outward normal, in the world plane.")
    wc = wheel_contact(p, R, sp.Matrix([cx, 0, cz]), rho, sp.Matrix([1, 0, 0]),
                       sp.Matrix([sx, 0, sz]), nhat, let=P.let)
    P.output("gap", wc.gap)
    P.output("normal", sp.Matrix([wc.normal[0], wc.normal[2]]))
    P.output("point", sp.Matrix([wc.point[0], wc.point[2]]))
    P.output("tangent", sp.Matrix([wc.tangent1[0], wc.tangent1[2]]))
    # Jacobians for the planar twist: the spatial ones times the planar selection.
    P.output("J_n", (wc.J_n * S).T)
    P.output("J_t", (wc.J_t[0, :] * S).T)
    return P


def normal_force_program() -> Program:
    """Return static normal forces in planar full contact: three equations, three unknowns."""
    x1, z1, x2, z2 = sp.symbols("x_1 z_1 x_2 z_2", real=True)
    fx, fz, tau = sp.symbols("f_x f_z tau", real=True)
    P = Program(
        "normal_forces_planar",
        [("points", sp.Matrix([x1, z1, x2, z2])), ("wrench", sp.Matrix([fx, fz, tau]))],
        doc="Static normal forces (f_n1, f_n2) and tangential resultant T in planar full contact "
            "for the contact points (x, z in B) and the net non-contact planar wrench "
            "(f_x, f_z, tau) at the CoM, tau about -y_B.",
    )
    down, along = sp.Matrix([0, 0, -1]), sp.Matrix([1, 0, 0])
    p1, p2 = sp.Matrix([x1, 0, z1]), sp.Matrix([x2, 0, z2])
    centre = (p1 + p2) / 2
    cols = [S.T * unit_wrench(p1, down), S.T * unit_wrench(p2, down), S.T * unit_wrench(centre, along)]
    A = P.let("A", sp.Matrix.hstack(*cols), "Equilibrium A (f_n1, f_n2, T) + w = 0.")
    sol = P.let("lam", A.adjugate() * (-sp.Matrix([fx, fz, tau])) / A.det(method="berkowitz"), latex="A")
    P.output("f_n", sol[:2, :])
    P.output("T", sol[2, :])
    return P


def derivation() -> Derivation:
    """Build the planar two-wheel derivation: rigid body, kinematics, contacts, normal forces."""
    d = Derivation("planar", __file__, "Planar two-wheel system", INTRO)
    rb = d.add(rigid_body_program())
    d.add(kinematics_program())
    d.add(wheel_contact_program())
    d.add(normal_force_program())
    d.add_function(forward_dynamics(rb, "forward_dynamics_planar"),
                   "Planar forward dynamics $\\dot\\nu_S = M_S^{-1}(w - C_S\\nu_S - g_S)$.")
    return d


if __name__ == "__main__":  # the same as `symslide derive --only planar`
    from symslide.cli import main

    raise SystemExit(main(["derive", "--only", "planar"]))
