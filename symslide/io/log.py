"""Reading, writing and validating logs in the symslide log format, version 1."""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from symslide.geometry import EndEffector, GeometryError

from ..errors import InputError
from ..output import atomic_write, atomic_write_text, dumps_strict, strict_json
from ..plausibility import check_platform

__all__ = [
    "FORMAT",
    "REQUIRED_COLUMNS",
    "OPTIONAL_COLUMN_PATTERNS",
    "WHEEL_COLUMN_PREFIXES",
    "QUATERNION_TOLERANCE",
    "LogError",
    "Log",
    "optional_columns",
    "read_log",
    "write_log",
]

FORMAT = "symslide-log/1"

REQUIRED_COLUMNS: tuple[str, ...] = (
    "t",
    "pos_x", "pos_y", "pos_z",
    "quat_w", "quat_x", "quat_y", "quat_z",
    "vel_x", "vel_y", "vel_z",
    "omega_x", "omega_y", "omega_z",
    "cmd_fx", "cmd_fy", "cmd_fz",
    "cmd_tx", "cmd_ty", "cmd_tz",
)

_WRENCH_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")

#: Optional columns in spec order; ``{i}`` stands for a wheel number 1..N.
OPTIONAL_COLUMN_PATTERNS: tuple[str, ...] = (
    *(f"est_{a}" for a in _WRENCH_AXES),
    *(f"ft_{a}" for a in _WRENCH_AXES),
    "fn_{i}",
    "ref_x", "ref_y", "ref_z",
    "ref_vx", "ref_vy", "ref_vz",
    "ref_ax", "ref_ay", "ref_az",
    "ref_fz",
    "contact_mask",
    "true_fn_{i}",
    "true_gap_{i}",
)

#: Families of per-wheel columns, ``PREFIX_1`` .. ``PREFIX_N``.
WHEEL_COLUMN_PREFIXES: tuple[str, ...] = ("fn", "true_fn", "true_gap")

#: Largest accepted | |q| - 1 | for the attitude quaternion.
QUATERNION_TOLERANCE = 1e-3

_QUAT = ("quat_w", "quat_x", "quat_y", "quat_z")
_META_KEY = "symslide"  # Parquet key-value metadata key
_IN_MEMORY = "<in-memory log>"


class LogError(InputError):
    """A log (table or metadata) is invalid or unreadable; the message names file, row, column."""


def optional_columns(n_wheels: int) -> tuple[str, ...]:
    """Return the optional column names for an ``n_wheels`` log, in spec order.

    Parameters
    ----------
    n_wheels : int
        Number of wheels N; ``{i}`` patterns expand to 1..N.

    Returns
    -------
    tuple of str
    """
    names: list[str] = []
    for pattern in OPTIONAL_COLUMN_PATTERNS:
        if "{i}" in pattern:
            names.extend(pattern.format(i=i) for i in range(1, n_wheels + 1))
        else:
            names.append(pattern)
    return tuple(names)


# --- metadata validation ----------------------------------------------------------------


def _is_number(value: Any) -> bool:
    # JSON true/false are bools, which Python would otherwise accept as 1/0.
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _positive(meta: Mapping[str, Any], key: str, where: str) -> float:
    if key not in meta:
        raise LogError(f"{where}: {key}: missing")
    value = meta[key]
    if not _is_number(value):
        raise LogError(f"{where}: {key}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise LogError(f"{where}: {key}: must be finite, got {value!r}")
    if value <= 0:
        raise LogError(f"{where}: {key}: must be > 0, got {value!r}")
    return float(value)


def _array(value: Any, shape: tuple[int, ...], key: str, where: str) -> np.ndarray:
    """Nested JSON lists of finite numbers with the given shape, as a float array."""

    def flat(v: Any, depth: int) -> Iterable[Any]:
        if depth == len(shape):
            yield v
            return
        if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Sequence):
            raise LogError(f"{where}: {key}: expected a {'x'.join(map(str, shape))} array, got {value!r}")
        if len(v) != shape[depth]:
            raise LogError(f"{where}: {key}: expected a {'x'.join(map(str, shape))} array, got {value!r}")
        for item in v:
            yield from flat(item, depth + 1)

    items = list(flat(value, 0))
    for item in items:
        if not _is_number(item) or not math.isfinite(item):
            raise LogError(f"{where}: {key}: expected finite numbers, got {item!r} in {value!r}")
    return np.array(items, dtype=np.float64).reshape(shape)


