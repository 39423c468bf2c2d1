"""ROS 1 and ROS 2 bags to the symslide log format (and back), with the ``rosbags`` package.

``symslide import BAG --map MAPPING.toml --out LOG`` calls :func:`import_bag`. A *mapping* (TOML)
says which topic feeds which log channel, in which units and frames, and onto which time base
the channels are resampled. No ROS installation is needed: ``rosbags`` reads both bag versions
(ROS 1 ``.bag`` files, ROS 2 bag directories with sqlite3 or mcap storage).

Mapping
-------
Every section and key below is checked; an unknown or malformed one is an error naming the
mapping file and ``section.key``. Lengths in ``[frames]`` and ``point`` keys are in metres.

.. code-block:: toml

    [bag]
    stamps = "header"         # "header": header.stamp where the message has one, else the
                              # bag's receive time; "receive": always the receive time
    typestore = "ros2_humble" # only for bags without embedded message definitions

    [time]
    rate_hz = 100.0           # the log's time base (sample_rate_hz); default 100
    start = 0.0               # s after the common start of all mapped topics (optional)
    end = 12.0                # s after the common start (optional; default: common end)
    max_gap = 0.5             # s; a longer gap between two messages of a topic is an error

    [frames]
    # Source body frame S = the frame of the pose topic (Odometry child_frame_id, e.g. a FLU
    # base_link). Each axis of the symslide body frame B written in S coordinates (the columns
    # of R_SB); must be right-handed and orthonormal. Default: B = S.
    body_axes = { x = [1, 0, 0], y = [0, 1, 0], z = [0, 0, 1] }
    com = [0.0, 0.0, 0.0]     # nominal CoM (origin of B) in S coordinates, m
    world = "enu"             # source world frame: "enu" (ROS REP 103, z up) or "ned" (PX4)

    [meta]                    # log metadata (docs/log-format.md): source, description, mass,
    source = "experiment"     # inertia, gravity, controller, surface; defaults: experiment,
    mass = 4.04               # the DESIGN.md vehicle, g = 9.81, no surface
    [meta.geometry]
    preset = "3-wheel"        # "planar" | "3-wheel" | "4-wheel", plus any geometry field

    [pose]                    # required: nav_msgs/Odometry, geometry_msgs/PoseStamped,
    topic = "/omav/odometry"  # PoseWithCovarianceStamped or TransformStamped
    length_unit = "m"         # m | cm | mm
    twist = "message"         # "message" (Odometry only) | "differentiate" | "topic" ([twist])
    twist_frame = "body"      # Odometry twist in S (REP 105, default) or "world"

    [twist]                   # optional: geometry_msgs/TwistStamped (or WithCovariance)
    topic = "/omav/twist"
    frame = "body"            # "body" (S) or "world"
    length_unit = "m"
    angle_unit = "rad"        # rad | deg (per second)

    [cmd]                     # required: geometry_msgs/WrenchStamped, the commanded wrench
    topic = "/omav/wrench_command"
    frame = "source"          # message axes: "source" (S, default), "body" (B) or
                              # axes = { x = [...], y = [...], z = [...] } in B coordinates
    point = [0, 0, 0]         # point (in B, m) the message's torque is taken about; the log's
                              # cmd/est torques are about the CoM, ft about (0, 0, h_ft)
    force_unit = "N"          # N | mN | kN | kgf | gf
    torque_unit = "N*m"       # N*m | N*mm | mN*m
    interpolation = "previous"  # "previous" (zero-order hold, default for cmd) | "linear"

    [est]                     # optional, as [cmd]: the low-level external-wrench estimate
    [ft]                      # optional, as [cmd]: the force-torque sensor

    [ref]                     # optional: position reference (a pose-type topic) -> ref_x..z;
    topic = "/omav/reference" # ref_v*, ref_a* by differences of the resampled position
    length_unit = "m"

    [ref_force]               # optional: pushing-force reference along z_B -> ref_fz
    topic = "/omav/push_force"  # Float64/Float32 ("data") or WrenchStamped ("wrench.force.z")
    unit = "N"
    interpolation = "previous"

    [wheels]                  # optional: per-wheel pressure sensors, wheel 1..N in order
    topics = ["/wheel1/force", "/wheel2/force", "/wheel3/force"]
    field = "data"            # message field; default by type: std_msgs Float64/Float32 "data",
                              # sensor_msgs/FluidPressure "fluid_pressure",
                              # geometry_msgs/WrenchStamped "wrench.force.z"
    scale = 1.0               # multiplies the field into N (e.g. a membrane area for Pa)
    unit = "N"                # N | mN | kN | kgf | gf (or "Pa" with scale = area in m^2)

Frame conversion: with R_WS, p_S from the pose, R_WB = R_WS R_SB, the CoM is
p = p_S + R_WS c_S, its velocity v = v_S + R_WS (omega_S x c_S), and omega_B = R_SB^T omega_S.
A wrench (f_M, tau_M) about point p_M with axes R_BM becomes f = R_BM f_M and, about the log's
point p_L, tau = R_BM tau_M + (p_M - p_L) x f.

Resampling: the time base runs at ``rate_hz`` over the overlap of all mapped topics (from the
latest first message to the earliest last one); the log's ``t`` counts seconds from its first
sample, and ``meta["ros"]`` keeps the bag, the absolute start (ns) and the topic list. Vectors
are interpolated linearly (or held, ``interpolation = "previous"``), attitudes by slerp.
Stamps must be strictly increasing per topic, or the import stops naming the topic and message.

Python API
----------
``import_bag(bag, mapping, out=None) -> Log``; ``load_mapping(path_or_dict) -> Mapping``;
``export_bag(log, bag, version=2) -> Path`` writes a log as a bag (Odometry, WrenchStamped,
Float64 per wheel) that ``default_mapping(log)`` imports back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence
from typing import Mapping as TMapping

import numpy as np

from ..errors import InputError, check_tables, read_tables
from .log import Log, LogError, write_log

__all__ = [
    "BagError",
    "Mapping",
    "load_mapping",
    "SECTIONS",
    "read_topics",
    "import_bag",
    "export_bag",
    "default_mapping",
    "POSE_TYPES",
    "TWIST_TYPES",
    "WRENCH_TYPES",
    "WHEEL_TYPES",
]


class BagError(InputError):
    """A bag or a mapping cannot be converted; the message names the file, topic and key."""


# --- message types ----------------------------------------------------------------------

POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
)
TWIST_TYPES = ("geometry_msgs/msg/TwistStamped", "geometry_msgs/msg/TwistWithCovarianceStamped")
WRENCH_TYPES = ("geometry_msgs/msg/WrenchStamped",)
WHEEL_TYPES = (
    "std_msgs/msg/Float64",
    "std_msgs/msg/Float32",
    "sensor_msgs/msg/FluidPressure",
    "geometry_msgs/msg/WrenchStamped",
)
_WHEEL_FIELD = {
    "std_msgs/msg/Float64": "data",
    "std_msgs/msg/Float32": "data",
    "sensor_msgs/msg/FluidPressure": "fluid_pressure",
    "geometry_msgs/msg/WrenchStamped": "wrench.force.z",
}

_LENGTH = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
_ANGLE = {"rad": 1.0, "deg": math.pi / 180.0}
_FORCE = {"N": 1.0, "mN": 1e-3, "kN": 1e3, "kgf": 9.80665, "gf": 9.80665e-3}
_TORQUE = {"N*m": 1.0, "Nm": 1.0, "N.m": 1.0, "N*mm": 1e-3, "Nmm": 1e-3, "mN*m": 1e-3}
_WHEEL_UNITS = {**_FORCE, "Pa": 1.0}

_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

_DEFAULT_META = {
    "source": "experiment",
    "mass": 4.04,
    "inertia": [[0.0784, 0.0, 0.0], [0.0, 0.0818, 0.0], [0.0, 0.0, 0.1534]],
    "gravity": 9.81,
}

#: The mapping's sections and the keys each may hold (docs/rosbag-mapping.md documents each).
SECTIONS: dict[str, set[str]] = {
    "bag": {"stamps", "typestore"},
    "time": {"rate_hz", "start", "end", "max_gap"},
    "frames": {"body_axes", "com", "world"},
    "meta": {"source", "description", "geometry", "mass", "inertia", "gravity", "controller", "surface"},
    "pose": {"topic", "type", "length_unit", "twist", "twist_frame"},
    "twist": {"topic", "type", "frame", "length_unit", "angle_unit"},
    "cmd": {"topic", "type", "frame", "axes", "point", "force_unit", "torque_unit", "interpolation"},
    "est": {"topic", "type", "frame", "axes", "point", "force_unit", "torque_unit", "interpolation"},
    "ft": {"topic", "type", "frame", "axes", "point", "force_unit", "torque_unit", "interpolation"},
    "wheels": {"topics", "type", "field", "scale", "unit", "interpolation"},
    "ref": {"topic", "type", "length_unit"},
    "ref_force": {"topic", "type", "field", "scale", "unit", "interpolation"},
}


def normalize_type(name: str) -> str:
    """``pkg/Type`` (ROS 1 spelling) -> ``pkg/msg/Type`` (the ``rosbags`` spelling)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


