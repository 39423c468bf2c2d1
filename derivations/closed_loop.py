"""Derive the closed-loop equations: plant, compliant contact, low level, sensors and controller, per contact mode.

Composed from the derived functions of ``spatial.py`` (rigid body, kinematics, wheel contact) and
``control.py`` (the normal-force controller), so that no equation is written twice. For N wheels
and each contact mode (the set of wheels pressed against the surface, a bit mask) this writes
the continuous-time right-hand side of the plant with the low-level system and the sensors,

    x' = f_mode(x, w_a, p_f, w_hat, u, d),

with x = (p_W, q, v_B, omega_B) the vehicle state, w_a the applied wrench (first-order actuator
lag of the held command u), p_f the filtered pressure readings, w_hat the momentum observer's
estimate of the external axial force, and d the low-level uncertainty (F_unc, tau_unc). The
controller (``normal_force_controller_N`` of ``control.py``) closes the loop at the samples.
``symslide.synthesis.closed_loop`` builds the sampled-data map (zero-order hold, delay) and its
full-contact linearization from these functions.
"""

import casadi as ca

from symslide import model
from symslide.symbolic.export import DATA_DIR, Derivation

__all__ = ["derivation", "rhs_function"]

INTRO = """
Per contact mode (a bit mask: bit i-1 set when wheel i is pressed) the compliant contact law of
the simulator, $f_{n,i} = k_i\\,\\delta_i + c_i\\,\\dot\\delta_i$ with the penetration
$\\delta_i = -\\mathrm{gap}_i$ and $\\dot\\delta_i = -J_{n,i}\\nu$, acts at the pressed wheels and
zero force at the others. Friction is Coulomb's, anisotropic per wheel, regularized at small slip:
$f_{t,i} = -f_{n,i}\\,\\mathrm{diag}(\\mu_r, \\mu_l)\\,s_i / \\sqrt{|s_i|^2 + \\epsilon^2}$ with the slip
$s_i = J_{t,i}\\nu$ (the regularization is what makes the sticking state differentiable; for
$|s| \\gg \\epsilon$ it is Coulomb's law). The equations of motion are those of `spatial.md`,
$M\\dot\\nu + C\\nu + g = w_a - d + \\sum_i J_{n,i}^T f_{n,i} + J_{t,i}^T f_{t,i}$, with the low-level
system of the paper's simulator setup: the applied wrench lags the command,
$\\dot w_a = (u - w_a)/T_a$, and the uncertainty $d = (F_{unc}, \\tau_{unc})$ is subtracted.
Sensors: pressure $p_i = \\gamma_i f_{n,i} + b_i$ filtered by $\\dot p_f = (p - p_f)/T_f$; the
momentum observer's axial estimate $\\dot{\\hat w} = K_o (w_{e,z} + w_{a,z} - d_z - u_z - \\hat w)$ (the
observer is fed the commanded wrench, so lag and uncertainty appear in its estimate).
"""

WHEELS = (3, 4)


def _wheel_symbols(n):
    return (ca.SX.sym("centres", 3 * n), ca.SX.sym("rolling", 3 * n), ca.SX.sym("k", n), ca.SX.sym("c", n),
            ca.SX.sym("gamma", n), ca.SX.sym("bias", n))


def rhs_function(n: int, mask: int) -> ca.Function:
    """Continuous-time closed-loop right-hand side for N wheels in contact mode ``mask``."""
    rb, kin, wheel = (model.function(k) for k in ("rigid_body_spatial", "kinematics_spatial", "wheel_contact_spatial"))
    x, wa, pf, what, u, d = (ca.SX.sym(k, s) for k, s in
                             [("x", 13), ("w_a", 6), ("p_f", n), ("w_hat", 1), ("u", 6), ("d", 6)])
    m, J, r_c, g, rho, s, nrm = (ca.SX.sym(k, s) for k, s in
                                 [("m", 1), ("J", 6), ("r_c", 3), ("g", 1), ("rho", 1), ("surface_point", 3),
                                  ("surface_normal", 3)])
    centres, rolling, k, c, gamma, bias = _wheel_symbols(n)
    mu, eps, T_a, T_f, K_o = (ca.SX.sym(k, s) for k, s in
                              [("mu", 2), ("slip_eps", 1), ("T_a", 1), ("T_f", 1), ("K_o", 1)])
    p, q, nu = x[:3], x[3:7], x[7:]
    contact = ca.SX.zeros(6)
    forces, gaps = [], []
    for i in range(n):
        gap, _, _, _, _, J_n, J_t = wheel(p, q, centres[3 * i:3 * i + 3], rho, rolling[3 * i:3 * i + 3], s, nrm)
        gaps.append(gap)
        if mask >> i & 1:
            f_n = k[i] * (-gap) + c[i] * (-ca.dot(J_n, nu))
            slip = ca.mtimes(J_t, nu)
            f_t = -f_n * ca.diag(mu) @ slip / ca.sqrt(ca.sumsqr(slip) + eps ** 2)
            contact += J_n * f_n + ca.mtimes(J_t.T, f_t)
        else:
            f_n = ca.SX(0)
        forces.append(f_n)
    f_n = ca.vertcat(*forces)
    M, Cv, G = rb(nu, q, m, J, r_c, g)
    nu_dot = ca.solve(M, wa - d + contact - Cv - G)
    p_dot, q_dot, _ = kin(q, nu)
    pressure = gamma * f_n + bias
    observed = contact[2] + wa[2] - d[2] - u[2]
    names_in = ["x", "w_a", "p_f", "w_hat", "u", "d", "m", "J", "r_c", "g", "centres", "rho", "rolling",
                "surface_point", "surface_normal", "k", "c", "mu", "slip_eps", "T_a", "T_f", "gamma", "bias", "K_o"]
    ins = [x, wa, pf, what, u, d, m, J, r_c, g, centres, rho, rolling, s, nrm, k, c, mu, eps, T_a, T_f, gamma,
           bias, K_o]
    outs = [ca.vertcat(p_dot, q_dot, nu_dot), (u - wa) / T_a, (pressure - pf) / T_f, K_o * (observed - what),
            f_n, ca.vertcat(*gaps), pressure, contact]
    return ca.Function(f"closed_loop_{n}_mode{mask}", ins, outs, names_in,
                       ["x_dot", "w_a_dot", "p_f_dot", "w_hat_dot", "f_n", "gap", "pressure", "contact_wrench"])


def derivation() -> Derivation:
    """Build the closed-loop derivation: one right-hand side per wheel count and contact mode."""
    d = Derivation("closed_loop", __file__, "Closed-loop equations per contact mode", INTRO)
    d.depends_on(*(DATA_DIR / f"{k}.casadi" for k in
                   ("rigid_body_spatial", "kinematics_spatial", "wheel_contact_spatial",
                    *(f"normal_force_controller_{n}" for n in WHEELS))))
    for n in WHEELS:
        for mask in range(2 ** n):
            fn = rhs_function(n, mask)
            wheels = [i + 1 for i in range(n) if mask >> i & 1] or "none"
            d.add_function(fn, f"Closed loop with {n} wheels, pressed: {wheels}. Right-hand sides of the "
                               "vehicle state, actuator lag, pressure filter and observer; normal forces, gaps, "
                               "pressure readings and the contact wrench (in B, about O_B).")
    return d


if __name__ == "__main__":  # the same as `symslide derive --only closed_loop`
    from symslide.cli import main

    raise SystemExit(main(["derive", "--only", "closed_loop"]))