def _check_inertia(meta: Mapping[str, Any], where: str) -> None:
    if "inertia" not in meta:
        raise LogError(f"{where}: inertia: missing")
    inertia = _array(meta["inertia"], (3, 3), "inertia", where)
    scale = float(np.abs(inertia).max())
    asym = np.abs(inertia - inertia.T)
    if asym.max() > 1e-9 * scale:
        i, j = np.unravel_index(int(asym.argmax()), asym.shape)
        raise LogError(
            f"{where}: inertia: must be symmetric, got [{i}][{j}] = {inertia[i, j]!r} "
            f"but [{j}][{i}] = {inertia[j, i]!r}"
        )
    eig = np.linalg.eigvalsh(inertia)
    if eig.min() <= 0:
        raise LogError(f"{where}: inertia: must be positive definite, eigenvalues {eig.tolist()}")


def _check_geometry(meta: Mapping[str, Any], where: str) -> EndEffector:
    if "geometry" not in meta:
        raise LogError(f"{where}: geometry: missing")
    block = meta["geometry"]
    # from_meta would accept 3.5 or "3" through int(); the format wants an integer.
    if isinstance(block, Mapping) and "n_wheels" in block:
        n = block["n_wheels"]
        if not isinstance(n, int) or isinstance(n, bool):
            raise LogError(f"{where}: geometry.n_wheels: expected an integer, got {n!r}")
    try:
        return EndEffector.from_meta(block, where="geometry")
    except (GeometryError, TypeError, ValueError) as exc:
        raise LogError(f"{where}: {exc}") from None


def _check_controller(meta: Mapping[str, Any], where: str) -> None:
    ctrl = meta.get("controller")
    if ctrl is None:
        return
    if not isinstance(ctrl, Mapping):
        raise LogError(f"{where}: controller: expected an object, got {ctrl!r}")
    if "name" in ctrl and not isinstance(ctrl["name"], str):
        raise LogError(f"{where}: controller.name: expected a string, got {ctrl['name']!r}")
    if "rate_hz" in ctrl:
        _positive(ctrl, "rate_hz", f"{where}: controller")
    if "params" in ctrl and not isinstance(ctrl["params"], Mapping):
        raise LogError(f"{where}: controller.params: expected an object, got {ctrl['params']!r}")


def _check_surface(meta: Mapping[str, Any], where: str) -> None:
    surface = meta.get("surface")
    if surface is None:  # unknown, as in a real experiment
        return
    if not isinstance(surface, Mapping):
        raise LogError(f"{where}: surface: expected an object, got {surface!r}")
    for key in ("point", "normal"):
        if key not in surface:
            raise LogError(f"{where}: surface.{key}: missing")
    _array(surface["point"], (3,), "surface.point", where)
    normal = _array(surface["normal"], (3,), "surface.normal", where)
    if np.linalg.norm(normal) <= 1e-12:
        raise LogError(f"{where}: surface.normal: must have non-zero length, got {surface['normal']!r}")


def _check_meta(meta: Any, where: str) -> EndEffector:
    """Validate a parsed meta.json; return the end-effector its geometry block describes."""
    if not isinstance(meta, Mapping):
        raise LogError(f"{where}: expected a JSON object, got {type(meta).__name__}")
    if "format" not in meta:
        raise LogError(f"{where}: format: missing (expected {FORMAT!r})")
    if meta["format"] != FORMAT:
        raise LogError(f"{where}: format: expected {FORMAT!r}, got {meta['format']!r}")
    for key in ("source", "description"):
        if key in meta and not isinstance(meta[key], str):
            raise LogError(f"{where}: {key}: expected a string, got {meta[key]!r}")
    _positive(meta, "sample_rate_hz", where)
    geometry = _check_geometry(meta, where)
    _positive(meta, "mass", where)
    _check_inertia(meta, where)
    _positive(meta, "gravity", where)
    _check_controller(meta, where)
    _check_surface(meta, where)
    _check_run(meta, where)
    return geometry


#: Values of the optional metadata ``run.status`` (written by symslide's simulator).
RUN_STATUSES = ("completed", "diverged")


def _check_run(meta: Mapping[str, Any], where: str) -> None:
    """Check the optional ``run``: how the simulation that wrote the log ended.

    ``{"status": "completed"}``, or ``{"status": "diverged", "t": ..., "reason": ...}`` when it
    ended early (non-finite state, solver failure): the rows stop there and are no outcome.
    """
    run = meta.get("run")
    if run is None:
        return
    if not isinstance(run, Mapping):
        raise LogError(f"{where}: run: expected an object, got {run!r}")
    if run.get("status") not in RUN_STATUSES:
        raise LogError(f"{where}: run.status: expected one of {list(RUN_STATUSES)}, got {run.get('status')!r}")
    if "t" in run and not (_is_number(run["t"]) and math.isfinite(run["t"])):
        raise LogError(f"{where}: run.t: expected a finite number, got {run['t']!r}")
    if "reason" in run and not isinstance(run["reason"], str):
        raise LogError(f"{where}: run.reason: expected a string, got {run['reason']!r}")