# --- the mapping --------------------------------------------------------------------------


@dataclass
class WrenchChannel:
    """One WrenchStamped topic mapped onto ``cmd_*``, ``est_*`` or ``ft_*``."""

    prefix: str
    topic: str
    axes: np.ndarray | None  # R_BM; None: the source body frame (R_SB^T)
    point: np.ndarray | None  # reference point of the message torque in B; None: the log's point
    force_scale: float
    torque_scale: float
    interpolation: str
    type: str | None = None


@dataclass
class Mapping:
    """A validated import mapping (see the module docstring for the TOML)."""

    source: str
    pose_topic: str
    pose_type: str | None = None
    length_scale: float = 1.0
    twist_mode: str = "auto"
    twist_frame: str = "body"
    twist_topic: str | None = None
    twist_type: str | None = None
    twist_topic_frame: str = "body"
    twist_length_scale: float = 1.0
    twist_angle_scale: float = 1.0
    wrenches: list[WrenchChannel] = field(default_factory=list)
    wheel_topics: list[str] = field(default_factory=list)
    wheel_type: str | None = None
    wheel_field: str | None = None
    wheel_scale: float = 1.0
    wheel_interpolation: str = "linear"
    ref_topic: str | None = None
    ref_type: str | None = None
    ref_length_scale: float = 1.0
    ref_force_topic: str | None = None
    ref_force_type: str | None = None
    ref_force_field: str | None = None
    ref_force_scale: float = 1.0
    ref_force_interpolation: str = "previous"
    stamps: str = "header"
    typestore: str | None = None
    rate_hz: float = 100.0
    start: float | None = None
    end: float | None = None
    max_gap: float = 0.5
    R_SB: np.ndarray = field(default_factory=lambda: np.eye(3))
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R_W_src: np.ndarray = field(default_factory=lambda: np.eye(3))
    meta: dict = field(default_factory=dict)

    def topics(self) -> list[str]:
        """Every topic the mapping reads."""
        out = [self.pose_topic] + ([self.twist_topic] if self.twist_topic else [])
        out += [w.topic for w in self.wrenches] + list(self.wheel_topics)
        return out + [t for t in (self.ref_topic, self.ref_force_topic) if t]


def _err(where: str, key: str, msg: str) -> BagError:
    return BagError(f"{where}: {key}: {msg}")


