"""Scenarios as data (TOML): geometry, vehicle, surface, contact, low level, sensors, references.

A scenario file has the sections below; every key is optional except where noted, unknown keys
are errors that name the key, and the paper's scenarios ship as presets
(``symslide/sim/scenarios/*.toml``, ``load_scenario("paper-d")``).

[scenario]   name, model ("spatial" | "planar"), duration, dt, seed, description
[geometry]   preset ("planar" | "3-wheel" | "4-wheel") and/or EndEffector fields
[vehicle]    mass, inertia, com_offset, gravity
[surface]    point, normal; or height and tilt_deg = [about x, about y] of a ceiling
[contact]    ContactParams fields
[actuator]   time_constant, delay_steps, torque_limit, force_limit
[uncertainty] source ("none" | "constant" | "series" | "bounded" | "identified"), axes
             ("planar" | "all"), scale (multiplies the uncertainty: one factor or six), bias, file (CSV with t and
             six wrench columns), lower, upper, kind; identified: log ("embedded" or a path; FT
             and estimator channels), kind ("series" | "constant" | "bounded" | "ar1" | "ar1-wrench"), quantile,
             settle (s dropped after each touchdown, default 0.1: the impact is the estimator's lag)
[sensors]    pressure_noise, pressure_gain, pressure_bias, pressure_time_constant,
             pressure_delay_steps, observer_gain, ft_noise
[reference]  PushSlideReference fields
[controller] name, rate_hz and Gains fields
"""

from __future__ import annotations

import copy
import math
from dataclasses import MISSING, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..control.gains import Gains
from ..errors import InputError, check_tables, read_toml
from ..geometry import EndEffector, GeometryError, preset
from ..plausibility import check_platform
from .contact import ContactParams, Surface
from .plant import Vehicle
from .reference import PushSlideReference

__all__ = ["ScenarioError", "Scenario", "load_scenario", "scenario_from_dict", "PRESET_NAMES", "IDENTIFIED_KINDS",
           "NUMERIC_SECTIONS", "field_shapes"]

SECTIONS = {
    "scenario": {"name", "model", "duration", "dt", "seed", "description"},
    "geometry": {"preset", "wheel_distance", "tip_height", "wheel_angles_deg", "ft_offset", "wheel_radius",
                 "rolling_angles_deg", "n_wheels"},
    "vehicle": {f.name for f in fields(Vehicle)},
    "surface": {"point", "normal", "height", "tilt_deg"},
    "contact": {f.name for f in fields(ContactParams)},
    "actuator": {"time_constant", "delay_steps", "torque_limit", "force_limit"},
    "uncertainty": {"source", "axes", "bias", "file", "lower", "upper", "kind", "log", "quantile", "scale", "settle"},
    "sensors": {"pressure_noise", "pressure_gain", "pressure_bias", "pressure_time_constant",
                "pressure_delay_steps", "observer_gain", "ft_noise"},
    "reference": ({f.name for f in fields(PushSlideReference) if not f.name.startswith("_")}
                  - {"tip_height", "surface_point", "surface_normal", "wheel_radius"}),
    "controller": {"name", "rate_hz"} | {f.name for f in fields(Gains)},
}

#: ``uncertainty.kind`` of source ``"identified"``: the samples replayed, their mean, a member of
#: their box, a fresh AR(1) realization, or one of only its wrench part (noise on the axes correlated
#: one period apart; see :meth:`symslide.uncertainty.AR1NoiseModel.wrench_part`).
IDENTIFIED_KINDS: tuple[str, ...] = ("series", "constant", "bounded", "ar1", "ar1-wrench")

_PRESET_DIR = "scenarios"


class ScenarioError(InputError):
    """A scenario is invalid; the message names the file and the key."""


