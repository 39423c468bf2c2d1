"""Derive the controllers: the paper's normal-force control (planar, N wheels) and the impedance baseline.

Every law is a sympy expression in the model's variables; the same programs become the Python
reference controller (casadi), the closed-loop equations and the generated C code. The mode
logic of the paper's Fig. "Control framework" is part of the expressions:

- free flight (no wheel in contact): full-pose control (position and attitude PD);
- tip-over (some wheels in contact): recovery mode: sliding references held at zero (lateral
  damping only), axial force control, torque from the normal-force errors;
- full contact: avoidance mode: lateral motion tracking, axial force control, normal-force torque.

The wrench sent to the low-level system is w_B = w_n + C nu + g (nominal model, CoM at O_B), and
the torque is saturated per axis at tau_max.
"""

import sympy as sp

from symslide.symbolic.control import (
    attitude_error,
    clamp,
    edge_errors,
    hysteresis_flags,
    indicator,
    normal_force_torque,
    torque_directions,
)
from symslide.symbolic.export import Derivation
from symslide.symbolic.frames import quat_to_rot, rot_y, vec
from symslide.symbolic.program import Program
from symslide.symbolic.rigid_body import planar_rigid_body, spatial_rigid_body

__all__ = ["derivation", "spatial_program", "planar_program"]

INTRO = """
Tracking errors are formed in the body frame (the surface orientation is unknown, so a world-
frame formulation is impractical): $e_p = R^T (p - p^d)$, $e_d = R^T (v - v^d)$,
$e_f = f_{Z_B}^{est} - f^d$ with $f_{Z_B}^{est} = -\\hat w_{e,z}$ the estimated pushing force.
Paper eqs. motion, force, torque: $f_x = m \\ddot x^d - k_p e_p - k_d e_d$,
$f_z = f^d - k_f e_f - k_I \\int e_f$, $\\tau_1 = k_n e_n$; three wheels and more:
$\\tau_2 = \\sum_i k_{ni} e_{ni} n_i$. The integral is reset in free flight.
"""

#: m/s: v_hat's denominator never falls below it (only reached with eps = 0, an omitted input).
SPEED_FLOOR = sp.Float(1e-12)

SPATIAL_STATE = [("p", vec("p")), ("quat", sp.Matrix(sp.symbols("q_w q_x q_y q_z", real=True))),
                 ("v", vec("v_w")), ("omega", vec("w"))]


def _references():
    return [("ref_p", vec("p_d")), ("ref_v", vec("v_d")), ("ref_a", vec("a_d")),
            ("ref_quat", sp.Matrix(sp.symbols("qd_w qd_x qd_y qd_z", real=True))),
            ("ref_fz", sp.Matrix([sp.Symbol("f_d", real=True)]))]


def _compensation_spatial(P, R, v_w, omega, quat, m, J, g):
    """C nu + g of the nominal model (CoM at O_B): the paper's w_B = w_n + C_S v_S, plus gravity."""
    rb = spatial_rigid_body()
    nu_b = P.let("nuB", sp.Matrix.vstack(R.T * v_w, omega),
                 "Nominal-model compensation C(nu) nu + g, with the twist in B.")
    sub = dict(zip(rb.nu, nu_b))
    sub.update(dict(zip(rb.attitude, quat)))
    sub.update(dict(zip(rb.params["J"], J)))
    sub.update({rb.params["m"][0]: m, rb.params["g"][0]: g})
    sub.update({s: 0 for s in rb.params["r_c"]})
    return P.let("comp", (rb.Cv + rb.g).xreplace(sub))


def _extension_inputs(n_wheels: int, planes: int) -> dict[str, sp.Matrix]:
    """Return the inputs of the extended law (states, gains): every one at zero is the paper's law.

    So a caller that does not know the extension (casadi fills an omitted input with zeros) gets
    the paper's law: the recovery gain enters as its difference from k_n, and v_hat is guarded at
    v = eps = 0.
    """
    return {"integral_n": sp.Matrix(sp.symbols(f"I_n1:{planes + 1}", real=True)),
            "contact_prev": sp.Matrix(sp.symbols(f"cp1:{n_wheels + 1}", real=True)),
            "dk_n_rec": sp.Matrix(sp.symbols(f"dk_nr1:{planes + 1}", real=True)),
            "k_rate": sp.Matrix([sp.Symbol("k_rate", real=True)]),
            "k_In": sp.Matrix([sp.Symbol("k_In", real=True)]),
            "mu_hat": sp.Matrix([sp.Symbol("mu_hat", real=True)]),
            "slide_eps": sp.Matrix([sp.Symbol("epsilon_v", real=True)]),
            "hysteresis": sp.Matrix([sp.Symbol("H", real=True)])}