def _number(sec: TMapping, key: str, where: str, name: str, positive: bool = False) -> float | None:
    """``sec[key]`` as a finite float (> 0 if ``positive``), None if absent; errors name ``name.key``."""
    if key not in sec:
        return None
    v = sec[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _err(where, f"{name}.{key}", f"expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise _err(where, f"{name}.{key}", f"must be > 0, got {v!r}")
    return float(v)


def _number_or(sec: TMapping, key: str, where: str, name: str, default: float, positive: bool = False) -> float:
    """``sec[key]`` as :func:`_number` reads it, ``default`` if absent."""
    value = _number(sec, key, where, name, positive)
    return default if value is None else value


def _choice(sec: TMapping, key: str, where: str, name: str, choices: Sequence[str], default: str) -> str:
    v = sec.get(key, default)
    if v not in choices:
        raise _err(where, f"{name}.{key}", f"expected one of {list(choices)}, got {v!r}")
    return v


def _unit(sec: TMapping, key: str, where: str, name: str, table: dict[str, float], default: str) -> float:
    v = sec.get(key, default)
    if v not in table:
        raise _err(where, f"{name}.{key}", f"unknown unit {v!r}; known: {sorted(table)}")
    return table[v]


def _vector(v: Any, where: str, key: str) -> np.ndarray:
    if (not isinstance(v, (list, tuple)) or len(v) != 3
            or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)
            or not all(math.isfinite(x) for x in v)):
        raise _err(where, key, f"expected three finite numbers, got {v!r}")
    return np.asarray(v, dtype=float)


def _axes(v: Any, where: str, key: str) -> np.ndarray:
    """Return a rotation matrix from ``{x = [...], y = [...], z = [...]}`` (its columns)."""
    if not isinstance(v, TMapping) or set(v) != {"x", "y", "z"}:
        raise _err(where, key, f"expected a table {{x = [..], y = [..], z = [..]}}, got {v!r}")
    R = np.column_stack([_vector(v[a], where, f"{key}.{a}") for a in "xyz"])
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
        raise _err(where, key, f"the axes must be orthonormal, got {v!r}")
    if np.linalg.det(R) < 0:
        raise _err(where, key, f"the axes must be right-handed (x cross y = z), got {v!r}")
    return R


def _topic(sec: TMapping, where: str, name: str) -> str:
    if "topic" not in sec:
        raise _err(where, f"{name}.topic", "missing")
    t = sec["topic"]
    if not isinstance(t, str) or not t:
        raise _err(where, f"{name}.topic", f"expected a topic name, got {t!r}")
    return t


def _type(sec: TMapping, where: str, name: str, allowed: Sequence[str]) -> str | None:
    if "type" not in sec:
        return None
    t = sec["type"]
    if not isinstance(t, str) or normalize_type(t) not in allowed:
        raise _err(where, f"{name}.type", f"expected one of {list(allowed)}, got {t!r}")
    return normalize_type(t)


def _field(sec: TMapping, where: str, name: str) -> str | None:
    """Return the optional ``field`` of a scalar topic's table: a message field path such as ``data``."""
    f = sec.get("field")
    if f is not None and (not isinstance(f, str) or not f):
        raise _err(where, f"{name}.field", f"expected a field path such as 'data', got {f!r}")
    return f


def _scale(sec: TMapping, where: str, name: str, units: dict[str, float]) -> float:
    """Return a scalar topic's factor to SI: its ``scale`` (default 1) times its ``unit`` (default N)."""
    return _number_or(sec, "scale", where, name, 1.0) * _unit(sec, "unit", where, name, units, "N")


def _wrench_channel(raw: TMapping, name: str, where: str) -> WrenchChannel:
    sec = raw[name]
    topic = _topic(sec, where, name)
    if "axes" in sec and "frame" in sec:
        raise _err(where, f"{name}.axes", "give frame or axes, not both")
    axes = None
    if "axes" in sec:
        axes = _axes(sec["axes"], where, f"{name}.axes")
    elif _choice(sec, "frame", where, name, ("source", "body"), "source") == "body":
        axes = np.eye(3)
    point = _vector(sec["point"], where, f"{name}.point") if "point" in sec else None
    interp = _choice(sec, "interpolation", where, name, ("previous", "linear"),
                     "previous" if name == "cmd" else "linear")
    return WrenchChannel(
        prefix=name, topic=topic, axes=axes, point=point,
        force_scale=_unit(sec, "force_unit", where, name, _FORCE, "N"),
        torque_scale=_unit(sec, "torque_unit", where, name, _TORQUE, "N*m"),
        interpolation=interp, type=_type(sec, where, name, WRENCH_TYPES),
    )


def _meta(raw: TMapping, where: str) -> dict:
    from ..geometry import GeometryError, preset

    sec = dict(raw.get("meta", {}))
    meta = {**_DEFAULT_META, **{k: v for k, v in sec.items() if k != "geometry"}}
    if not isinstance(sec.get("geometry", {}), TMapping):
        raise _err(where, "meta.geometry", f"must be a table, got {sec['geometry']!r}")
    g = dict(sec.get("geometry", {}))
    name = g.pop("preset", "3-wheel")
    try:
        base = preset(name).to_meta()
    except GeometryError as exc:
        raise _err(where, "meta.geometry.preset", str(exc)) from None
    geometry = {**base, **g}
    if "wheel_angles_deg" in g and "n_wheels" not in g:
        geometry["n_wheels"] = len(g["wheel_angles_deg"])
    meta["geometry"] = geometry
    meta.setdefault("description", "")
    return meta


def load_mapping(mapping: str | Path | TMapping[str, Any], source: str | None = None) -> Mapping:
    """Validate a mapping given as a TOML file or as nested dicts (the parsed TOML).

    Parameters
    ----------
    mapping : str, path or mapping
        The mapping TOML (``docs/rosbag-mapping.md``), or its tables as dicts.
    source : str, optional
        Name used in messages for a dict mapping (default ``<mapping>``).

    Returns
    -------
    Mapping
        Topics, message types, units and frames, every default filled in.

    Raises
    ------
    BagError
        Naming the mapping file and ``section.key`` of the first problem.
    """
    raw, where = read_tables(mapping, "mapping file", source or "<mapping>", BagError)
    check_tables(raw, SECTIONS, where, BagError)
    if "pose" not in raw:
        raise _err(where, "pose", "missing: the log needs the pose (nav_msgs/Odometry or PoseStamped)")
    if "cmd" not in raw:
        raise _err(where, "cmd", "missing: the log needs the commanded wrench (geometry_msgs/WrenchStamped)")
    pose, tw, bag, tm, fr = (raw.get(k, {}) for k in ("pose", "twist", "bag", "time", "frames"))
    m = Mapping(source=where, pose_topic=_topic(pose, where, "pose"), pose_type=_type(pose, where, "pose", POSE_TYPES))
    m.length_scale = _unit(pose, "length_unit", where, "pose", _LENGTH, "m")
    m.twist_mode = _choice(pose, "twist", where, "pose", ("auto", "message", "differentiate", "topic"),
                           "topic" if "twist" in raw else "auto")
    m.twist_frame = _choice(pose, "twist_frame", where, "pose", ("body", "world"), "body")
    if m.twist_mode == "topic" and "twist" not in raw:
        raise _err(where, "pose.twist", "'topic' needs a [twist] section")
    if "twist" in raw:
        if m.twist_mode != "topic":
            raise _err(where, "pose.twist",
                       f"a [twist] section is given, so pose.twist must be 'topic', got {m.twist_mode!r}")
        m.twist_topic = _topic(tw, where, "twist")
        m.twist_type = _type(tw, where, "twist", TWIST_TYPES)
        m.twist_topic_frame = _choice(tw, "frame", where, "twist", ("body", "world"), "body")
        m.twist_length_scale = _unit(tw, "length_unit", where, "twist", _LENGTH, "m")
        m.twist_angle_scale = _unit(tw, "angle_unit", where, "twist", _ANGLE, "rad")
    m.wrenches = [_wrench_channel(raw, name, where) for name in ("cmd", "est", "ft") if name in raw]
    if "wheels" in raw:
        w = raw["wheels"]
        topics = w.get("topics")
        if not isinstance(topics, list) or not topics or not all(isinstance(t, str) and t for t in topics):
            raise _err(where, "wheels.topics", f"expected a list of topic names (wheel 1..N), got {topics!r}")
        m.wheel_topics = list(topics)
        m.wheel_type = _type(w, where, "wheels", WHEEL_TYPES)
        m.wheel_field = _field(w, where, "wheels")
        m.wheel_scale = _scale(w, where, "wheels", _WHEEL_UNITS)
        m.wheel_interpolation = _choice(w, "interpolation", where, "wheels", ("previous", "linear"), "linear")
    if "ref" in raw:
        m.ref_topic = _topic(raw["ref"], where, "ref")
        m.ref_type = _type(raw["ref"], where, "ref", POSE_TYPES)
        m.ref_length_scale = _unit(raw["ref"], "length_unit", where, "ref", _LENGTH, "m")
    if "ref_force" in raw:
        rf = raw["ref_force"]
        m.ref_force_topic = _topic(rf, where, "ref_force")
        m.ref_force_type = _type(rf, where, "ref_force", WHEEL_TYPES)
        m.ref_force_field = _field(rf, where, "ref_force")
        m.ref_force_scale = _scale(rf, where, "ref_force", _FORCE)
        m.ref_force_interpolation = _choice(rf, "interpolation", where, "ref_force", ("previous", "linear"), "previous")
    m.stamps = _choice(bag, "stamps", where, "bag", ("header", "receive"), "header")
    if "typestore" in bag:
        from rosbags.typesys import Stores

        names = [s.value for s in Stores]
        if bag["typestore"] not in names:
            raise _err(where, "bag.typestore", f"expected one of {names}, got {bag['typestore']!r}")
        m.typestore = bag["typestore"]
    m.rate_hz = _number_or(tm, "rate_hz", where, "time", 100.0, positive=True)
    m.start = _number(tm, "start", where, "time")
    m.end = _number(tm, "end", where, "time")
    m.max_gap = _number_or(tm, "max_gap", where, "time", 0.5, positive=True)
    if m.start is not None and m.end is not None and m.end <= m.start:
        raise _err(where, "time.end", f"must be after time.start = {m.start}, got {m.end}")
    if "body_axes" in fr:
        m.R_SB = _axes(fr["body_axes"], where, "frames.body_axes")
    if "com" in fr:
        m.com = _vector(fr["com"], where, "frames.com")
    m.R_W_src = _NED_TO_ENU if _choice(fr, "world", where, "frames", ("enu", "ned"), "enu") == "ned" else np.eye(3)
    m.meta = _meta(raw, where)
    n = int(m.meta["geometry"].get("n_wheels", 0) or 0)
    if m.wheel_topics and len(m.wheel_topics) != n:
        raise _err(where, "wheels.topics", f"{len(m.wheel_topics)} topics for geometry.n_wheels = {n}")
    return m


# --- reading the bag ----------------------------------------------------------------------


@dataclass
class TopicData:
    """The messages of one topic: stamps (ns) and extracted values (one row per message)."""

    topic: str
    msgtype: str
    stamps: np.ndarray
    values: dict[str, np.ndarray]


def _get(msg: Any, path: str, topic: str, msgtype: str) -> Any:
    obj = msg
    for part in path.split("."):
        if not hasattr(obj, part):
            raise BagError(f"topic {topic!r} ({msgtype}): no field {path!r} (at {part!r})")
        obj = getattr(obj, part)
    return obj


def _xyz(v) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _extract(kind: str, msg: Any, topic: str, msgtype: str, field_path: str | None = None) -> dict[str, Any]:
    """Return the values of one message for a channel kind (``pose``, ``twist``, ``wrench``, ``wheel``)."""
    if kind == "pose":
        if msgtype == "nav_msgs/msg/Odometry":
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            tw = msg.twist.twist
            return {"pos": _xyz(p), "quat": (q.x, q.y, q.z, q.w), "lin": _xyz(tw.linear), "ang": _xyz(tw.angular)}
        if msgtype == "geometry_msgs/msg/TransformStamped":
            p, q = msg.transform.translation, msg.transform.rotation
        elif msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
        else:
            p, q = msg.pose.position, msg.pose.orientation
        return {"pos": _xyz(p), "quat": (q.x, q.y, q.z, q.w)}
    if kind == "twist":
        tw = msg.twist.twist if msgtype.endswith("WithCovarianceStamped") else msg.twist
        return {"lin": _xyz(tw.linear), "ang": _xyz(tw.angular)}
    if kind == "wrench":
        return {"force": _xyz(msg.wrench.force), "torque": _xyz(msg.wrench.torque)}
    value = _get(msg, field_path or _WHEEL_FIELD[msgtype], topic, msgtype)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise BagError(f"topic {topic!r} ({msgtype}): field {field_path!r} is not a number: {value!r}")
    return {"value": float(value)}


def _stamp_of(msg: Any, receive_ns: int, use_header: bool) -> int:
    if use_header and hasattr(msg, "header"):
        st = msg.header.stamp
        return int(st.sec) * 1_000_000_000 + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))
    return int(receive_ns)


