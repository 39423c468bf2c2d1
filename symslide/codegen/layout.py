"""The C controller's data layout.

One list of parameter, measurement and output fields serves the header, the bindings and the twin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MAX_WHEELS", "SUPPORTED_WHEELS", "Field", "PARAMS", "MEASUREMENTS", "OUTPUTS", "STATE", "FAULTS",
           "MODES", "flat_size", "offsets", "default_params", "params_from", "pack_params",
           "pack_measurements", "unpack_params", "state_rows"]

#: Largest wheel count the derived model covers (``derivations/control.py``: 3 to 6 wheels).
MAX_WHEELS = 6
#: Wheel counts the generated library serves: 2 is the planar model.
SUPPORTED_WHEELS = (2, 3, 4, 5, 6)


@dataclass(frozen=True)
class Field:
    """One struct member.

    Parameters
    ----------
    name : str
        C member name.
    size : int
        Number of elements (1: a scalar).
    unit : str
        SI unit, documented in the header.
    doc : str
        One-line description.
    ctype : str
        ``double``, ``int`` or ``unsigned int``.
    rule : str
        Parameter check: ``wheels``, ``nonneg``, ``positive``, ``finite``, ``planes``,
        ``inertia`` or ``points`` (parameters only).
    limit : str
        For a measurement: the parameter bounding its magnitude.
    """

    name: str
    size: int
    unit: str
    doc: str
    ctype: str = "double"
    rule: str = ""
    limit: str = ""


PARAMS: tuple[Field, ...] = (
    Field("n_wheels", 1, "-", "number of wheels: 2 selects the planar model, 3..6 the spatial one", "int", "wheels"),
    Field("k_p", 3, "N/m", "position gains along x_B, y_B, z_B (planar: [0] and [2])", rule="nonneg"),
    Field("k_d", 3, "N s/m", "velocity gains along x_B, y_B, z_B (planar: [0] and [2])", rule="nonneg"),
    Field("k_R", 3, "N m/rad", "attitude gains about x_B, y_B, z_B (planar: [1])", rule="nonneg"),
    Field("k_w", 3, "N m s/rad", "angular-rate gains about x_B, y_B, z_B (planar: [1])", rule="nonneg"),
    Field("k_f", 1, "N/N", "axial force proportional gain", rule="nonneg"),
    Field("k_I", 1, "1/s", "axial force integral gain (N per N s)", rule="nonneg"),
    Field("k_n", MAX_WHEELS, "N m/N",
          "normal-force gain per plane: planar [0]; N wheels [0..N-1], plane i joins wheel i+1 to i+2", rule="planes"),
    Field("tau_max", 3, "N m", "torque saturation about x_B, y_B, z_B (planar: [1])", rule="positive"),
    Field("delta_F", 1, "N", "contact margin: wheel i counts as in contact when pressure[i] >= delta_F", rule="finite"),
    Field("dt", 1, "s", "control period: the step of the force integral", rule="positive"),
    Field("mass", 1, "kg", "nominal vehicle mass", rule="positive"),
    Field("gravity", 1, "m/s^2", "gravitational acceleration (along -z_W)", rule="nonneg"),
    Field("inertia", 6, "kg m^2", "J_xx, J_yy, J_zz, J_xy, J_xz, J_yz about the nominal CoM, in B", rule="inertia"),
    Field("points", 3 * MAX_WHEELS, "m",
          "wheel contact points in B, x y z per wheel, counter-clockwise about z_B (unused by the planar model)",
          rule="points"),
    Field("force_max", 1, "N", "output force saturation per axis (the torque saturates at tau_max)", rule="positive"),
    Field("position_max", 1, "m", "plausible |position|, |ref_position| per component", rule="positive"),
    Field("velocity_max", 1, "m/s", "plausible |velocity|, |ref_velocity| per component", rule="positive"),
    Field("acceleration_max", 1, "m/s^2", "plausible |ref_acceleration| per component", rule="positive"),
    Field("omega_max", 1, "rad/s", "plausible |omega| per component", rule="positive"),
    Field("quaternion_max", 1, "-", "plausible |quaternion|, |ref_quaternion| per component", rule="positive"),
    Field("wrench_max", 1, "N, N m", "plausible |est_wrench| per component", rule="positive"),
    Field("pressure_max", 1, "N", "plausible |pressure| per wheel", rule="positive"),
    Field("force_ref_max", 1, "N", "plausible |ref_force|", rule="positive"),
    # The extended law (issue 16); zero (k_n_recovery = k_n) is the paper's law.
    Field("k_n_recovery", MAX_WHEELS, "N m/N", "normal-force gain per plane in tip-over (recovery) mode",
          rule="planes"),
    Field("k_rate", 1, "N m s/rad", "tilt-rate damping in full contact: tau_xy -= k_rate omega_xy", rule="nonneg"),
    Field("k_In", 1, "N m/(N s)", "integral gain on e_n per plane (anti-windup at tau_max)", rule="nonneg"),
    Field("mu_hat", 1, "-", "friction of the feedforward h mu_hat f_d (e_z x v_hat); 0: none", rule="nonneg"),
    Field("slide_speed_eps", 1, "m/s", "smoothing of v_hat = v_t / sqrt(|v_t|^2 + eps^2)", rule="positive"),
    Field("hysteresis", 1, "N", "band around delta_F: load at delta_F + band, unload below delta_F - band",
          rule="nonneg"),
)

MEASUREMENTS: tuple[Field, ...] = (
    Field("position", 3, "m", "position of O_B in W (state estimator)", limit="position_max"),
    Field("quaternion", 4, "-", "attitude B -> W as (w, x, y, z) (state estimator)", limit="quaternion_max"),
    Field("velocity", 3, "m/s", "velocity of O_B in W (state estimator)", limit="velocity_max"),
    Field("omega", 3, "rad/s", "angular velocity in B (gyroscope / estimator)", limit="omega_max"),
    Field("est_wrench", 6, "N, N m",
          "external wrench estimate in B (force then torque); the pushing force is -est_wrench[2]",
          limit="wrench_max"),
    Field("pressure", MAX_WHEELS, "N", "wheel pressure-sensor readings, wheel i at [i-1]; entries >= n_wheels unused",
          limit="pressure_max"),
    Field("ref_position", 3, "m", "position reference in W", limit="position_max"),
    Field("ref_velocity", 3, "m/s", "velocity reference in W", limit="velocity_max"),
    Field("ref_acceleration", 3, "m/s^2", "acceleration reference in W", limit="acceleration_max"),
    Field("ref_quaternion", 4, "-", "attitude reference B -> W as (w, x, y, z)", limit="quaternion_max"),
    Field("ref_force", 1, "N", "pushing-force reference along z_B (> 0 pushes)", limit="force_ref_max"),
)

OUTPUTS: tuple[Field, ...] = (
    Field("wrench", 6, "N, N m",
          "wrench for the low-level system in B about O_B, force then torque, gravity compensation included"),
    Field("mode", 1, "-", "0 free flight, 1 tip-over (recovery), 2 full contact (avoidance)", "int"),
    Field("contact_mask", 1, "-", "bit i-1 set where wheel i is judged in contact", "unsigned int"),
    Field("fault", 1, "-", "SYMSLIDE_FAULT_* bits; 0 when every input was finite and in range", "unsigned int"),
    Field("beta", 1, "-", "planar model only: -2 free flight, -1 only wheel 1, +1 only wheel 2, 0 full contact",
          "int"),
    Field("e_n", MAX_WHEELS, "N", "normal-force error per plane (planar: [0] = f_n1 - f_n2)"),
    Field("integral", 1, "N s", "the force integral after this step (reset in free flight)"),
    Field("integral_n", MAX_WHEELS, "N s", "the e_n integral per plane after this step (planar: [0])"),
)

#: The controller's state, flat, as the differential test sets it per case.
STATE: tuple[Field, ...] = (
    Field("integral", 1, "N s", "the axial force integral"),
    Field("integral_n", MAX_WHEELS, "N s", "the integral of e_n per plane (planar: [0])"),
    Field("contact_prev", MAX_WHEELS, "-", "the previous step's contact flags (1 loaded), for the hysteresis"),
)

#: Fault bits of ``symslide_output_t.fault``.
FAULTS = {
    "NONFINITE_INPUT": (1, "some measurement was NaN or infinite: replaced by 0 (a zero quaternion by identity)"),
    "RANGE_INPUT": (2, "some measurement exceeded its plausible magnitude (*_max): clamped to it"),
    "NONFINITE_OUTPUT": (4, "some output was not finite: replaced by 0"),
}

MODES = {"FREE_FLIGHT": 0, "TIPOVER": 1, "FULL_CONTACT": 2}


def flat_size(fields) -> int:
    """Return the number of doubles in the flat packing of ``fields``."""
    return sum(f.size for f in fields)


def offsets(fields) -> dict[str, slice]:
    """Field name -> slice into the flat (all-double) packing of ``fields``."""
    out, k = {}, 0
    for f in fields:
        out[f.name] = slice(k, k + f.size)
        k += f.size
    return out


_LIMITS = dict(force_max=1e3, position_max=1e4, velocity_max=1e3, acceleration_max=1e3, omega_max=1e3,
               quaternion_max=1.5, wrench_max=1e4, pressure_max=1e4, force_ref_max=1e4)


def _default_geometry(n_wheels: int):
    from ..geometry import EndEffector, four_wheel, planar_two_wheel, three_wheel

    if n_wheels == 2:
        return planar_two_wheel()
    if n_wheels == 3:
        return three_wheel()
    if n_wheels == 4:
        return four_wheel()
    return EndEffector(0.084, 0.3, tuple(90.0 + 360.0 * k / n_wheels for k in range(n_wheels)))


def params_from(geometry, vehicle=None, gains=None, rate_hz: float = 100.0, **limits) -> dict[str, np.ndarray]:
    """Return the parameter struct's values for a geometry, vehicle, gains and rate (the Python blocks').

    Parameters
    ----------
    geometry : symslide.geometry.EndEffector
    vehicle : symslide.sim.plant.Vehicle, optional
    gains : symslide.control.Gains, optional
    rate_hz : float
        Controller rate; ``dt = 1 / rate_hz`` as the Python controller computes it.
    **limits : float
        Overrides of ``force_max`` and the ``*_max`` plausibility limits.

    Returns
    -------
    dict of ndarray
        Field name -> (size,) float array (``n_wheels`` included as a float).
    """
    from ..control.gains import Gains
    from ..sim.plant import Vehicle

    vehicle = Vehicle() if vehicle is None else vehicle
    gains = Gains() if gains is None else gains
    n = geometry.n_wheels
    if n not in SUPPORTED_WHEELS:
        raise ValueError(f"geometry.n_wheels: the generated controller serves {SUPPORTED_WHEELS}, got {n}")
    unknown = sorted(set(limits) - set(_LIMITS))
    if unknown:
        raise ValueError(f"limits: unknown key(s) {unknown}; known: {sorted(_LIMITS)}")
    planes = 1 if n == 2 else n
    k_n = np.zeros(MAX_WHEELS)
    k_n[:planes] = gains.per_plane(planes)
    points = np.zeros(3 * MAX_WHEELS)
    points[:3 * n] = np.asarray(geometry.contact_points, dtype=float).ravel()
    k_rec = np.zeros(MAX_WHEELS)
    k_rec[:planes] = gains.recovery_per_plane(planes)
    values = dict(n_wheels=float(n), k_n_recovery=k_rec, k_rate=gains.k_rate, k_In=gains.k_In, mu_hat=gains.mu_hat,
                  slide_speed_eps=gains.slide_speed_eps, hysteresis=gains.hysteresis, k_p=gains.k_p,
                  k_d=gains.k_d, k_R=gains.k_R, k_w=gains.k_w, k_f=gains.k_f,
                  k_I=gains.k_I, k_n=k_n, tau_max=gains.torque_limit(), delta_F=gains.delta_F, dt=1.0 / rate_hz,
                  mass=vehicle.mass, gravity=vehicle.gravity, inertia=vehicle.inertia_entries, points=points,
                  **{**_LIMITS, **limits})
    return {f.name: np.atleast_1d(np.asarray(values[f.name], dtype=float)).reshape(f.size) for f in PARAMS}


def default_params(n_wheels: int) -> dict[str, np.ndarray]:
    """Defaults baked into ``symslide_params_default``: the paper's gains, the OMAV vehicle, preset layouts."""
    return params_from(_default_geometry(n_wheels))


