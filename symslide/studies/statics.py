"""Static tip-over boundaries of the planar cases, on the phase diagram's axes.

In full contact the planar body does not rotate, so each sample of a run is a statics problem:
the contacts balance the resultant wrench w = (f_x, f_z, tau) the body applies to them, split
into the two normal forces by the derived ``normal_forces_planar`` (moment balance about the
CoM: tau and the lateral force's moment f_x h against the support r_d). The controller's torque
enters through the derived control law itself (``normal_force_controller_planar`` /
``impedance_controller_planar`` evaluated at rest): normal-force control answers e_n with
tau_1 = k_n e_n (saturated at tau_max), so its equilibrium is e_n = -tau_ext / (r_d + k_n); the
impedance law does not see e_n, but on a compliant contact the body tilts by e_n / (2 k r_d)
(:func:`tilt_per_e_n`) and its attitude stiffness K answers, e_n = -tau_ext / (r_d + K / (2 k r_d))
(-tau_ext / r_d on the rigid contact; 2 r_d for the wide tip). A wheel
unloads when min f_ni < delta_F, i.e. |e_n| > f_z - 2 delta_F (|e_n| / 2 against f_z / 2 -
delta_F); the force-angle measure (:func:`symslide.stability.force_angle`) crosses 0 at the same
moment balance with delta_F = 0.

The wrench per sample t, at the uncertainty scale s (lateral and torque axes) and the axial
scale s_z, with the identified series F_unc, tau_unc subtracted as the low-level system does:

* f_z = F - s_z f_z,unc(t): the axial error uncompensated (the force loop's estimate carries it);
* tau = tau_ctrl(e_n) - s tau_unc(t);
* f_x, two lateral models: ``"rolling"``, the contact carries rolling friction mu f_z along the
  sliding velocity (the rest of the lateral force accelerates the body: the quasi-static
  prediction for the simulated rolling wheels); ``"support"``, the contact holds the whole
  lateral actuation m a_ref(t) - s f_x,unc(t) (the view of the force-angle case study, the
  moment f_x h against the support; an upper bound on the tipping moment).

The static onset of a cell is the smallest scale at which the worst sample of the judged window
(from ``SETTLE`` after the push starts to the end) violates the criterion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import model
from ..loop.python import build_plant_side
from ..stability import force_angle
from .phase import STIFFNESS, stiffness_variant

__all__ = ["SETTLE", "SAMPLE_DT", "S_RANGE", "BOUNDARIES", "PlanarStatics", "planar_statics", "torque_law",
           "tilt_per_e_n", "planar_split", "static_forces", "static_margin", "static_onset", "theory_boundaries",
           "stiffness_boundaries"]

#: Seconds after the push starts before samples are judged (full contact established).
SETTLE = 0.5
#: Sample spacing of the judged window (s): the controller's period.
SAMPLE_DT = 0.01
#: The scales searched for an onset: beyond these ends an onset is reported as open.
S_RANGE = (1.0 / 16.0, 64.0)
#: The drawn boundaries: name -> (lateral model, criterion).
BOUNDARIES = {"quasi_static": ("rolling", "delta_F"), "support": ("support", "delta_F"),
              "force_angle": ("support", "force_angle")}


@dataclass(frozen=True)
class PlanarStatics:
    """The inputs of the static problem of one planar cell over its judged window.

    ``f_x_unc``, ``f_z_unc``, ``tau_unc``: the scenario's uncertainty on the planar axes (its own
    scale applied); ``a_x``, ``v_x``: the sliding reference along x_B; ``points``: the contact
    points (2, 3) in B; ``torque_gain``, ``torque_offset``, ``torque_limit``: the controller's
    torque against e_n at rest (:func:`torque_law`); ``split``: :func:`planar_split`.
    """

    t: np.ndarray
    a_x: np.ndarray
    v_x: np.ndarray
    f_x_unc: np.ndarray
    f_z_unc: np.ndarray
    tau_unc: np.ndarray
    push: float
    mass: float
    mu: float
    delta_F: float
    points: np.ndarray
    torque_gain: float
    torque_offset: float
    torque_limit: float
    split: np.ndarray


def _controller_args(sc, controller: str, e_n: float, angle: float) -> tuple[str, dict]:
    """Return the derived planar law's name and its inputs at rest in full contact.

    One wheel carries half the push, the other ``|e_n|`` more; the body is tilted by ``angle``
    (rad) from its reference.
    """
    g, v, push = sc.gains, sc.vehicle, sc.reference.push_force
    args = dict(pose=[0.0, 0.0, angle], velocity=[0.0, 0.0, 0.0], est_fz=push, ref_pose=[0.0, 0.0, 0.0],
                ref_v=[0.0, 0.0], ref_a=[0.0, 0.0], ref_fz=push, integral=0.0,
                gains=[g.k_p[0], g.k_p[2], g.k_d[0], g.k_d[2], g.k_R[1], g.k_w[1], g.k_f, g.k_I],
                tau_max=float(g.torque_limit()[1]), delta_F=g.delta_F, dt=1.0 / sc.controller_rate_hz,
                m=v.mass, J=float(np.asarray(v.inertia, float)[1, 1]), g=v.gravity)
    if controller == "normal-force":
        fn = [push / 2 + max(e_n, 0.0), push / 2 + max(-e_n, 0.0)]
        return "normal_force_controller_planar", {**args, "fn": fn, "k_n": float(np.atleast_1d(g.k_n)[0])}
    if controller == "impedance":
        return "impedance_controller_planar", args
    raise ValueError(f"controller: the static boundaries know 'normal-force' and 'impedance', got {controller!r}")


def tilt_per_e_n(sc) -> float:
    """Return d angle / d e_n of the compliant contact at rest (rad/N; 0 for the rigid contact).

    From the derived wheel-contact gaps: a tilt compresses one wheel and relieves the other.
    """
    if sc.contact.mode == "rigid":
        return 0.0
    n = sc.geometry.n_wheels
    k = sc.contact.per_wheel("stiffness", n)
    contact = model.function("wheel_contact_planar")
    surface = [0.0, float(sc.geometry.tip_height)]
    centres = np.asarray(sc.geometry.wheel_centres, float)[:, [0, 2]]

    def forces(angle: float) -> np.ndarray:
        gaps = [float(contact(pose=[0.0, 0.0, angle], centre=c, rho=sc.geometry.wheel_radius, surface_point=surface,
                              surface_normal=[0.0, -1.0])["gap"]) for c in centres]
        return -k * np.asarray(gaps)

    step = 1e-6
    d_e_n = np.diff(forces(step) - forces(-step))[0] * -1.0 / (2 * step)  # e_n = f_1 - f_2
    return float(1.0 / d_e_n)


def torque_law(sc, controller: str) -> tuple[float, float, float]:
    """Return the controller's planar torque against e_n at rest: (gain, offset, limit).

    The law is evaluated at e_n = 0 and +-1 N (its slope and offset), at a tilt of +-1 mrad (its
    attitude stiffness, turned into a slope in e_n by the contact's compliance,
    :func:`tilt_per_e_n`) and far beyond saturation, a split of 1 kN and a tilt of 1 rad (its limit).
    """
    def tau(e_n: float, angle: float = 0.0) -> float:
        name, args = _controller_args(sc, controller, e_n, angle)
        return float(np.asarray(model.function(name)(**args)["wrench"]).ravel()[2])

    offset = tau(0.0)
    step = 1e-3
    gain = (tau(1.0) - tau(-1.0)) / 2.0 + (tau(0.0, step) - tau(0.0, -step)) / (2 * step) * tilt_per_e_n(sc)
    limit = max(abs(tau(1e3) - offset), abs(tau(0.0, 1.0) - offset))  # far beyond saturation
    return gain, offset, float(limit)


def planar_statics(sc, controller: str) -> PlanarStatics:
    """Set up the static problem of a planar scenario and controller over its judged window."""
    if sc.model != "planar":
        raise ValueError(f"{sc.name}: the static boundaries are derived for the planar model, got {sc.model!r}")
    ref = sc.reference
    t = np.arange(ref.push_start + SETTLE, sc.duration, SAMPLE_DT)
    unc = build_plant_side(sc)[0].uncertainty.planar(t)
    x_b = ref.attitude()[:, 0]
    samples = [ref(float(tk)) for tk in t]
    gain, offset, limit = torque_law(sc, controller)
    return PlanarStatics(
        t=t, a_x=np.array([s.acceleration @ x_b for s in samples]), v_x=np.array([s.velocity @ x_b for s in samples]),
        f_x_unc=unc[:, 0], f_z_unc=unc[:, 1], tau_unc=unc[:, 2], push=float(ref.push_force),
        mass=float(sc.vehicle.mass), mu=float(sc.contact.mu_roll), delta_F=float(sc.gains.delta_F),
        points=np.asarray(sc.geometry.contact_points, float), torque_gain=gain, torque_offset=offset,
        torque_limit=limit, split=planar_split(np.asarray(sc.geometry.contact_points, float)))


def planar_split(points: np.ndarray) -> np.ndarray:
    """Return the derived planar split as a matrix S: f_n = S[:, :3] w + S[:, 3].

    For wrenches w = (f_x, f_z, tau), read off ``normal_forces_planar`` at the zero and the unit
    wrenches (the split of two wheels is statically determinate, hence affine in the wrench).
    """
    flat = np.array([points[0, 0], points[0, 2], points[1, 0], points[1, 2]])
    probes = np.vstack([np.eye(3), np.zeros(3)])
    fn = np.asarray(model.function("normal_forces_planar").map(4)(flat, probes.T)[0]).T  # (4, 2)
    return np.column_stack([(fn[:3] - fn[3]).T, fn[3]])


def static_forces(ps: PlanarStatics, s: float = 1.0, s_axial: float = 1.0,
                  lateral: str = "rolling") -> tuple[np.ndarray, np.ndarray]:
    """Return the static normal forces (T, 2) and the full wrench (T, 3), controller included.

    The controller's torque tau_c = offset + gain e_n is solved in closed form with the split's
    de_n / dtau = D (e_n = (e_0 + D offset) / (1 - D gain)), then clipped at its limit.
    """
    f_z = ps.push - s_axial * ps.f_z_unc
    if lateral == "rolling":
        f_x = ps.mu * f_z * np.sign(np.round(ps.v_x, 9))
    elif lateral == "support":
        f_x = ps.mass * ps.a_x - s * ps.f_x_unc
    else:
        raise ValueError(f"lateral: expected 'rolling' or 'support', got {lateral!r}")
    external = np.column_stack([f_x, f_z, -s * ps.tau_unc])
    matrix, offset = ps.split[:, :3], ps.split[:, 3]
    e_0 = (external @ matrix.T + offset) @ np.array([1.0, -1.0])
    d_e_d_tau = matrix[0, 2] - matrix[1, 2]
    e_n = (e_0 + d_e_d_tau * ps.torque_offset) / (1.0 - d_e_d_tau * ps.torque_gain)
    wrench = external.copy()
    wrench[:, 2] += np.clip(ps.torque_offset + ps.torque_gain * e_n, -ps.torque_limit, ps.torque_limit)
    return wrench @ matrix.T + offset, wrench


def static_margin(ps: PlanarStatics, s: float = 1.0, s_axial: float = 1.0, lateral: str = "rolling",
                  criterion: str = "delta_F") -> float:
    """Return the worst sample's static margin; negative: a wheel unloads statically.

    ``criterion="delta_F"``: min f_ni - delta_F; ``"force_angle"``: the force-angle measure alpha
    (planar torque tau about -y_B).
    """
    fn, wrench = static_forces(ps, s, s_axial, lateral)
    if criterion == "delta_F":
        return float(np.min(fn) - ps.delta_F)
    if criterion == "force_angle":
        zeros = np.zeros(len(wrench))
        fa = force_angle(ps.points, np.column_stack([wrench[:, 0], zeros, wrench[:, 1]]),
                         np.column_stack([zeros, -wrench[:, 2], zeros]))
        return float(np.min(fa.alpha))
    raise ValueError(f"criterion: expected 'delta_F' or 'force_angle', got {criterion!r}")


def static_onset(margin, s_range=S_RANGE, grid: int = 16, bisections: int = 20) -> dict:
    """Find the smallest scale in ``s_range`` where ``margin(s)`` turns negative, bisected in log s.

    Returns ``{"s": onset, "open": None}``, or ``{"s": None, "open": "below"}`` (negative at the
    smallest scale: statics fails at any scale) or ``{"s": None, "open": "above"}`` (never negative).
    """
    scales = np.geomspace(s_range[0], s_range[1], grid)
    signs = [margin(float(s)) >= 0.0 for s in scales]
    if not signs[0]:
        return {"s": None, "open": "below"}
    k = next((i for i, ok in enumerate(signs) if not ok), None)
    if k is None:
        return {"s": None, "open": "above"}
    lo, hi = np.log(scales[k - 1]), np.log(scales[k])
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if margin(float(np.exp(mid))) >= 0.0 else (lo, mid)
    return {"s": float(np.exp(hi)), "open": None}


def theory_boundaries(cells: dict) -> dict:
    """Compute the static onsets per case and approach, the boundaries of :data:`BOUNDARIES`.

    Returns {case: {approach: {"lateral_torque": {boundary: onset}, "axial": {boundary: onset},
    "equilibrium": ...}}}.

    ``cells`` maps (case, approach) to (scenario, controller), as the phase curves take them.
    ``equilibrium`` gives, at the identified level, the worst static |e_n| (quasi-static model) and
    the bound f_z - 2 delta_F it is judged against, with the torque law's gain and limit.
    """
    out: dict = {}
    for (case, approach), (sc, controller) in cells.items():
        ps = planar_statics(sc, controller)
        entry: dict = {axis: {name: _onset(ps, axis, *model_) for name, model_ in BOUNDARIES.items()}
                       for axis in ("lateral_torque", "axial")}
        fn, wrench = static_forces(ps)
        e_n = fn[:, 0] - fn[:, 1]
        worst = int(np.argmax(np.abs(e_n)))
        entry["equilibrium"] = {"worst_abs_e_n": float(abs(e_n[worst])), "at_t": float(ps.t[worst]),
                                "bound": float(wrench[worst, 1] - 2.0 * ps.delta_F),
                                "torque_gain": ps.torque_gain, "torque_limit": ps.torque_limit}
        out.setdefault(case, {})[approach] = entry
    return out


def _onset(ps: PlanarStatics, axis: str, lateral: str, criterion: str) -> dict:
    """Find the static onset of one cell along ``axis`` ("lateral_torque" or "axial")."""
    def margin(s: float) -> float:
        scales = (s, 1.0) if axis == "lateral_torque" else (1.0, s)
        return static_margin(ps, *scales, lateral=lateral, criterion=criterion)

    return static_onset(margin)


def stiffness_boundaries(cells: dict, zeta: float, stiffness=STIFFNESS) -> dict:
    """Compute the quasi-static onset along the uncertainty scale per contact stiffness.

    The contact's compliance sets how much of the torque the impedance law's attitude stiffness
    carries. Returns {case: {approach: {"stiffness": [...], "onset": [onset per stiffness]}}}.
    """
    out: dict = {}
    for (case, approach), (sc, controller) in cells.items():
        onsets = [_onset(planar_statics(stiffness_variant(sc, k, zeta), controller), "lateral_torque",
                         *BOUNDARIES["quasi_static"]) for k in stiffness]
        out.setdefault(case, {})[approach] = {"stiffness": [k if k == "rigid" else float(k) for k in stiffness],
                                              "onset": onsets}
    return out