def _bag_paths(bag: Path) -> list[Path]:
    if not bag.exists():
        raise BagError(f"{bag}: no such bag (a ROS 1 .bag file or a ROS 2 bag directory)")
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        raise BagError(f"{bag}: a directory without metadata.yaml is not a ROS 2 bag")
    if bag.is_file() and bag.suffix != ".bag":
        raise BagError(f"{bag}: expected a ROS 1 .bag file or a ROS 2 bag directory")
    return [bag]


def read_topics(bag: str | Path, wanted: TMapping[str, tuple],
                stamps: str = "header", typestore: str | None = None) -> dict[str, TopicData]:
    """Read the given topics of a bag, checked, into arrays.

    Parameters
    ----------
    bag : str or path
        ROS 1 ``.bag`` file or ROS 2 bag directory.
    wanted : mapping
        topic -> (channel kind, accepted message types, wheel field path or None[, mapping key
        for messages]); the kind is ``pose``, ``twist``, ``wrench`` or ``wheel``.
    stamps : {"header", "receive"}
        Which time stamp to use where a message has a header.
    typestore : str, optional
        ``rosbags`` store name for bags without embedded definitions.

    Returns
    -------
    dict
        topic -> TopicData.

    Raises
    ------
    BagError
        A missing topic, a wrong message type, fewer than two messages, stamps that are not
        strictly increasing: the message names the bag, the topic and the message index.
    """
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise BagError(f"{bag}: reading ROS bags needs the rosbags package; install symslide[ros]") from None

    path = Path(bag)
    paths = _bag_paths(path)
    default = get_typestore(Stores(typestore) if typestore else
                            (Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.LATEST))
    out: dict[str, TopicData] = {}
    try:
        with AnyReader(paths, default_typestore=default) as reader:
            by_topic = {c.topic: c for c in reader.connections}
            for topic, (kind, allowed, *rest) in wanted.items():
                key = f" ({rest[1]})" if len(rest) > 1 else ""
                if topic not in by_topic:
                    raise BagError(f"{path}: topic {topic!r}{key} not in the bag; its topics: {sorted(by_topic)}")
                msgtype = by_topic[topic].msgtype
                if msgtype not in allowed:
                    raise BagError(f"{path}: topic {topic!r}{key} has message type {msgtype}, expected "
                                   f"{' or '.join(allowed)}")
            conns = [c for c in reader.connections if c.topic in wanted]
            raw: dict[str, tuple[list[int], list[dict]]] = {t: ([], []) for t in wanted}
            for conn, receive_ns, data in reader.messages(connections=conns):
                kind, _, fpath = wanted[conn.topic][:3]
                msg = reader.deserialize(data, conn.msgtype)
                st, vals = raw[conn.topic]
                st.append(_stamp_of(msg, receive_ns, stamps == "header"))
                vals.append(_extract(kind, msg, conn.topic, conn.msgtype, fpath))
    except AnyReaderError as exc:
        raise BagError(f"{path}: cannot read the bag: {exc}") from None
    except BagError as exc:
        msg = str(exc)
        raise BagError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
    for topic, (st, vals) in raw.items():
        msgtype = by_topic[topic].msgtype
        if len(st) < 2:
            raise BagError(f"{path}: topic {topic!r} has {len(st)} message(s); at least 2 are needed to resample")
        s = np.asarray(st, dtype=np.int64)
        bad = np.flatnonzero(np.diff(s) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise BagError(
                f"{path}: topic {topic!r}: {stamps} stamps not strictly increasing at message {i + 1} "
                f"(stamp {s[i] / 1e9:.9f} s after message {i} at {s[i - 1] / 1e9:.9f} s)")
        values = {k: np.asarray([v[k] for v in vals], dtype=float) for k in vals[0]}
        for k, arr in values.items():
            badrow = np.flatnonzero(~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1))
            if badrow.size:
                j = int(badrow[0])
                raise BagError(f"{path}: topic {topic!r}: message {j + 1} (stamp {s[j] / 1e9:.9f} s) "
                               f"has a non-finite value in {k}: {arr[j]!r}")
        out[topic] = TopicData(topic, msgtype, s, values)
    return out


