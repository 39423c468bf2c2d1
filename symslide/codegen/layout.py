"""The C controller's data layout.

One list of parameter, measurement and output fields serves the header, the bindings and the twin;
the members themselves are the table ``templates/layout.toml``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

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


def _read_structs() -> dict[str, tuple[Field, ...]]:
    """Read the struct members of ``templates/layout.toml`` (package data, beside the C templates)."""
    text = (Path(__file__).resolve().parent / "templates" / "layout.toml").read_text(encoding="utf-8")
    structs = {}
    for struct, members in tomllib.loads(text).items():
        fields = []
        for member in members:
            member = dict(member)
            per_wheel = member.pop("per_wheel", 0)
            size = per_wheel * MAX_WHEELS if per_wheel else member.pop("size", 1)
            fields.append(Field(size=size, **member))
        structs[struct] = tuple(fields)
    return structs


_STRUCTS = _read_structs()
#: The parameter struct ``symslide_params_t``, member by member.
PARAMS: tuple[Field, ...] = _STRUCTS["params"]
#: The measurement struct ``symslide_measurements_t``.
MEASUREMENTS: tuple[Field, ...] = _STRUCTS["measurements"]
#: The output struct ``symslide_output_t``.
OUTPUTS: tuple[Field, ...] = _STRUCTS["outputs"]
#: The controller's state, flat, as the differential test sets it per case.
STATE: tuple[Field, ...] = _STRUCTS["state"]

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