def _normalize_meta(meta: Any, where: str) -> Any:
    """Return a deep copy of ``meta`` made of plain JSON types (strict JSON: no NaN/inf).

    Metadata built in code often carries numpy arrays or scalars; they become lists and
    numbers (:func:`symslide.output.strict_json`, the writer's own conversion).
    """
    try:
        plain, non_finite = strict_json(meta)
    except TypeError as exc:
        raise LogError(f"{where}: not valid JSON metadata: {exc}") from None
    if non_finite:
        raise LogError(f"{where}: not valid JSON metadata: {non_finite[0]}: a non-finite number "
                       "(JSON has no NaN or infinity)")
    return plain  # not an object: _check_meta says so


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def _parse_meta_json(text: str, where: str) -> Any:
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise LogError(f"{where}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except ValueError as exc:
        raise LogError(f"{where}: invalid JSON: {exc}") from None


# --- table validation -------------------------------------------------------------------


def _check_names(names: Sequence[str], n_wheels: int, where: str) -> None:
    """Column-level rules: names, duplicates, required columns, wheel columns vs geometry."""
    seen: set[str] = set()
    for j, name in enumerate(names, start=1):
        if not isinstance(name, str) or not name:
            hint = " (an index column? the format has none)" if j == 1 else ""
            raise LogError(f"{where}: column {j} has an empty or non-string name {name!r}{hint}")
        if name in seen:
            raise LogError(f"{where}: column {name!r} appears more than once")
        seen.add(name)
    missing = [c for c in REQUIRED_COLUMNS if c not in seen]
    if missing:
        raise LogError(f"{where}: missing required column(s) {', '.join(missing)}; present: {list(names)}")
    for prefix in WHEEL_COLUMN_PREFIXES:
        _check_wheel_family(prefix, names, n_wheels, where)


def _check_wheel_family(prefix: str, names: Sequence[str], n_wheels: int, where: str) -> None:
    pattern = re.compile(rf"{re.escape(prefix)}_(\d+)")
    found = [name for name in names if pattern.fullmatch(name)]
    if not found:
        return
    expected = [f"{prefix}_{i}" for i in range(1, n_wheels + 1)]
    for name in found:
        if name not in expected:
            raise LogError(
                f"{where}: column {name!r} does not fit geometry.n_wheels = {n_wheels} "
                f"(expected {expected[0]} .. {expected[-1]})"
            )
    for name in expected:
        if name not in found:
            raise LogError(
                f"{where}: column {name!r} missing while {found} are present "
                f"(geometry.n_wheels = {n_wheels} needs all of {expected})"
            )


def _ordered(names: Iterable[str], n_wheels: int) -> list[str]:
    """Return required columns in spec order, then optional ones, then extras in their own order."""
    names = list(names)
    known = REQUIRED_COLUMNS + optional_columns(n_wheels)
    present = set(names)
    return [c for c in known if c in present] + [c for c in names if c not in set(known)]


def _coerce_columns(data: Any, where: str) -> dict[str, np.ndarray]:
    if not hasattr(data, "items"):
        raise LogError(
            f"{where}: data: expected a mapping of column name to array, got {type(data).__name__}"
        )
    out: dict[str, np.ndarray] = {}
    length = None
    for name, values in data.items():
        arr = np.asarray(values)
        if arr.ndim != 1:
            raise LogError(f"{where}: column {name!r}: expected a 1-D array, got shape {arr.shape}")
        if arr.dtype.kind not in "biuf":
            raise LogError(f"{where}: column {name!r}: not numeric (dtype {arr.dtype})")
        if length is None:
            length = len(arr)
        elif len(arr) != length:
            raise LogError(f"{where}: column {name!r} has {len(arr)} rows, other columns have {length}")
        # Copy, so that the Log owns arrays nobody else can invalidate.
        as_int = name == "contact_mask" and arr.dtype.kind in "iu"
        out[name] = np.array(arr, dtype=np.int64 if as_int else np.float64)
    return out


def _row(data: Mapping[str, np.ndarray], index: int) -> str:
    """``row R (t=...)`` for a 0-based index; t only where it is readable."""
    t = data.get("t")
    if t is not None and index < len(t) and np.isfinite(t[index]):
        return f"row {index + 1} (t={float(t[index])!r})"
    return f"row {index + 1}"


def _check_finite(data: Mapping[str, np.ndarray], where: str) -> None:
    first: tuple[int, str] | None = None
    for name, arr in data.items():  # canonical order, so ties go to the leftmost column
        if arr.dtype.kind != "f":
            continue
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size and (first is None or bad[0] < first[0]):
            first = (int(bad[0]), name)
    if first is not None:
        i, name = first
        value = float(data[name][i])
        raise LogError(f"{where}: {_row(data, i)}, column {name!r}: value is not finite ({value!r})")


def _check_time(data: Mapping[str, np.ndarray], where: str) -> None:
    t = data["t"]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise LogError(
            f"{where}: {_row(data, i)}, column 't': not strictly increasing "
            f"(row {i} has t={float(t[i - 1])!r})"
        )


def _check_quaternion(data: Mapping[str, np.ndarray], where: str) -> None:
    norm = np.sqrt(sum(data[c] ** 2 for c in _QUAT))
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_TOLERANCE)
    if bad.size:
        i = int(bad[0])
        raise LogError(
            f"{where}: {_row(data, i)}, columns {', '.join(_QUAT)}: quaternion norm {float(norm[i])!r} "
            f"is not 1 (tolerance {QUATERNION_TOLERANCE})"
        )