# --- resampling -------------------------------------------------------------------------


def _check_gaps(td: TopicData, t0: int, t1: int, max_gap: float, where: str) -> None:
    s = td.stamps
    inside = (s[1:] > t0) & (s[:-1] < t1)
    gaps = np.diff(s) / 1e9
    bad = np.flatnonzero(inside & (gaps > max_gap))
    if bad.size:
        i = int(bad[0])
        raise BagError(f"{where}: topic {td.topic!r}: {gaps[i]:.3g} s without messages after message {i + 1} "
                       f"(stamp {s[i] / 1e9:.9f} s), more than time.max_gap = {max_gap} s")


def _resample(stamps: np.ndarray, values: np.ndarray, t_new: np.ndarray, how: str) -> np.ndarray:
    ts = (stamps - stamps[0]) / 1e9
    tn = (t_new - stamps[0]) / 1e9
    values = values.reshape(len(values), -1)
    if how == "previous":
        idx = np.clip(np.searchsorted(ts, tn, side="right") - 1, 0, len(ts) - 1)
        return values[idx]
    return np.column_stack([np.interp(tn, ts, values[:, j]) for j in range(values.shape[1])])


def _slerp(stamps: np.ndarray, quat_xyzw: np.ndarray, t_new: np.ndarray, where: str, topic: str):
    from scipy.spatial.transform import Rotation, Slerp

    norm = np.linalg.norm(quat_xyzw, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-2)
    if bad.size:
        i = int(bad[0])
        raise BagError(f"{where}: topic {topic!r}: message {i + 1} has an orientation quaternion of norm "
                       f"{norm[i]:.6g}, not a unit quaternion")
    ts = (stamps - stamps[0]) / 1e9
    return Slerp(ts, Rotation.from_quat(quat_xyzw))((t_new - stamps[0]) / 1e9)