@dataclass
class Scenario:
    """A validated scenario, ready to simulate."""

    name: str
    model: str
    duration: float
    dt: float
    seed: int
    geometry: EndEffector
    vehicle: Vehicle
    surface: Surface
    contact: ContactParams
    reference: PushSlideReference
    gains: Gains
    controller: str
    controller_rate_hz: float
    actuator: dict = field(default_factory=dict)
    uncertainty: dict = field(default_factory=dict)
    sensors: dict = field(default_factory=dict)
    description: str = ""
    source: str = "<dict>"
    raw: dict = field(default_factory=dict)

    def replace(self, **sections: Mapping[str, Any]) -> "Scenario":
        """Return a copy with some keys of some sections changed, re-validated (e.g. for studies)."""
        raw = copy.deepcopy(self.raw)
        for section, values in sections.items():
            raw.setdefault(section, {}).update(values)
        return scenario_from_dict(raw, source=f"{self.source} (modified)")


#: Keys where +-inf is meaningful ("no limit"); NaN is refused everywhere.
_INF_ALLOWED = {("actuator", "torque_limit"), ("actuator", "force_limit"), ("uncertainty", "lower"),
                ("uncertainty", "upper")}
#: Sections made of numbers only: a key without a shape of its own (``field_shapes``) takes a
#: number or a list of numbers (one per axis or wheel).
NUMERIC_SECTIONS = {"actuator", "sensors"}


_PLAUSIBILITY_LABELS = {"wheel_distance": "geometry.wheel_distance", "tip_height": "geometry.tip_height",
                        "mass": "vehicle.mass", "push_force": "reference.push_force"}


