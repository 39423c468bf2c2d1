"""Forward dynamics composed in casadi from a derived rigid-body Function (used by derivations/)."""

from __future__ import annotations

import casadi as ca

__all__ = ["forward_dynamics"]


def forward_dynamics(rigid_body: ca.Function, name: str) -> ca.Function:
    """Return nu' = M^-1 (w - C nu - g) as the casadi Function ``name``.

    ``rigid_body`` maps (nu, the pose, m, J, r_c, g) to (M, Cv, G), as the rigid-body programs of
    ``derivations/planar.py`` and ``derivations/spatial.py`` do. The result takes the same inputs
    (same names and sizes) and then the total applied wrench ``w`` (the size of nu); its output
    is ``nu_dot``.
    """
    names = [rigid_body.name_in(i) for i in range(rigid_body.n_in())]
    args = [ca.SX.sym(n, *rigid_body.size_in(n)) for n in names]
    w = ca.SX.sym("w", args[0].size1())
    M, Cv, G = rigid_body(*args)
    return ca.Function(name, [*args, w], [ca.solve(M, w - Cv - G)], [*names, "w"], ["nu_dot"])