def import_bag(bag: str | Path, mapping: str | Path | Mapping | TMapping[str, Any],
               out: str | Path | None = None) -> Log:
    """Convert a ROS 1 or ROS 2 bag to a symslide log.

    Parameters
    ----------
    bag : str or path
        ROS 1 ``.bag`` file or ROS 2 bag directory.
    mapping : str, path, Mapping or dict
        The import mapping (see the module docstring).
    out : str or path, optional
        Write the log here (``.csv`` or ``.parquet``, plus ``.meta.json``).

    Returns
    -------
    Log
        Validated by the log format's rules.

    Raises
    ------
    BagError
        Naming the bag, the topic or the mapping key.
    """
    m = mapping if isinstance(mapping, Mapping) else load_mapping(mapping)
    path = Path(bag)
    where = str(path)
    data = read_topics(path, _wanted_topics(m), m.stamps, m.typestore)
    t_ns = _time_base(m, data, where)
    cols, twist_how = _motion_columns(m, data, t_ns, where)
    cols.update(_wrench_columns(m, data, t_ns))
    cols.update(_reference_columns(m, data, t_ns))
    meta = dict(m.meta)
    meta["format"] = "symslide-log/1"
    meta["sample_rate_hz"] = m.rate_hz
    if not meta.get("description"):
        meta["description"] = f"imported from {path.name}"
    meta["ros"] = {
        "bag": str(path), "mapping": m.source, "t0_ns": int(t_ns[0]), "stamps": m.stamps, "twist": twist_how,
        "topics": {t: {"type": d.msgtype, "messages": int(len(d.stamps))} for t, d in data.items()},
    }
    try:
        log = Log(meta=meta, data=cols)
        if out is not None:
            write_log(log, Path(out))
    except LogError as exc:
        raise BagError(f"{where} -> {out or 'log'}: {exc}") from None
    return log


def _wanted_topics(m: Mapping) -> dict[str, tuple]:
    """Topic -> (kind, allowed types, field path, mapping key) of every topic the mapping reads."""
    wanted: dict[str, tuple] = {}

    def want(topic: str, kind: str, allowed: Sequence[str], declared: str | None, key: str,
             fpath: str | None = None) -> None:
        allowed = (declared,) if declared else tuple(allowed)
        if topic in wanted and wanted[topic][0] != kind:
            raise BagError(f"{m.source}: {key}: topic {topic!r} is mapped twice, as {wanted[topic][0]} and {kind}")
        wanted[topic] = (kind, allowed, fpath, key)

    want(m.pose_topic, "pose", POSE_TYPES, m.pose_type, "pose.topic")
    if m.twist_topic:
        want(m.twist_topic, "twist", TWIST_TYPES, m.twist_type, "twist.topic")
    for w in m.wrenches:
        want(w.topic, "wrench", WRENCH_TYPES, w.type, f"{w.prefix}.topic")
    if m.ref_topic:
        want(m.ref_topic, "pose", POSE_TYPES, m.ref_type, "ref.topic")
    if m.ref_force_topic:
        want(m.ref_force_topic, "wheel", WHEEL_TYPES, m.ref_force_type, "ref_force.topic", m.ref_force_field)
    for i, t in enumerate(m.wheel_topics):
        want(t, "wheel", WHEEL_TYPES, m.wheel_type, f"wheels.topics[{i}]", m.wheel_field)
    return wanted


def _time_base(m: Mapping, data: dict[str, TopicData], where: str) -> np.ndarray:
    """Return the log's sample times, ns: the overlap of all topics, then the mapping's start/end."""
    first = max(int(d.stamps[0]) for d in data.values())
    last = min(int(d.stamps[-1]) for d in data.values())
    if last <= first:
        spans = {t: (d.stamps[0] / 1e9, d.stamps[-1] / 1e9) for t, d in data.items()}
        raise BagError(f"{where}: the topics do not overlap in time: {spans}")
    t_start = first + int(round((m.start or 0.0) * 1e9))
    t_end = last if m.end is None else min(last, first + int(round(m.end * 1e9)))
    if t_end <= t_start:
        raise BagError(f"{m.source}: time.start/end: no samples between {t_start} and {t_end} ns "
                       f"(the topics overlap for {(last - first) / 1e9:.6g} s)")
    step = 1e9 / m.rate_hz
    n = int(math.floor((t_end - t_start) / step + 1e-9)) + 1
    if n < 2:
        raise BagError(f"{m.source}: time.rate_hz: {m.rate_hz} Hz gives fewer than 2 samples in "
                       f"{(t_end - t_start) / 1e9:.6g} s")
    t_ns = t_start + np.round(np.arange(n) * step).astype(np.int64)
    for d in data.values():
        _check_gaps(d, t_start, t_end, m.max_gap, where)
    return t_ns


def _twist_mode(m: Mapping, pose: TopicData) -> str:
    """Return the mapping's ``pose.twist``, with ``auto`` resolved by the pose topic's type."""
    twist_mode = m.twist_mode
    if twist_mode == "auto":
        twist_mode = "message" if pose.msgtype == "nav_msgs/msg/Odometry" else "differentiate"
    if twist_mode == "message" and pose.msgtype != "nav_msgs/msg/Odometry":
        raise BagError(f"{m.source}: pose.twist: 'message' needs nav_msgs/Odometry, topic {m.pose_topic!r} "
                       f"is {pose.msgtype}; use 'differentiate' or a [twist] topic")
    return twist_mode