def _numeric_default(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return True
    return isinstance(value, tuple) and len(value) > 0 and all(_numeric_default(v) for v in value)


#: Shapes of keys whose dataclass default does not say it: "scalar", "int", "str", "list" (flat
#: numbers), or n (exactly n numbers).
_SHAPES: dict[tuple[str, str], Any] = {
    ("scenario", "duration"): "scalar", ("scenario", "dt"): "scalar", ("controller", "rate_hz"): "scalar",
    ("surface", "height"): "scalar", ("surface", "tilt_deg"): 2, ("surface", "point"): 3,
    ("surface", "normal"): 3, ("geometry", "n_wheels"): "int", ("geometry", "wheel_angles_deg"): "list",
    ("geometry", "rolling_angles_deg"): "list", ("geometry", "preset"): "str", ("vehicle", "com_offset"): 3,
    ("vehicle", "inertia"): "3x3", ("geometry", "wheel_distance"): "scalar", ("geometry", "tip_height"): "scalar",
    ("geometry", "ft_offset"): "scalar", ("geometry", "wheel_radius"): "scalar",
    ("actuator", "torque_limit"): "scalar", ("actuator", "force_limit"): "scalar",
    ("sensors", "observer_gain"): "scalar",
}


def field_shapes() -> dict[tuple[str, str], Any]:
    """Return per (section, key) the shape its value must have (from the dataclass defaults and types).

    A shape is ``"scalar"``, ``"int"``, ``"str"``, ``"list"`` (flat numbers), ``"scalar-or-list"``,
    ``"3x3"`` or n (exactly n numbers); keys not listed are checked only as numbers where
    :data:`NUMERIC_SECTIONS` says so. The scenario loader checks values with it, and
    ``tests/test_docs_format.py`` renders the ``type`` cells of ``docs/scenario-format.md`` from it.
    """
    out: dict[tuple[str, str], Any] = {}
    for section, cls in (("vehicle", Vehicle), ("contact", ContactParams), ("reference", PushSlideReference),
                         ("controller", Gains)):
        for f in fields(cls):
            if f.default is MISSING or not _numeric_default(f.default):
                continue
            either = "tuple" in str(f.type) and "|" in str(f.type)  # float | tuple: one or per wheel / axis
            if isinstance(f.default, tuple):
                out[(section, f.name)] = "list"
            else:
                out[(section, f.name)] = "scalar-or-list" if either else "scalar"
    out.update(_SHAPES)
    return out


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_values(raw: Mapping[str, Any], where: str) -> None:
    """Numbers where numbers belong, of the right shape, and no NaN (nor inf, but for limits).

    TOML has ``nan`` and ``inf`` literals; without this a NaN ``com_offset`` reached the plant
    and ended the run at its first step, ``mass = "heavy"`` gave a numpy ufunc message and
    ``tilt_deg = 0`` a Python unpacking error.
    """
    shapes = field_shapes()

    def walk(value: Any, section: str, key: str, label: str) -> None:
        if isinstance(value, list):
            for i, v in enumerate(value):
                walk(v, section, key, f"{label}[{i}]")
            return
        if isinstance(value, float) and math.isnan(value):
            raise ScenarioError(f"{where}: {label}: must be a number, got nan")
        if isinstance(value, float) and math.isinf(value) and (section, key) not in _INF_ALLOWED:
            raise ScenarioError(f"{where}: {label}: must be finite, got {value}")

    def shape(value: Any, rule: Any, label: str) -> None:
        flat = isinstance(value, list) and all(_is_number(v) for v in value)
        if rule == "scalar" and not _is_number(value):
            raise ScenarioError(f"{where}: {label}: expected a number, got {value!r}")
        if rule == "int" and not (isinstance(value, int) and not isinstance(value, bool)):
            raise ScenarioError(f"{where}: {label}: expected a whole number, got {value!r}")
        if rule == "str" and not isinstance(value, str):
            raise ScenarioError(f"{where}: {label}: expected a string, got {value!r}")
        if rule == "list" and not (flat and value):
            raise ScenarioError(f"{where}: {label}: expected a list of numbers, got {value!r}")
        if rule == "scalar-or-list" and not (_is_number(value) or (flat and value)):
            raise ScenarioError(f"{where}: {label}: expected a number or a list of numbers, got {value!r}")
        if isinstance(rule, int) and not isinstance(rule, bool) and not (flat and len(value) == rule):
            raise ScenarioError(f"{where}: {label}: expected {rule} numbers, got {value!r}")
        if rule == "3x3" and not (isinstance(value, list) and len(value) == 3
                                  and all(isinstance(r, list) and len(r) == 3 and all(map(_is_number, r))
                                          for r in value)):
            raise ScenarioError(f"{where}: {label}: expected a 3x3 matrix (three lists of three numbers), "
                                f"got {value!r}")

    for section, table in raw.items():
        if not isinstance(table, Mapping):
            continue
        for key, value in table.items():
            label = f"{section}.{key}"
            rule = shapes.get((section, key))
            if rule is None and section in NUMERIC_SECTIONS:
                rule = "scalar-or-list"
            if rule is not None:
                shape(value, rule, label)
            walk(value, section, key, label)


def _tuple(v):
    if isinstance(v, list):
        return tuple(_tuple(x) for x in v)
    return v


def _build(where: str, section: str, fn, **kwargs):
    try:
        return fn(**kwargs)
    except (ValueError, TypeError, GeometryError) as exc:
        msg = str(exc)
        if not msg.startswith(section):
            msg = f"{section}: {msg}"
        raise ScenarioError(f"{where}: {msg}") from None


def _geometry(raw: Mapping[str, Any], where: str, model: str) -> EndEffector:
    g = dict(raw)
    name = g.pop("preset", "planar" if model == "planar" else "3-wheel")
    try:
        base = preset(name)
    except GeometryError as exc:
        raise ScenarioError(f"{where}: geometry.{exc}") from None
    meta = {**base.to_meta(), **{k: _tuple(v) for k, v in g.items()}}
    if "wheel_angles_deg" in g and "n_wheels" not in g:
        meta["n_wheels"] = len(g["wheel_angles_deg"])
    try:
        ee = EndEffector.from_meta(meta, where="geometry")
    except GeometryError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    if model == "planar" and ee.n_wheels != 2:
        raise ScenarioError(f"{where}: geometry.wheel_angles_deg: the planar model needs 2 wheels, got {ee.n_wheels}")
    if model == "spatial" and ee.n_wheels < 3:
        raise ScenarioError(f"{where}: geometry.wheel_angles_deg: the spatial model needs >= 3 wheels, "
                            f"got {ee.n_wheels}")
    return ee


def _surface(raw: Mapping[str, Any], where: str, model: str) -> Surface:
    if ("point" in raw or "normal" in raw) and ("height" in raw or "tilt_deg" in raw):
        raise ScenarioError(f"{where}: surface: give point/normal or height/tilt_deg, not both")
    if "height" in raw or "tilt_deg" in raw or not raw:
        height = float(raw.get("height", 2.0))
        rx, ry = np.deg2rad(raw.get("tilt_deg", [0.0, 0.0]))
        # A ceiling (normal -z) tilted about x_W then y_W.
        n = np.array([0.0, 0.0, -1.0])
        Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
        Ry = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
        normal = Ry @ Rx @ n
        if model == "planar" and abs(rx) > 0:
            raise ScenarioError(f"{where}: surface.tilt_deg: the planar model tilts about y only, "
                                f"got {list(np.rad2deg([rx, ry]))}")
        return _build(where, "surface", Surface, point=(0.0, 0.0, height), normal=tuple(normal))
    return _build(where, "surface", Surface, point=_tuple(raw.get("point", (0.0, 0.0, 2.0))),
                  normal=_tuple(raw.get("normal", (0.0, 0.0, -1.0))))


def scenario_from_dict(raw: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Validate a scenario given as nested dicts (the parsed TOML)."""
    check_tables(raw, SECTIONS, source, ScenarioError)
    _check_values(raw, source)
    sc = dict(raw.get("scenario", {}))
    model = sc.get("model", "spatial")
    if model not in ("spatial", "planar"):
        raise ScenarioError(f"{source}: scenario.model: expected 'spatial' or 'planar', got {model!r}")
    duration, dt = float(sc.get("duration", 10.0)), float(sc.get("dt", 1e-3))
    if not duration > 0:
        raise ScenarioError(f"{source}: scenario.duration: must be > 0, got {duration}")
    if not 0 < dt <= 1e-3:
        raise ScenarioError(f"{source}: scenario.dt: the plant runs at >= 1 kHz: need 0 < dt <= 0.001, got {dt}")
    geometry = _geometry(raw.get("geometry", {}), source, model)
    vehicle = _build(source, "vehicle", Vehicle, **{k: _tuple(v) for k, v in raw.get("vehicle", {}).items()})
    if not vehicle.gravity > 0:  # the log format (and the force-angle measure) need gravity along -z_W
        raise ScenarioError(f"{source}: vehicle.gravity: must be > 0, got {vehicle.gravity}")
    surface = _surface(raw.get("surface", {}), source, model)
    contact = _build(source, "contact", ContactParams, **{k: _tuple(v) for k, v in raw.get("contact", {}).items()})
    try:
        contact.per_wheel("stiffness", geometry.n_wheels)
        contact.per_wheel("damping", geometry.n_wheels)
        contact.per_wheel("mu_roll", geometry.n_wheels)
        contact.per_wheel("mu_lateral", geometry.n_wheels)
    except ValueError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    ref_kw = {k: _tuple(v) for k, v in raw.get("reference", {}).items()}
    reference = _build(source, "reference", PushSlideReference, tip_height=geometry.tip_height,
                       surface_point=tuple(surface.point), surface_normal=tuple(surface.normal),
                       wheel_radius=geometry.wheel_radius, **ref_kw)
    ctrl = dict(raw.get("controller", {}))
    name = ctrl.pop("name", "normal-force")
    rate = float(ctrl.pop("rate_hz", 100.0))
    if not rate > 0 or abs(1.0 / (rate * dt) - round(1.0 / (rate * dt))) > 1e-9:
        raise ScenarioError(f"{source}: controller.rate_hz: must divide the plant rate {1 / dt:g} Hz, got {rate}")
    gains = _build(source, "controller", Gains.from_dict, data=ctrl)
    if name not in ("normal-force", "impedance"):
        raise ScenarioError(f"{source}: controller.name: unknown controller {name!r}; "
                            "known: ['impedance', 'normal-force']")
    unc = dict(raw.get("uncertainty", {}))
    if unc.get("source", "none") not in ("none", "constant", "series", "bounded", "identified"):
        raise ScenarioError(f"{source}: uncertainty.source: expected none, constant, series, bounded or identified, "
                            f"got {unc['source']!r}")
    if unc.get("source") == "identified" and unc.get("kind", "series") not in IDENTIFIED_KINDS:
        raise ScenarioError(f"{source}: uncertainty.kind: expected one of {list(IDENTIFIED_KINDS)}, "
                            f"got {unc['kind']!r}")
    scale = unc.get("scale", 1.0)
    values = scale if isinstance(scale, (list, tuple)) else [scale]
    if (len(values) not in (1, 6) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values)
            or not all(np.isfinite(v) and v >= 0 for v in values)):
        raise ScenarioError(f"{source}: uncertainty.scale: a number >= 0 or six (one per axis), got {scale!r}")
    if unc.get("axes", "all") not in ("all", "planar"):
        raise ScenarioError(f"{source}: uncertainty.axes: expected 'all' or 'planar', got {unc['axes']!r}")
    seed = sc.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ScenarioError(f"{source}: scenario.seed: a whole number >= 0, got {seed!r}")
    check_platform(source, stacklevel=3, labels=_PLAUSIBILITY_LABELS, wheel_distance=geometry.wheel_distance,
                   tip_height=geometry.tip_height, mass=vehicle.mass, push_force=reference.push_force)
    return Scenario(
        name=str(sc.get("name", Path(source).stem)), model=model, duration=duration, dt=dt, seed=seed,
        geometry=geometry, vehicle=vehicle, surface=surface, contact=contact, reference=reference,
        gains=gains, controller=name, controller_rate_hz=rate, actuator=dict(raw.get("actuator", {})),
        uncertainty=unc, sensors=dict(raw.get("sensors", {})), description=str(sc.get("description", "")),
        source=source, raw=copy.deepcopy(dict(raw)),
    )


def _preset_files() -> dict[str, Path]:
    folder = resources.files("symslide.sim") / _PRESET_DIR
    return {Path(str(p)).stem: Path(str(p)) for p in folder.iterdir() if str(p).endswith(".toml")}


PRESET_NAMES = sorted(_preset_files())


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a scenario from a TOML file, or a preset by name.

    Parameters
    ----------
    name_or_path : str or path-like
        A scenario TOML file, or a preset: ``paper-a`` ... ``paper-d`` (the paper's robustness
        cases), ``paper-recovery-0``/``10``/``20``, ``paper-3wheel``, ``ceiling-push-3wheel``
        (``symslide simulate --help`` lists them). A file of that name wins over a preset.

    Returns
    -------
    Scenario
        Geometry, vehicle, surface, contact, low-level system, sensors, reference, controller
        and gains; ``sc.replace(section={...})`` changes values (checked again).

    Raises
    ------
    ScenarioError
        No such file or preset, invalid TOML, or a bad value (the key is named).

    Examples
    --------
    >>> import symslide as ss
    >>> sc = ss.load_scenario("paper-3wheel")
    >>> sc.geometry.n_wheels, sc.model
    (3, 'spatial')
    >>> stiff = sc.replace(contact={"stiffness": 1e5})
    >>> stiff.name == sc.name
    True
    """
    path = Path(name_or_path)
    presets = _preset_files()
    if not path.exists() and str(name_or_path) in presets:
        path = presets[str(name_or_path)]
    if not path.exists():
        raise ScenarioError(f"{name_or_path}: no such scenario file or preset; presets: {sorted(presets)}")
    return scenario_from_dict(read_toml(path, "scenario TOML file", ScenarioError), source=str(path))