def _check_contact_mask(data: dict[str, np.ndarray], n_wheels: int, where: str) -> None:
    if "contact_mask" not in data:
        return
    mask = data["contact_mask"]
    bad = np.flatnonzero((mask != np.round(mask)) | (mask < 0) | (mask >= 2**n_wheels))
    if bad.size:
        i = int(bad[0])
        raise LogError(
            f"{where}: {_row(data, i)}, column 'contact_mask': expected an integer in "
            f"[0, {2**n_wheels - 1}] (one bit per wheel), got {float(mask[i])!r}"
        )
    data["contact_mask"] = mask.astype(np.int64)


def _check_data(data: Any, n_wheels: int, where: str) -> dict[str, np.ndarray]:
    """Validate the table; return its columns as fresh arrays in canonical order."""
    columns = _coerce_columns(data, where)
    _check_names(list(columns), n_wheels, where)
    columns = {name: columns[name] for name in _ordered(columns, n_wheels)}
    if len(columns["t"]) == 0:
        raise LogError(f"{where}: no data rows")
    _check_finite(columns, where)
    _check_time(columns, where)
    _check_quaternion(columns, where)
    _check_contact_mask(columns, n_wheels, where)
    return columns


# --- the Log ----------------------------------------------------------------------------


def _sidecar(table: Path) -> Path:
    stem = table.name[: -len(table.suffix)] if table.suffix else table.name
    return table.with_name(stem + ".meta.json")