def _motion_columns(m: Mapping, data: dict[str, TopicData], t_ns: np.ndarray,
                    where: str) -> tuple[dict[str, np.ndarray], str]:
    """Return the columns t, pos, quat, vel and omega of B, and how the twist was obtained."""
    from scipy.spatial.transform import Rotation

    pose = data[m.pose_topic]
    twist_mode = _twist_mode(m, pose)
    # Pose -> B.
    R_WS = Rotation.from_matrix(m.R_W_src) * _slerp(pose.stamps, pose.values["quat"], t_ns, where, m.pose_topic)
    R_WS_m = R_WS.as_matrix()
    p_S = _resample(pose.stamps, pose.values["pos"] * m.length_scale, t_ns, "linear") @ m.R_W_src.T
    R_WB = R_WS * Rotation.from_matrix(m.R_SB)
    quat = R_WB.as_quat()[:, [3, 0, 1, 2]]
    quat *= np.where(quat[:, :1] < 0, -1.0, 1.0)  # w >= 0: one of the two equal quaternions
    c_W = R_WS_m @ m.com
    pos = p_S + c_W
    v_S, w_S, twist_how = _source_twist(m, data, twist_mode, t_ns, R_WS, p_S)
    vel = v_S + np.einsum("tij,tj->ti", R_WS_m, np.cross(w_S, m.com))
    omega = w_S @ m.R_SB  # R_SB^T w_S, row-wise

    cols: dict[str, np.ndarray] = {"t": (t_ns - t_ns[0]) / 1e9}
    for name, arr in (("pos", pos), ("vel", vel), ("omega", omega)):
        for j, a in enumerate("xyz"):
            cols[f"{name}_{a}"] = arr[:, j]
    for j, a in enumerate("wxyz"):
        cols[f"quat_{a}"] = quat[:, j]
    return cols, twist_how