def _extension_torque(P, ext, v_b, omega, f_d, points, directions, contact) -> list:
    """Torque terms beyond the paper's (x, y): friction-couple feedforward, tilt-rate damping, e_n integral.

    The Coulomb force -mu F v_hat at the tip (0, 0, h) has the moment -h mu F (e_z x v_hat) about
    O_B; the feedforward adds h mu_hat f_d (e_z x v_hat) with the smoothed unit sliding direction
    v_hat = v_t / sqrt(|v_t|^2 + eps^2) of the measured tangential velocity v_t in B. The rate
    damping -k_rate omega acts whenever a wheel is in contact: in full contact it damps the
    rocking mode (the contact damping alone barely does), in tip-over it keeps the push's moment
    on the loaded wheels (f_d r_d, more than tau_max often) from spinning the vehicle up, so the
    other wheels come into contact slowly instead of bouncing off.
    """
    h = P.let("htip", sum(c[2] for c in points) / len(points),
              "Extended law: friction-couple feedforward (tip height h from the contact points), "
              "tilt-rate damping in contact, integral of e_n per plane.")
    speed = sp.Max(sp.sqrt(v_b[0] ** 2 + v_b[1] ** 2 + ext["slide_eps"][0] ** 2), SPEED_FLOOR)
    v_hat = P.let("vhat", sp.Matrix([v_b[0] / speed, v_b[1] / speed]))
    gain = h * ext["mu_hat"][0] * f_d
    tau_ff = P.let("tauff", sp.Matrix([-gain * v_hat[1], gain * v_hat[0]]))
    tau_i = P.let("tauI", ext["k_In"][0] * sum((i_n * d for i_n, d in zip(ext["integral_n"], directions)),
                                               sp.zeros(2, 1)))
    return [contact * (tau_ff[i] + tau_i[i] - ext["k_rate"][0] * omega[i]) for i in range(2)]


def _integral_growth(P, e_n, directions, commanded, tau_max) -> list:
    """Anti-windup: 1 where plane i's integral may grow, 0 where its growth pushes a saturated axis further.

    With s_j = +1 (-1) where axis j's command is at or above tau_max (at or below -tau_max), else 0,
    plane i's growth dt e_i moves axis j by k_In dt e_i n_ij: it is held when s_j e_i n_ij > 0 on some axis.
    """
    sat = P.let("sat", sp.Matrix([indicator(c >= t) - indicator(c <= -t) for c, t in zip(commanded, tau_max)]),
                "Anti-windup of the e_n integral: the sign of each saturated torque axis.")
    return [sp.Mul(*[indicator(s * e * d[j] <= 0) for j, s in enumerate(sat)]) for e, d in zip(e_n, directions)]