def pack_params(values: dict) -> np.ndarray:
    """Flat (all-double) packing of the parameter fields, in ``PARAMS`` order."""
    missing = [f.name for f in PARAMS if f.name not in values]
    if missing:
        raise ValueError(f"params: missing field(s) {missing}")
    return np.concatenate([np.asarray(values[f.name], dtype=float).reshape(f.size) for f in PARAMS])


def unpack_params(flat: np.ndarray) -> dict[str, np.ndarray]:
    """Return the parameter fields (name -> array) of a flat parameter vector."""
    return {name: np.asarray(flat[s], dtype=float) for name, s in offsets(PARAMS).items()}


def pack_measurements(meas, out: np.ndarray | None = None) -> np.ndarray:
    """Flat packing of a :class:`symslide.control.Measurements` (pressure padded with 0)."""
    flat = np.zeros(flat_size(MEASUREMENTS)) if out is None else out
    k = 0
    for f in MEASUREMENTS:
        value = np.asarray(getattr(meas, f.name), dtype=float).ravel()
        if value.size > f.size or (f.name != "pressure" and value.size != f.size):
            raise ValueError(f"measurements.{f.name}: expected {f.size} values, got {value.size}")
        flat[k:k + value.size] = value
        flat[k + value.size:k + f.size] = 0.0
        k += f.size
    return flat


def state_rows(state, count: int) -> np.ndarray:
    """Return (count, flat STATE) controller states: rows as given, or a force integral per case (the rest zero)."""
    state = np.asarray(state, dtype=float)
    size = flat_size(STATE)
    if state.ndim == 2 and state.shape[1] == size:
        return np.ascontiguousarray(np.broadcast_to(state, (count, size)))
    out = np.zeros((count, size))
    out[:, 0] = np.broadcast_to(state.reshape(-1), (count,))
    return out