@dataclass(eq=False, repr=False)
class Log:
    """One flight: a validated table of samples and its metadata.

    Constructing a Log validates it (the rules of ``read_log``), so every Log is well formed.

    Parameters
    ----------
    meta : dict
        The parsed ``meta.json``.
    data : dict of str to numpy.ndarray
        Columns, float64 (``contact_mask`` int64), in canonical order after construction.
    path : pathlib.Path or None
        The table file the log was read from, if any.
    """

    meta: dict
    data: dict[str, np.ndarray]
    path: Path | None = None

    def __post_init__(self) -> None:
        if self.path is not None:
            self.path = Path(self.path)
        where = str(self.path) if self.path is not None else _IN_MEMORY
        meta_where = str(_sidecar(self.path)) if self.path is not None else f"{_IN_MEMORY} meta"
        self.meta = _normalize_meta(self.meta, meta_where)
        self._geometry = _check_meta(self.meta, meta_where)
        self.data = _check_data(self.data, self._geometry.n_wheels, where)

    def __repr__(self) -> str:
        return f"Log(path={self.path!r}, n_samples={self.n_samples}, columns={len(self.data)})"

    # --- columns ------------------------------------------------------------------------
    @property
    def where(self) -> str:
        """Where the log came from, for messages: its table file's path, or ``<in-memory log>``.

        Errors about a log (a missing column, an empty slice, a log the discrepancy workflow
        cannot use) start with it, so that a failure names the file.
        """
        return str(self.path) if self.path is not None else _IN_MEMORY

    @property
    def t(self) -> np.ndarray:
        """Sample times, s."""
        return self.data["t"]

    @property
    def n_samples(self) -> int:
        """The number of samples."""
        return len(self.data["t"])

    def __len__(self) -> int:
        return self.n_samples

    @property
    def columns(self) -> list[str]:
        """Column names in canonical order (required, optional, extras)."""
        return list(self.data)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.data[name]
        except KeyError:
            raise KeyError(f"{self.where}: no column {name!r}; present: {self.columns}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.data

    def has(self, *names: str) -> bool:
        """Whether every one of ``names`` is a column of this log."""
        return all(name in self.data for name in names)

    def require(self, *columns: str, analysis: str = "this analysis") -> None:
        """Raise LogError naming ``analysis`` and whichever of ``columns`` are missing.

        Parameters
        ----------
        *columns : str
            Columns the analysis reads.
        analysis : str
            What needs them, for the message (e.g. ``"uncertainty identification"``).
        """
        missing = [c for c in columns if c not in self.data]
        if missing:
            raise LogError(
                f"{self.where}: {analysis} needs column(s) {', '.join(missing)}, "
                f"which this log does not have"
            )

    def _stack(self, names: Sequence[str], analysis: str) -> np.ndarray:
        self.require(*names, analysis=analysis)
        return np.column_stack([self.data[n] for n in names]).astype(np.float64, copy=False)

    # --- metadata -----------------------------------------------------------------------
    @property
    def geometry(self) -> EndEffector:
        """The end-effector of the metadata's geometry block."""
        return self._geometry

    @property
    def n_wheels(self) -> int:
        """The number of wheels."""
        return self._geometry.n_wheels

    @property
    def mass(self) -> float:
        """The vehicle's mass from the metadata, kg."""
        return float(self.meta["mass"])

    @property
    def gravity(self) -> float:
        """The gravity of the metadata, m/s^2."""
        return float(self.meta["gravity"])

    @property
    def inertia(self) -> np.ndarray:
        """(3, 3) inertia about the nominal CoM in B, kg m^2."""
        return np.array(self.meta["inertia"], dtype=np.float64)

    # --- state and commands -------------------------------------------------------------
    def position(self) -> np.ndarray:
        """(T, 3) position of the nominal CoM in W."""
        return self._stack(("pos_x", "pos_y", "pos_z"), "position")

    def quaternion(self) -> np.ndarray:
        """(T, 4) attitude quaternion (w, x, y, z) rotating B into W, as logged."""
        return self._stack(_QUAT, "attitude")

    def rotation(self) -> np.ndarray:
        """(T, 3, 3) rotation matrices B -> W (``v_W = R @ v_B``).

        The quaternions are normalised first: the format allows |q| within 1e-3 of 1, and the
        matrices should be orthonormal regardless.
        """
        from .. import model

        q = self.quaternion()
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        # The derived kinematics (one source for the quaternion-to-rotation map), vectorized.
        return model.numpy_module("spatial").kinematics_spatial(q, np.zeros((len(q), 6)))[2]

    def velocity(self) -> np.ndarray:
        """(T, 3) linear velocity of the nominal CoM in W."""
        return self._stack(("vel_x", "vel_y", "vel_z"), "velocity")

    def omega(self) -> np.ndarray:
        """(T, 3) angular velocity in B."""
        return self._stack(("omega_x", "omega_y", "omega_z"), "angular velocity")

    def cmd_force(self) -> np.ndarray:
        """(T, 3) commanded actuation force in B (gravity compensation included)."""
        return self._stack(("cmd_fx", "cmd_fy", "cmd_fz"), "commanded force")

    def cmd_torque(self) -> np.ndarray:
        """(T, 3) commanded actuation torque about the nominal CoM in B."""
        return self._stack(("cmd_tx", "cmd_ty", "cmd_tz"), "commanded torque")

    def wrench(self, prefix: str) -> np.ndarray:
        """(T, 6) wrench (fx, fy, fz, tx, ty, tz) from the ``est_*`` or ``ft_*`` columns.

        Parameters
        ----------
        prefix : {"est", "ft"}
            ``est``: low-level external-wrench estimate at the nominal CoM; ``ft``: FT-sensor
            reading at (0, 0, h_ft) in B.
        """
        labels = {"est": "the estimated external wrench", "ft": "the force-torque sensor wrench"}
        if prefix not in labels:
            raise ValueError(f"wrench: prefix must be 'est' or 'ft', got {prefix!r}")
        return self._stack([f"{prefix}_{a}" for a in _WRENCH_AXES], labels[prefix])

    def normal_forces(self, true: bool = False) -> np.ndarray:
        """(T, N) wheel normal forces: measured ``fn_i``, or ground truth ``true_fn_i``."""
        prefix, what = ("true_fn", "ground-truth normal forces") if true else ("fn", "measured normal forces")
        return self._stack([f"{prefix}_{i}" for i in range(1, self.n_wheels + 1)], what)

    def gaps(self) -> np.ndarray:
        """(T, N) ground-truth wheel-to-surface gaps ``true_gap_i``, m."""
        names = [f"true_gap_{i}" for i in range(1, self.n_wheels + 1)]
        return self._stack(names, "ground-truth wheel gaps")

    # --- selection ----------------------------------------------------------------------
    def slice(self, t0: float | None = None, t1: float | None = None) -> "Log":
        """Return a new Log with the samples ``t0 <= t <= t1`` (either bound may be None).

        The result has ``path=None``: it no longer matches a file.
        """
        keep = np.ones(self.n_samples, dtype=bool)
        if t0 is not None:
            keep &= self.t >= t0
        if t1 is not None:
            keep &= self.t <= t1
        if not keep.any():
            raise LogError(
                f"{self.where}: slice({t0}, {t1}): no samples in that range; the log spans "
                f"t = {float(self.t[0])!r} .. {float(self.t[-1])!r}"
            )
        data = {name: arr[keep] for name, arr in self.data.items()}
        return Log(copy.deepcopy(self.meta), data, None)


# --- reading ----------------------------------------------------------------------------


def _resolve(path: str | os.PathLike) -> tuple[Path, str]:
    """Return the table file and its kind (``csv`` / ``parquet``) for a path with or without extension."""
    p = Path(path)
    if p.name.endswith(".meta.json"):
        p = p.with_name(p.name[: -len(".meta.json")])
    kind = p.suffix.lower().lstrip(".")
    if kind in ("csv", "parquet"):
        if not p.is_file():
            raise LogError(f"{p}: no such file")
        return p, kind
    # No recognised extension: NAME may itself contain dots, so append rather than replace.
    candidates = [(p.with_name(p.name + ext), ext[1:]) for ext in (".csv", ".parquet")]
    found = [(c, k) for c, k in candidates if c.is_file()]
    if len(found) == 1:
        return found[0]
    if len(found) == 2:
        names = f"{found[0][0].name} and {found[1][0].name}"
        raise LogError(f"{p}: ambiguous, both {names} exist; give the extension")
    if p.is_file():
        raise LogError(f"{p}: unsupported file type, expected NAME.csv or NAME.parquet")
    raise LogError(f"{p}: no such log (looked for {candidates[0][0].name} and {candidates[1][0].name})")


def _read_sidecar(table: Path) -> tuple[Any, str] | None:
    sidecar = _sidecar(table)
    if not sidecar.is_file():
        return None
    try:
        text = sidecar.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"{sidecar}: cannot read: {exc}") from None
    return _parse_meta_json(text, str(sidecar)), str(sidecar)