def _source_twist(m: Mapping, data: dict[str, TopicData], twist_mode: str, t_ns: np.ndarray, R_WS: Any,
                  p_S: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """Return the source frame's velocity in W and angular velocity in S, and how they were obtained."""
    R_WS_m = R_WS.as_matrix()
    if twist_mode == "differentiate":
        ts = (t_ns - t_ns[0]) / 1e9
        v_S = np.gradient(p_S, ts, axis=0)
        dR = (R_WS[1:] * R_WS[:-1].inv()).as_rotvec() / np.diff(ts)[:, None]  # omega in W, mid-steps
        w_W = np.vstack([dR[:1], 0.5 * (dR[1:] + dR[:-1]), dR[-1:]])
        w_S = np.einsum("tji,tj->ti", R_WS_m, w_W)
        return v_S, w_S, "finite differences of the resampled pose"
    if twist_mode == "message":
        src, frame, ls, ang = data[m.pose_topic], m.twist_frame, m.length_scale, 1.0
        twist_how = f"{m.pose_topic} twist ({frame} frame)"
    else:  # "topic": load_mapping required a [twist] table
        assert m.twist_topic is not None
        src, frame = data[m.twist_topic], m.twist_topic_frame
        ls, ang = m.twist_length_scale, m.twist_angle_scale
        twist_how = f"{m.twist_topic} ({frame} frame)"
    lin = _resample(src.stamps, src.values["lin"] * ls, t_ns, "linear")
    angv = _resample(src.stamps, src.values["ang"] * ang, t_ns, "linear")
    if frame == "body":
        return np.einsum("tij,tj->ti", R_WS_m, lin), angv, twist_how
    return lin @ m.R_W_src.T, np.einsum("tji,tj->ti", R_WS_m, angv @ m.R_W_src.T), twist_how


def _wrench_columns(m: Mapping, data: dict[str, TopicData], t_ns: np.ndarray) -> dict[str, np.ndarray]:
    """Return the wrench columns in B, about the log's point, and the wheels' normal forces."""
    cols: dict[str, np.ndarray] = {}
    h_ft = float(m.meta["geometry"].get("ft_offset", 0.12))
    for w in m.wrenches:
        d = data[w.topic]
        f = _resample(d.stamps, d.values["force"] * w.force_scale, t_ns, w.interpolation)
        tq = _resample(d.stamps, d.values["torque"] * w.torque_scale, t_ns, w.interpolation)
        R_BM = m.R_SB.T if w.axes is None else w.axes
        f_B, t_B = f @ R_BM.T, tq @ R_BM.T
        target = np.array([0.0, 0.0, h_ft]) if w.prefix == "ft" else np.zeros(3)
        if w.point is not None:
            t_B = t_B + np.cross(w.point - target, f_B)
        for j, a in enumerate(("fx", "fy", "fz")):
            cols[f"{w.prefix}_{a}"] = f_B[:, j]
        for j, a in enumerate(("tx", "ty", "tz")):
            cols[f"{w.prefix}_{a}"] = t_B[:, j]
    for i, topic in enumerate(m.wheel_topics, start=1):
        d = data[topic]
        cols[f"fn_{i}"] = _resample(d.stamps, d.values["value"] * m.wheel_scale, t_ns, m.wheel_interpolation)[:, 0]
    return cols


def _reference_columns(m: Mapping, data: dict[str, TopicData], t_ns: np.ndarray) -> dict[str, np.ndarray]:
    """Return the reference columns: position (velocity and acceleration by differences) and push force."""
    cols: dict[str, np.ndarray] = {}
    if m.ref_topic:
        # Position reference in W; velocity and acceleration by differences of the resampled
        # position (a setpoint's own twist is often absent or in another frame).
        d = data[m.ref_topic]
        ref = _resample(d.stamps, d.values["pos"] * m.ref_length_scale, t_ns, "linear") @ m.R_W_src.T
        ts = (t_ns - t_ns[0]) / 1e9
        ref_v = np.gradient(ref, ts, axis=0)
        ref_a = np.gradient(ref_v, ts, axis=0)
        for j, a in enumerate("xyz"):
            cols[f"ref_{a}"], cols[f"ref_v{a}"], cols[f"ref_a{a}"] = ref[:, j], ref_v[:, j], ref_a[:, j]
    if m.ref_force_topic:
        d = data[m.ref_force_topic]
        cols["ref_fz"] = _resample(d.stamps, d.values["value"] * m.ref_force_scale, t_ns,
                                   m.ref_force_interpolation)[:, 0]
    return cols


# --- writing a log as a bag -------------------------------------------------------------

_EXPORT_TOPICS = {"pose": "/symslide/odometry", "cmd": "/symslide/wrench_command",
                  "est": "/symslide/wrench_estimate", "ft": "/symslide/ft_sensor"}


def _wheel_topic(i: int) -> str:
    return f"/symslide/wheel_{i}/normal_force"


def default_mapping(log: Log) -> dict[str, Any]:
    """Return the mapping (as dicts) that imports a bag written by :func:`export_bag` of ``log``.

    Parameters
    ----------
    log : Log
        The log the bag is written from: its metadata (mass, inertia, geometry, controller, surface)
        goes into the mapping's ``[meta]``, its channels decide which topics are mapped.

    Returns
    -------
    dict
        Parsed-TOML form, for :func:`load_mapping` or :func:`import_bag`.
    """
    meta = {k: log.meta[k] for k in ("source", "description", "mass", "inertia", "gravity") if k in log.meta}
    for k in ("controller", "surface"):
        if k in log.meta:
            meta[k] = log.meta[k]
    meta["geometry"] = {"preset": "3-wheel", **log.meta["geometry"]}
    raw: dict[str, Any] = {
        "time": {"rate_hz": float(log.meta["sample_rate_hz"])},
        "frames": {"com": [0.0, 0.0, 0.0]},
        "meta": meta,
        "pose": {"topic": _EXPORT_TOPICS["pose"], "twist": "message"},
        "cmd": {"topic": _EXPORT_TOPICS["cmd"], "frame": "body", "interpolation": "linear"},
    }
    for prefix in ("est", "ft"):
        if log.has(*[f"{prefix}_{a}" for a in ("fx", "fy", "fz", "tx", "ty", "tz")]):
            raw[prefix] = {"topic": _EXPORT_TOPICS[prefix], "frame": "body"}
    if log.has(*[f"fn_{i}" for i in range(1, log.n_wheels + 1)]):
        raw["wheels"] = {"topics": [_wheel_topic(i) for i in range(1, log.n_wheels + 1)]}
    return raw


def export_bag(log: Log, bag: str | Path, version: int = 2, start_ns: int = 1_700_000_000_000_000_000) -> Path:
    """Write a log as a ROS bag.

    nav_msgs/Odometry (pose, twist in B), WrenchStamped for the commanded, estimated and FT
    wrenches (axes of B), std_msgs/Float64 per wheel.

    Parameters
    ----------
    log : Log
    bag : str or path
        ROS 1: a ``.bag`` file; ROS 2: a directory (must not exist).
    version : {1, 2}
    start_ns : int
        Absolute stamp of the log's first sample.

    Returns
    -------
    pathlib.Path
    """
    from rosbags.typesys import Stores, get_typestore

    if version not in (1, 2):
        raise BagError(f"export_bag: version must be 1 or 2, got {version!r}")
    path = Path(bag)
    if path.exists():
        raise BagError(f"{path}: exists already, not overwriting")
    ts = get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    V3, Quat, Pt = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Point"]
    Pose, PoseCov = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/PoseWithCovariance"]
    Twist, TwistCov = T["geometry_msgs/msg/Twist"], T["geometry_msgs/msg/TwistWithCovariance"]
    Odom, Wrench = T["nav_msgs/msg/Odometry"], T["geometry_msgs/msg/Wrench"]
    WrenchSt = T["geometry_msgs/msg/WrenchStamped"]
    F64 = T["std_msgs/msg/Float64"]

    def header(ns: int, frame: str):
        stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        return Header(seq=0, stamp=stamp, frame_id=frame) if version == 1 else Header(stamp=stamp, frame_id=frame)

    stamps = start_ns + np.round(log.t * 1e9).astype(np.int64)
    R = log.rotation()
    v_B = np.einsum("tji,tj->ti", R, log.velocity())
    pos, q, w = log.position(), log.quaternion(), log.omega()
    cov = np.zeros(36)
    serialize = ts.serialize_ros1 if version == 1 else ts.serialize_cdr

    writer: Any
    if version == 1:
        from rosbags.rosbag1 import Writer as Ros1Writer

        writer = Ros1Writer(path)
    else:
        from rosbags.rosbag2 import Writer as Ros2Writer

        writer = Ros2Writer(path, version=Ros2Writer.VERSION_LATEST)
    with writer:
        conn = {"pose": writer.add_connection(_EXPORT_TOPICS["pose"], Odom.__msgtype__, typestore=ts)}
        wrenches = {"cmd": np.column_stack([log.cmd_force(), log.cmd_torque()])}
        for prefix in ("est", "ft"):
            names = [f"{prefix}_{a}" for a in ("fx", "fy", "fz", "tx", "ty", "tz")]
            if log.has(*names):
                wrenches[prefix] = np.column_stack([log.data[c] for c in names])
        for prefix in wrenches:
            conn[prefix] = writer.add_connection(_EXPORT_TOPICS[prefix], WrenchSt.__msgtype__, typestore=ts)
        fn = log.normal_forces() if log.has(*[f"fn_{i}" for i in range(1, log.n_wheels + 1)]) else None
        if fn is not None:
            for i in range(1, log.n_wheels + 1):
                conn[f"fn_{i}"] = writer.add_connection(_wheel_topic(i), F64.__msgtype__, typestore=ts)
        for k, ns in enumerate(stamps.tolist()):
            odom = Odom(
                header=header(ns, "world"), child_frame_id="body",
                pose=PoseCov(pose=Pose(position=Pt(x=pos[k, 0], y=pos[k, 1], z=pos[k, 2]),
                                       orientation=Quat(x=q[k, 1], y=q[k, 2], z=q[k, 3], w=q[k, 0])),
                             covariance=cov),
                twist=TwistCov(twist=Twist(linear=V3(x=v_B[k, 0], y=v_B[k, 1], z=v_B[k, 2]),
                                           angular=V3(x=w[k, 0], y=w[k, 1], z=w[k, 2])), covariance=cov))
            writer.write(conn["pose"], ns, serialize(odom, Odom.__msgtype__))
            for prefix, arr in wrenches.items():
                msg = WrenchSt(header=header(ns, "body"),
                               wrench=Wrench(force=V3(x=arr[k, 0], y=arr[k, 1], z=arr[k, 2]),
                                             torque=V3(x=arr[k, 3], y=arr[k, 4], z=arr[k, 5])))
                writer.write(conn[prefix], ns, serialize(msg, WrenchSt.__msgtype__))
            if fn is not None:
                for i in range(log.n_wheels):
                    writer.write(conn[f"fn_{i + 1}"], ns, serialize(F64(data=float(fn[k, i])), F64.__msgtype__))
    return path