def spatial_program(n_wheels: int | None) -> Program:
    """Normal-force controller for N wheels, or (``n_wheels=None``) the impedance baseline."""
    normal_force = n_wheels is not None
    fn = sp.Matrix(sp.symbols(f"f_n1:{n_wheels + 1}", real=True)) if normal_force else None
    est_fz, integral = sp.Symbol("w_ez", real=True), sp.Symbol("I_f", real=True)
    k_p, k_d, k_R, k_w, tau_max = vec("k_p"), vec("k_d"), vec("k_R"), vec("k_w"), vec("tau_max")
    k_f, k_I, delta_F, dt = sp.symbols("k_f k_I delta_F dt", real=True)
    m, g = sp.symbols("m g", positive=True)
    J = sp.Matrix(sp.symbols("J_xx J_yy J_zz J_xy J_xz J_yz", real=True))
    inputs = ([("fn", fn)] if normal_force else []) + SPATIAL_STATE + [("est_fz", sp.Matrix([est_fz]))]
    inputs += _references() + [("integral", sp.Matrix([integral])),
                               ("k_p", k_p), ("k_d", k_d), ("k_R", k_R), ("k_w", k_w),
                               ("k_force", sp.Matrix([k_f, k_I])), ("tau_max", tau_max),
                               ("delta_F", sp.Matrix([delta_F])), ("dt", sp.Matrix([dt])),
                               ("m", sp.Matrix([m])), ("J", J), ("g", sp.Matrix([g]))]
    if normal_force:
        k_n = sp.Matrix(sp.symbols(f"k_n1:{n_wheels + 1}", real=True))
        points = [vec(f"c{i + 1}") for i in range(n_wheels)]
        inputs += [("k_n", k_n), ("points", sp.Matrix.vstack(*points))]
        ext = _extension_inputs(n_wheels, n_wheels)
        inputs += list(ext.items())
    name = f"normal_force_controller_{n_wheels}" if normal_force else "impedance_controller_spatial"
    P = Program(name, inputs, doc=(
        f"Normal-force controller for {n_wheels} wheels" if normal_force else
        "Impedance baseline (pose impedance with an axial force PI loop while a push is commanded; "
        "it has no pressure sensors, so no contact sensing)") +
        ": wrench (f, tau) in B about O_B for the low-level system, integral state update, mode "
        "(0 free flight, 1 tip-over, 2 full contact).")
    p, quat, v_w, omega = (dict(SPATIAL_STATE)[k] for k in ("p", "quat", "v", "omega"))
    refs = dict(_references())
    R = P.let("R", quat_to_rot(quat), "Attitude and its reference.")
    R_d = P.let("Rd", quat_to_rot(refs["ref_quat"]))
    e_p = P.let("ep", R.T * (p - refs["ref_p"]), "Body-frame tracking errors.")
    e_d = P.let("ed", R.T * (v_w - refs["ref_v"]))
    a_d = P.let("adB", R.T * refs["ref_a"])
    e_R = P.let("eR", attitude_error(R, R_d))
    push = P.let("fest", -est_fz, "Axial force error (estimated pushing force minus its reference).")
    f_d = refs["ref_fz"][0]
    e_f = P.let("ef", push - f_d)
    if normal_force:
        flags = P.let("cf", hysteresis_flags(fn, delta_F, ext["hysteresis"][0], ext["contact_prev"]),
                      "Contact sensing: the normal-force criterion with margin delta_F and a hysteresis band "
                      "(a wheel loads at delta_F + H, unloads below delta_F - H; H = 0 is the paper's test).")
        full = P.let("full", sp.Mul(*flags))
        none = P.let("free", sp.Mul(*[1 - c for c in flags]))
        bits = P.let("mask", sum(c * 2**i for i, c in enumerate(flags)))
        tip = P.let("tip", (1 - full) * (1 - none))
        k_mode = P.let("knm", sp.Matrix([k_n[i] + tip * ext["dk_n_rec"][i] for i in range(n_wheels)]),
                       "Normal-force gain scheduled by mode: k_n,rec = k_n + dk_n,rec in tip-over (recovery), "
                       "else k_n.")
        e_n = P.let("en", edge_errors(fn), "Normal-force errors per plane and the normal-force torque.")
        tau_n = P.let("taun", normal_force_torque(e_n, k_mode, torque_directions(points)))
        # The extension's terms share one evaluation of the plane directions (tau_n keeps the paper's
        # expression, so its rounding stays the paper law's bit for bit).
        directions = [P.let(f"nd{i + 1}", d[:2, :]) for i, d in enumerate(torque_directions(points))]
    else:
        # No contact sensing: the axial force loop follows the push schedule (ref_fz > 0).
        full = P.let("full", indicator(f_d > 0), "Axial force control while a push is commanded.")
        none = P.let("free", 1 - full)
        bits = P.let("mask", 0 * full)
        tip = P.let("tip", (1 - full) * (1 - none))
    contact = 1 - none
    pd = [m * a_d[i] - k_p[i] * e_p[i] - k_d[i] * e_d[i] for i in range(3)]
    hold = [-k_d[i] * e_d[i] for i in range(2)]  # recovery: sliding references set to zero
    axial = f_d - k_f * e_f - k_I * integral
    att = [-k_R[i] * e_R[i] - k_w[i] * omega[i] for i in range(3)]
    f_lat = [full * pd[i] + tip * hold[i] + none * pd[i] for i in range(2)] if normal_force else pd[:2]
    f = P.let("fn_", sp.Matrix([*f_lat, contact * axial + none * pd[2]]),
              "Hybrid motion/force law per mode (full contact, tip-over, free flight).")
    if normal_force:
        tau_x = _extension_torque(P, ext, R.T * v_w, omega, f_d, points, directions, contact)
        tau = sp.Matrix([contact * tau_n[i] + tau_x[i] + none * att[i] for i in range(2)] + [att[2]])
    else:
        tau = sp.Matrix(att)
    tau = P.let("taw", tau)
    comp = _compensation_spatial(P, R, v_w, omega, quat, m, J, g)
    wrench = P.let("wB", sp.Matrix([f[0] + comp[0], f[1] + comp[1], f[2] + comp[2],
                                    *[clamp(tau[i] + comp[3 + i], tau_max[i]) for i in range(3)]]),
                   "Wrench to the low-level system, torque saturated per axis.")
    P.output("wrench", wrench)
    P.output("integral_next", contact * (integral + dt * e_f))
    P.output("mode", 2 * full + tip)
    P.output("mask", bits)
    if normal_force:
        P.output("e_n", e_n)
        P.output("tau_n", tau_n)
        commanded = [tau[i] + comp[3 + i] for i in range(2)]
        grow = _integral_growth(P, e_n, directions, commanded, tau_max)
        P.output("integral_n_next", sp.Matrix([contact * (ext["integral_n"][i] + full * grow[i] * dt * e_n[i])
                                               for i in range(n_wheels)]))
        P.output("contact_next", sp.Matrix(flags))
    return P