def _read_text(table: Path) -> str:
    try:
        return table.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise LogError(f"{table}: not UTF-8 text at byte {exc.start}") from None
    except OSError as exc:
        raise LogError(f"{table}: cannot read: {exc}") from None


def _csv_header(text: str, where: str) -> list[str]:
    try:
        header = next(csv.reader(io.StringIO(text, newline="")), None)
    except csv.Error as exc:
        raise LogError(f"{where}: line 1 (header): {exc}") from None
    if not header:
        raise LogError(f"{where}: empty file, expected a header row")
    return header


def _fast_csv(text: str, n_columns: int) -> np.ndarray | None:
    """Parse the numeric body quickly, or return None where the careful parser must look.

    None is returned on any doubt (a parse error, a parser warning, a NaN, a row count that
    does not match the line count), so only files the careful parser would accept get through.
    """
    body = text.rstrip("\r\n") + "\n"  # trailing blank lines are harmless; inner ones are not
    n_lines = body.count("\n") - 1
    try:
        import pandas as pd
    except ImportError:
        pd = None
    try:
        if pd is not None:
            # pandas < 3 rounds floats inexactly by default; round_trip is exact.
            extra = {"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3 else {}
            with warnings.catch_warnings():
                # "Length of header does not match data" means pandas dropped cells.
                warnings.simplefilter("error", pd.errors.ParserWarning)
                frame = pd.read_csv(
                    io.StringIO(body), dtype=np.float64, na_filter=False, index_col=False,
                    skip_blank_lines=False, comment=None, **extra,
                )
            values = frame.to_numpy(dtype=np.float64)
        else:
            values = np.loadtxt(
                io.StringIO(body), dtype=np.float64, delimiter=",", skiprows=1, ndmin=2,
                comments=None, quotechar='"',
            )
    except Exception:  # noqa: BLE001 - any failure means: let the careful parser explain
        return None
    if values.shape != (n_lines, n_columns) or np.isnan(values).any():
        return None
    return values


def _careful_csv(text: str, header: list[str], where: str) -> np.ndarray:
    """Parse cell by cell; raise LogError naming row, line, column and text of the first problem."""
    reader = csv.reader(io.StringIO(text, newline=""))
    t_col = header.index("t")
    rows: list[list[float]] = []
    pending_blank: int | None = None  # blank lines are only allowed at the very end
    next(reader)
    try:
        for cells in reader:
            line = reader.line_num
            # A line of commas is a row of empty cells, not a blank line: it must be reported.
            if len(cells) <= 1 and not "".join(cells).strip():
                pending_blank = pending_blank or line
                continue
            if pending_blank is not None:
                at = f"row {len(rows) + 1} (line {pending_blank})"
                raise LogError(f"{where}: {at}: empty line inside the table")
            rows.append(_parse_row(cells, header, t_col, len(rows) + 1, line, where))
    except csv.Error as exc:
        raise LogError(f"{where}: row {len(rows) + 1} (line {reader.line_num}): {exc}") from None
    return np.array(rows, dtype=np.float64).reshape(len(rows), len(header))


def _parse_cell(cell: str) -> float | None:
    # float() also takes "1_000"; neither pandas nor numpy do, and nor does the format.
    if "_" in cell:
        return None
    try:
        return float(cell)
    except ValueError:
        return None


def _parse_row(
    cells: list[str], header: list[str], t_col: int, row: int, line: int, where: str
) -> list[float]:
    t = _parse_cell(cells[t_col]) if t_col < len(cells) else None
    at = f"row {row} (line {line}" + (f", t={t!r})" if t is not None and math.isfinite(t) else ")")
    if len(cells) != len(header):
        raise LogError(f"{where}: {at}: {len(cells)} fields, expected {len(header)} as in the header")
    values = []
    for name, cell in zip(header, cells):
        value = _parse_cell(cell)
        if value is None:
            raise LogError(f"{where}: {at}, column {name!r}: not a number: {cell!r}")
        values.append(value)
    return values


def _read_csv(table: Path, n_wheels: int) -> dict[str, np.ndarray]:
    where = str(table)
    text = _read_text(table)
    header = _csv_header(text, where)
    _check_names(header, n_wheels, where)  # column-level errors first, before any row
    values = _fast_csv(text, len(header))
    if values is None:
        values = _careful_csv(text, header, where)
    return {name: values[:, j] for j, name in enumerate(header)}


def _import_pyarrow(where: str, action: str) -> tuple[Any, Any]:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise LogError(f"{where}: {action} Parquet needs pyarrow; install symslide[data]") from None
    return pa, pq


def _read_parquet(table: Path) -> tuple[dict[str, np.ndarray], Any]:
    """Columns and the embedded metadata (None if absent) of a Parquet log."""
    where = str(table)
    pa, pq = _import_pyarrow(where, "reading")
    try:
        arrow = pq.read_table(table)
    except (OSError, pa.ArrowException) as exc:
        raise LogError(f"{where}: cannot read Parquet: {exc}") from None
    embedded = None
    kv = arrow.schema.metadata or {}
    if _META_KEY.encode() in kv:
        text = kv[_META_KEY.encode()].decode("utf-8", errors="replace")
        embedded = (_parse_meta_json(text, f"{where} [embedded '{_META_KEY}' metadata]"),
                    f"{where} [embedded '{_META_KEY}' metadata]")
    names = arrow.column_names
    columns: dict[str, np.ndarray] = {}
    for name, column in zip(names, arrow.columns):
        if not (pa.types.is_integer(column.type) or pa.types.is_floating(column.type)):
            raise LogError(f"{where}: column {name!r}: not numeric (type {column.type})")
        if column.null_count:
            i = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
            raise LogError(f"{where}: row {i + 1}, column {name!r}: missing value (null)")
        columns[name] = column.to_numpy()
    if len(set(names)) != len(names):
        _check_names(names, 0, where)  # reports the duplicate; a dict would hide it
    return columns, embedded


def read_log(path: str | os.PathLike) -> Log:
    """Read and validate a log.

    Parameters
    ----------
    path : str or path-like
        ``NAME.csv``, ``NAME.parquet``, ``NAME.meta.json`` or ``NAME`` (if exactly one of the
        table files exists). Metadata comes from ``NAME.meta.json``; for Parquet it may instead
        be embedded under the key-value metadata key ``symslide`` (the sidecar wins).

    Returns
    -------
    Log

    Raises
    ------
    LogError
        On any violation of the format; the message names the file and, where relevant, the
        row (1-based, with its ``t``) and the column.

    Examples
    --------
    >>> import symslide as ss
    >>> log = ss.read_log(ss.data.path())
    >>> log.n_wheels, log.n_samples
    (3, 4000)
    >>> log.normal_forces().shape
    (4000, 3)
    """
    table, kind = _resolve(path)
    sidecar = _read_sidecar(table)
    if kind == "csv":
        if sidecar is None:
            raise LogError(f"{table}: no metadata, expected {_sidecar(table)}")
        meta, meta_where = sidecar
        geometry = _check_meta(meta, meta_where)
        data = _read_csv(table, geometry.n_wheels)
    else:
        data, embedded = _read_parquet(table)
        if sidecar is None and embedded is None:
            raise LogError(
                f"{table}: no metadata, expected {_sidecar(table)} or key {_META_KEY!r} in the file"
            )
        meta, meta_where = sidecar if sidecar is not None else embedded
        _check_meta(meta, meta_where)
    # Metadata was checked above under its own name; Log() re-checks it and checks the table.
    log = Log(meta, data, table)
    geometry = log.geometry
    push = log.data.get("ref_fz")
    check_platform(meta_where, labels={"wheel_distance": "geometry.wheel_distance",
                                       "tip_height": "geometry.tip_height", "push_force": "ref_fz (largest)"},
                   wheel_distance=geometry.wheel_distance, tip_height=geometry.tip_height, mass=meta.get("mass"),
                   push_force=None if push is None or len(push) == 0 else float(np.max(np.abs(push))))
    return log


# --- writing ----------------------------------------------------------------------------


def _write_csv(target: Path, data: Mapping[str, np.ndarray], where: str) -> None:
    for name in data:
        if any(ch in name for ch in ',"\r\n'):
            raise LogError(f"{where}: column {name!r}: a CSV column name cannot contain , \" or newlines")
    values = np.column_stack([arr.astype(np.float64) for arr in data.values()])
    # %.17g round-trips every float64 exactly; integers are written as integers.
    fmt = ["%d" if data[name].dtype.kind in "iu" else "%.17g" for name in data]
    header = ",".join(data)

    def write(tmp: Path) -> None:
        np.savetxt(tmp, values, fmt=fmt, delimiter=",", header=header, comments="", encoding="utf-8")

    atomic_write(target, write)


def _write_parquet(target: Path, meta: dict, data: Mapping[str, np.ndarray], where: str) -> None:
    pa, pq = _import_pyarrow(where, "writing")
    table = pa.table(dict(data)).replace_schema_metadata({_META_KEY: json.dumps(meta)})
    atomic_write(target, lambda tmp: pq.write_table(table, tmp))


def write_log(log: Log | tuple[Mapping[str, Any], Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Validate and write a log as ``NAME.csv`` or ``NAME.parquet`` plus ``NAME.meta.json``.

    Parameters
    ----------
    log : Log or (meta, data)
        What to write; a ``(meta, data)`` pair is validated exactly as ``read_log`` would.
    path : str or path-like
        Destination table, ending in ``.csv`` or ``.parquet``. Parquet files also carry the
        metadata under the key-value metadata key ``symslide``.

    Returns
    -------
    pathlib.Path
        The table file written.

    Raises
    ------
    LogError
        If the log is invalid (nothing is written) or the extension is not supported.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import symslide as ss
    >>> log = ss.data.virtual_experiment().slice(10.0, 11.0)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     table = ss.write_log(log, Path(folder) / "slide.csv")
    ...     print(table.name, sorted(p.name for p in table.parent.iterdir()))
    ...     ss.read_log(table).n_samples == log.n_samples
    slide.csv ['slide.csv', 'slide.meta.json']
    True
    """
    target = Path(path)
    kind = target.suffix.lower()
    if kind not in (".csv", ".parquet"):
        raise LogError(f"{target}: cannot write, extension must be .csv or .parquet")
    meta: Any
    data: Mapping[str, Any]
    if isinstance(log, Log):
        meta, data = log.meta, log.data
    elif isinstance(log, tuple) and len(log) == 2:
        meta, data = log
    else:
        raise TypeError(f"write_log: expected a Log or a (meta, data) pair, got {type(log).__name__}")
    sidecar = _sidecar(target)
    meta_where = f"{sidecar} (not written)"
    # The same checks as reading, run again even for a Log: its dicts may have been edited.
    meta = _normalize_meta(meta, meta_where)
    geometry = _check_meta(meta, meta_where)
    data = _check_data(data, geometry.n_wheels, f"{target} (not written)")
    if kind == ".csv":
        _write_csv(target, data, str(target))
    else:
        _write_parquet(target, meta, data, str(target))
    atomic_write_text(sidecar, dumps_strict(meta))
    return target
