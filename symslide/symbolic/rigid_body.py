"""Body-frame Newton-Euler equations M v' + C v + g = w of a rigid vehicle, derived from its energy.

The vehicle's body frame B sits at the nominal CoM; the true CoM is at ``r_c`` in B (zero
nominally), so a CoM offset is part of the model rather than a patch on top of it. With the
body-frame twist ``nu = (v, omega)`` of O_B and the kinetic energy

    T = 1/2 m |v + omega x r_c|^2 + 1/2 omega^T J_c omega,

the momenta are ``p = dT/dv`` and ``L = dT/domega``, and Kirchhoff's equations in a moving frame
give ``d/dt p + omega x p = F`` and ``d/dt L + omega x L + v x p = tau``. Hence
``M = d^2 T / d nu^2`` and ``C(nu) nu = (omega x p, omega x L + v x p)``.

References
----------
R. M. Murray, Z. Li, S. S. Sastry, "A Mathematical Introduction to Robotic Manipulation", 1994,
Ch. 4 (body-frame dynamics of a rigid body).
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .frames import quat_to_rot, rot_y, vec
from .program import Program

__all__ = ["RigidBody", "spatial_rigid_body", "planar_rigid_body", "PLANAR_SELECTION", "newton_euler_program"]


@dataclass
class RigidBody:
    """Symbols and expressions of a body-frame rigid-body model."""

    nu: sp.Matrix  # body twist
    M: sp.Matrix  # mass matrix
    Cv: sp.Matrix  # Coriolis/centrifugal term C(nu) nu
    g: sp.Matrix  # gravity term (on the left-hand side, as in the paper)
    params: dict[str, sp.Matrix]  # named parameter symbols
    attitude: sp.Matrix  # attitude symbols (quaternion, or the planar angle)
    R: sp.Matrix  # rotation B -> W


def _inertia_symbols() -> tuple[sp.Matrix, sp.Matrix]:
    """Symmetric inertia about the CoM, from its six independent entries."""
    Jxx, Jyy, Jzz, Jxy, Jxz, Jyz = sp.symbols("J_xx J_yy J_zz J_xy J_xz J_yz", real=True)
    J = sp.Matrix([[Jxx, Jxy, Jxz], [Jxy, Jyy, Jyz], [Jxz, Jyz, Jzz]])
    return J, sp.Matrix([Jxx, Jyy, Jzz, Jxy, Jxz, Jyz])


def _newton_euler(v, w, m, J, r_c, R, gravity):
    nu = sp.Matrix.vstack(v, w)
    vc = v + w.cross(r_c)
    T = sp.Rational(1, 2) * m * vc.dot(vc) + sp.Rational(1, 2) * (w.T * J * w)[0]
    M = sp.hessian(T, list(nu)).applyfunc(sp.expand)
    p = sp.Matrix([sp.diff(T, s) for s in v])
    L = sp.Matrix([sp.diff(T, s) for s in w])
    Cv = sp.Matrix.vstack(w.cross(p), w.cross(L) + v.cross(p)).applyfunc(sp.expand)
    # Gravity m*(0,0,-g) acts at the true CoM; the paper keeps it on the left-hand side.
    f_g = R.T * sp.Matrix([0, 0, -m * gravity])
    g = -sp.Matrix.vstack(f_g, r_c.cross(f_g))
    return nu, M, Cv, g


def spatial_rigid_body() -> RigidBody:
    """Return the 6-DoF vehicle: twist (v, omega) in B, attitude as a unit quaternion B -> W."""
    v, w = vec("v"), vec("omega")
    m, gravity = sp.symbols("m g", positive=True)
    J, J_entries = _inertia_symbols()
    r_c = vec("r_c")
    q = sp.Matrix(sp.symbols("quat_w quat_x quat_y quat_z", real=True))
    R = quat_to_rot(q)
    nu, M, Cv, g = _newton_euler(v, w, m, J, r_c, R, gravity)
    params = {"m": sp.Matrix([m]), "J": J_entries, "r_c": r_c, "g": sp.Matrix([gravity])}
    return RigidBody(nu=nu, M=M, Cv=Cv, g=g, params=params, attitude=q, R=R)


# Planar twist (v_x, v_z, omega) -> spatial twist: the plane is (x_B, z_B) and the planar angle
# (and torque) is positive about -y_B, so that tau_1 = k_n e_n with e_n = f_n1 - f_n2 restores
# full contact (wheel 1 at x_B = -r_d, wheel 2 at +r_d, surface along +z_B).
PLANAR_SELECTION = sp.Matrix(
    [[1, 0, 0], [0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, -1], [0, 0, 0]]
)


def planar_rigid_body() -> RigidBody:
    """Return the paper's planar 3-DoF system, the spatial model restricted to the (x_B, z_B) plane.

    The attitude is the planar angle ``theta`` of B in the world plane (x_W, z_W), positive
    about -y_W; the CoM offset lies in the plane, ``r_c = (r_c_x, 0, r_c_z)``.
    """
    vx, vz, wb = sp.symbols("v_x v_z omega", real=True)
    theta = sp.Symbol("theta", real=True)
    m, gravity = sp.symbols("m g", positive=True)
    Jyy = sp.Symbol("J_yy", positive=True)
    r_cx, r_cz = sp.symbols("r_c_x r_c_z", real=True)
    S = PLANAR_SELECTION
    nu3 = sp.Matrix([vx, vz, wb])
    v6, w6 = vec("v"), vec("omega")
    J = sp.diag(sp.Symbol("J_xx", positive=True), Jyy, sp.Symbol("J_zz", positive=True))
    R = rot_y(-theta)
    r_c = sp.Matrix([r_cx, 0, r_cz])
    _, M6, Cv6, g6 = _newton_euler(v6, w6, m, J, r_c, R, gravity)
    on_plane = dict(zip(list(v6) + list(w6), S * nu3))
    # The plane is invariant (r_c in the plane, principal axis y_B), so projecting with S^T is
    # exact: the out-of-plane rows vanish identically, checked by the tests.
    M = (S.T * M6 * S).applyfunc(sp.expand)
    Cv = (S.T * Cv6.xreplace(on_plane)).applyfunc(sp.expand)
    g = (S.T * g6).applyfunc(sp.simplify)
    params = {"m": sp.Matrix([m]), "J": sp.Matrix([Jyy]), "r_c": sp.Matrix([r_cx, r_cz]),
              "g": sp.Matrix([gravity])}
    return RigidBody(nu=nu3, M=M, Cv=Cv, g=g, params=params, attitude=sp.Matrix([theta]), R=R)


def newton_euler_program(rb: RigidBody, name: str, attitude: str, doc: str) -> Program:
    """Return the Program of a rigid body's Newton-Euler terms: outputs M, Cv (C(nu) nu) and G.

    Inputs: the twist ``nu``, the attitude (named ``attitude``: ``quat`` or ``theta``), mass,
    inertia, CoM offset and gravity. The planar and the spatial derivations share it.
    """
    P = Program(name, [("nu", rb.nu), (attitude, rb.attitude), ("m", rb.params["m"]), ("J", rb.params["J"]),
                       ("r_c", rb.params["r_c"]), ("g", rb.params["g"])], doc=doc)
    P.output("M", rb.M)
    P.output("Cv", rb.Cv)
    P.output("G", rb.g)
    return P