def planar_program(normal_force: bool) -> Program:
    """Return the planar controllers: normal-force control (paper eqs. motion, force, torque) or impedance."""
    fn = sp.Matrix(sp.symbols("f_n1 f_n2", real=True))
    x, z, th, vx, vz, w = sp.symbols("x z theta v_x v_z omega", real=True)
    xd, zd, thd, vxd, vzd, axd, azd, f_d = sp.symbols("x_d z_d theta_d vx_d vz_d ax_d az_d f_d", real=True)
    est_fz, integral = sp.symbols("w_ez I_f", real=True)
    kpx, kpz, kdx, kdz, k_R, k_w, k_f, k_I, k_n, tau_max, delta_F, dt = sp.symbols(
        "k_px k_pz k_dx k_dz k_R k_w k_f k_I k_n tau_max delta_F dt", real=True)
    m, g, Jyy = sp.symbols("m g J_yy", positive=True)
    inputs = ([("fn", fn)] if normal_force else []) + [
        ("pose", sp.Matrix([x, z, th])), ("velocity", sp.Matrix([vx, vz, w])), ("est_fz", sp.Matrix([est_fz])),
        ("ref_pose", sp.Matrix([xd, zd, thd])), ("ref_v", sp.Matrix([vxd, vzd])), ("ref_a", sp.Matrix([axd, azd])),
        ("ref_fz", sp.Matrix([f_d])), ("integral", sp.Matrix([integral])),
        ("gains", sp.Matrix([kpx, kpz, kdx, kdz, k_R, k_w, k_f, k_I])),
        ("k_n", sp.Matrix([k_n])), ("tau_max", sp.Matrix([tau_max])), ("delta_F", sp.Matrix([delta_F])),
        ("dt", sp.Matrix([dt])), ("m", sp.Matrix([m])), ("J", sp.Matrix([Jyy])), ("g", sp.Matrix([g]))]
    ext = _extension_inputs(2, 1)
    points = [vec(f"c{i + 1}") for i in range(2)]
    if normal_force:
        inputs += [*ext.items(), ("points", sp.Matrix.vstack(*points))]
    else:
        inputs = [i for i in inputs if i[0] != "k_n"]
    P = Program("normal_force_controller_planar" if normal_force else "impedance_controller_planar", inputs, doc=(
        "Planar " + ("normal-force controller (paper eqs. motion, force, torque)" if normal_force else
                     "impedance baseline") +
        ": wrench (f_x, f_z, tau) in B (tau about -y_B), integral state update, discretized beta "
        "(-2 free flight, -1 only wheel 1, +1 only wheel 2, 0 full contact)."))
    R = rot_y(-th)
    Rp = sp.Matrix([[R[0, 0], R[0, 2]], [R[2, 0], R[2, 2]]])
    e_p = P.let("ep", Rp.T * sp.Matrix([x - xd, z - zd]), "Body-frame tracking errors.")
    e_d = P.let("ed", Rp.T * sp.Matrix([vx - vxd, vz - vzd]))
    a_d = P.let("adB", Rp.T * sp.Matrix([axd, azd]))
    e_th = P.let("eth", th - thd)
    e_f = P.let("ef", -est_fz - f_d, "Axial force error.")
    if normal_force:
        c1, c2 = P.let("cf", hysteresis_flags(fn, delta_F, ext["hysteresis"][0], ext["contact_prev"]),
                       "Contact sensing (paper Table Contact Conditions), with a hysteresis band H around delta_F.")
        full = P.let("full", c1 * c2)
        none = P.let("free", (1 - c1) * (1 - c2))
        beta = -2 * none - c1 * (1 - c2) + c2 * (1 - c1)
        e_n = P.let("en", fn[0] - fn[1], "Force difference error (eq. force_error).")
    else:
        full = P.let("full", indicator(f_d > 0), "Axial force control while a push is commanded.")
        none = P.let("free", 1 - full)
        beta = -2 * none
    tip = P.let("tip", (1 - full) * (1 - none))
    contact = 1 - none
    pd = [m * a_d[i] - [kpx, kpz][i] * e_p[i] - [kdx, kdz][i] * e_d[i] for i in range(2)]
    f_x = full * pd[0] + tip * (-kdx * e_d[0]) + none * pd[0] if normal_force else pd[0]
    f_z = contact * (f_d - k_f * e_f - k_I * integral) + none * pd[1]
    att = -k_R * e_th - k_w * w
    rb = planar_rigid_body()
    nu_b = P.let("nuB", Rp.T * sp.Matrix([vx, vz]), "Nominal-model compensation C_S nu_S + g, twist in B.")
    if normal_force:
        k_mode = P.let("knm", k_n + tip * ext["dk_n_rec"][0],
                       "Extended law: k_n scheduled by mode; about -y_B the feedforward is -h mu_hat f_d v_hat_x, "
                       "the rate damping -k_rate omega, the integral k_In I_n.")
        h = P.let("htip", (points[0][2] + points[1][2]) / 2)
        v_hat = P.let("vhat", nu_b[0] / sp.Max(sp.sqrt(nu_b[0] ** 2 + ext["slide_eps"][0] ** 2), SPEED_FLOOR))
        tau_x = contact * (-h * ext["mu_hat"][0] * f_d * v_hat + ext["k_In"][0] * ext["integral_n"][0])
        tau = contact * k_mode * e_n + (tau_x - contact * ext["k_rate"][0] * w) + none * att
    else:
        tau = att
    sub = {**dict(zip(rb.nu, [nu_b[0], nu_b[1], w])), rb.attitude[0]: th, rb.params["m"][0]: m,
           rb.params["J"][0]: Jyy, rb.params["g"][0]: g, **{s: 0 for s in rb.params["r_c"]}}
    comp = P.let("comp", (rb.Cv + rb.g).xreplace(sub))
    P.output("wrench", sp.Matrix([f_x + comp[0], f_z + comp[1], clamp(tau + comp[2], tau_max)]))
    P.output("integral_next", contact * (integral + dt * e_f))
    P.output("beta", beta)
    if normal_force:
        P.output("e_n", e_n)
        grow = _integral_growth(P, [e_n], [sp.Matrix([1])], [tau + comp[2]], [tau_max])[0]
        P.output("integral_n_next", sp.Matrix([contact * (ext["integral_n"][0] + full * grow * dt * e_n)]))
        P.output("contact_next", sp.Matrix([c1, c2]))
    return P


def derivation() -> Derivation:
    """Build the controllers' derivation: planar and spatial normal-force control, impedance."""
    d = Derivation("control", __file__, "Controllers", INTRO)
    d.add(planar_program(True))
    d.add(planar_program(False))
    for n in (3, 4, 5, 6):
        d.add(spatial_program(n))
    d.add(spatial_program(None))
    return d


if __name__ == "__main__":  # the same as `symslide derive --only control`
    from symslide.cli import main

    raise SystemExit(main(["derive", "--only", "control"]))
