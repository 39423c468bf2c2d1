"""Shared pieces of the discrepancy workflow: errors, the model configuration, channels, noise floors.

A *model configuration* is a scenario (the simulator's TOML, :mod:`symslide.sim.scenario`) plus an
optional ``[discrepancy]`` table holding the values of effects the scenario format cannot express
(per-axis force-production scale, say). It is the one place the workflow writes what it has
learned: the augmented configuration is the nominal one with the fitted effects folded in.
"""

from __future__ import annotations

import copy
import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..errors import InputError, read_toml
from ..io.log import Log
from ..output import atomic_write_text
from ..sim.contact import body_axis_offsets

__all__ = ["DiscrepancyError", "ModelConfig", "config_from_log", "load_config", "channel_names",
           "RESOLUTION", "noise_floor", "unit_of", "toml_dumps"]


class DiscrepancyError(InputError):
    """Bad input to the discrepancy workflow, or a failed fit.

    The message names the input or carries the problem data.
    """


#: Smallest gap a channel can resolve (measurement resolution of a motion-capture system, a
#: pressure sensor and an FT sensor); the noise floor is never taken below it, so that a
#: noise-free simulated channel does not make round-off look significant.
RESOLUTION = {"pos": 2e-4, "vel": 2e-3, "att": 2e-3, "omega": 2e-2, "fn": 0.1, "ftf": 0.1, "ftt": 0.01}
_UNITS = {"pos": "m", "vel": "m/s", "att": "rad", "omega": "rad/s", "fn": "N", "ftf": "N", "ftt": "N m"}


def _group(channel: str) -> str:
    if channel.startswith("ft_f"):
        return "ftf"
    if channel.startswith("ft_t"):
        return "ftt"
    return channel.split("_")[0]


def unit_of(channel: str) -> str:
    """SI unit of a residual channel."""
    return _UNITS[_group(channel)]


def channel_names(planar: bool, n_wheels: int, has_fn: bool = True, has_ft: bool = True) -> list[str]:
    """Residual channels of the predictor: pose, twist, pressure and FT (planar: in-plane only)."""
    if planar:
        names = ["pos_x", "pos_z", "vel_x", "vel_z", "att_y", "omega_y"]
        ft = ["ft_fx", "ft_fz", "ft_ty"]
    else:
        names = [f"{g}_{a}" for g in ("pos", "vel", "att", "omega") for a in "xyz"]
        ft = ["ft_fx", "ft_fy", "ft_fz", "ft_tx", "ft_ty", "ft_tz"]
    if has_fn:
        names += [f"fn_{i + 1}" for i in range(n_wheels)]
    if has_ft:
        names += ft
    return names


def noise_floor(values: np.ndarray, channel: str) -> float:
    """Noise standard deviation of one measured channel, estimated from the data.

    The second difference of a smooth signal sampled fast is small, while white noise of
    standard deviation s gives a second difference of standard deviation sqrt(6) s; the robust
    scale (1.4826 MAD) of the second difference over sqrt(6) estimates s. The result is never
    below the channel's resolution (:data:`RESOLUTION`).

    Pressure readings (``fn_*``) are clipped at zero: a lifted wheel reads exactly 0, noise-free,
    so only second differences of three consecutive loaded samples (reading above the
    resolution) count; otherwise a log whose wheels lift often (rocking, a lagging low level)
    would have its pressure noise under-estimated by the share of zero samples.
    """
    v = np.asarray(values, dtype=float)
    floor = RESOLUTION[_group(channel)]
    if v.size < 5:
        return floor
    d2 = np.diff(v, 2)
    if _group(channel) == "fn":
        loaded = v > floor
        d2 = d2[loaded[:-2] & loaded[1:-1] & loaded[2:]]
        if d2.size < 5:
            return floor
    s = 1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0)
    return float(max(s, floor))


@dataclass
class ModelConfig:
    """A model configuration: scenario sections (``raw``) and the ``[discrepancy]`` table.

    ``estimated`` lists the scenario keys that the log's metadata did not give (contact
    stiffness, damping, friction; the surface when the log has none): the workflow estimates
    them as nuisance parameters before it looks for effects.
    """

    raw: dict
    source: str = "<config>"
    estimated: tuple = ()
    surface_estimate: dict | None = None  #: how the surface was estimated from the log ({how, wheels, samples})

    @property
    def planar(self) -> bool:
        """Whether the scenario's model is the planar one."""
        return self.raw.get("scenario", {}).get("model", "spatial") == "planar"

    @property
    def extra(self) -> dict:
        """The ``[discrepancy]`` table: effect name -> {parameter: value}."""
        return self.raw.get("discrepancy", {})

    def scenario(self):
        """Return the :class:`~symslide.sim.scenario.Scenario` of the scenario sections (validated)."""
        from ..sim.scenario import ScenarioError, scenario_from_dict

        raw = {k: v for k, v in self.raw.items() if k != "discrepancy"}
        try:
            return scenario_from_dict(raw, source=self.source)
        except ScenarioError as exc:
            raise DiscrepancyError(str(exc)) from None

    def copy(self) -> "ModelConfig":
        """Return a deep copy."""
        return ModelConfig(copy.deepcopy(self.raw), self.source, tuple(self.estimated),
                           copy.deepcopy(self.surface_estimate))

    def write(self, path: Path) -> Path:
        """Write the configuration as TOML (readable by :func:`load_config`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, toml_dumps(self.raw))
        return path


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not np.isfinite(f):
            raise DiscrepancyError(f"config: cannot write the non-finite value {f!r} as TOML")
        return repr(f)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise DiscrepancyError(f"config: cannot write {type(v).__name__} as TOML")


def toml_dumps(raw: Mapping[str, Any]) -> str:
    """TOML text of nested tables (two levels: sections and the ``[discrepancy.NAME]`` tables)."""
    lines: list[str] = []

    def table(prefix: str, values: Mapping[str, Any]) -> None:
        scalars = {k: v for k, v in values.items() if not isinstance(v, Mapping)}
        subs = {k: v for k, v in values.items() if isinstance(v, Mapping)}
        if scalars or not subs:
            lines.append(f"[{prefix}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
            lines.append("")
        for k, v in subs.items():
            table(f"{prefix}.{k}", v)

    for section, values in raw.items():
        table(section, values)
    return "\n".join(lines)


def load_config(path: str | Path) -> ModelConfig:
    """Read a model configuration from TOML (a scenario, optionally with ``[discrepancy]``)."""
    path = Path(path)
    if not path.exists():
        from ..sim.scenario import PRESET_NAMES, load_scenario

        if str(path) in PRESET_NAMES:
            sc = load_scenario(str(path))
            return ModelConfig(copy.deepcopy(sc.raw), sc.source)
        raise DiscrepancyError(f"--model {path}: no such file or scenario preset")
    raw = read_toml(path, "model configuration TOML (--model)", DiscrepancyError)
    cfg = ModelConfig(raw, str(path))
    cfg.scenario()  # validates, naming the file and key
    return cfg


def _loaded_set(fn: np.ndarray, minimum: int = 10) -> tuple[tuple[int, ...], np.ndarray]:
    """Return the wheels loaded together most often (largest set first) and its samples.

    Of the sets of wheels loaded (fn > 1 N) in at least ``minimum`` samples, the largest, and of
    those the one loaded in the most samples; ``()`` when no wheel is loaded that often.
    """
    loaded = fn > 1.0
    n = fn.shape[1]
    for size in range(n, 0, -1):
        best: tuple[tuple[int, ...], np.ndarray] = ((), np.zeros(len(fn), bool))
        for wheels in itertools.combinations(range(n), size):
            mask = np.all(loaded[:, list(wheels)], axis=1)
            if mask.sum() >= minimum and mask.sum() > best[1].sum():
                best = (wheels, mask)
        if best[0]:
            return best
    return (), np.zeros(len(fn), bool)


def _surface_from_log(log: Log) -> tuple[list, list, dict]:
    """Fit the work surface to the wheel contact points of the in-contact samples.

    With at least 10 samples of every wheel loaded (full contact), the plane through all the
    wheels' contact points. Otherwise (partial contact: the paper's failure, a wheel that never
    touches) the surface is estimated from the wheels that are loaded together most often and
    the pose: the plane through their contact points whose normal is nearest the nominal one,
    -z_B of the measured attitude over those samples (two wheels: the plane through their line;
    one: the plane through its point); the tilt about that line is left to the fit
    (``surface_tilt``). Returns point, outward normal and how ({how, wheels, samples}).
    """
    fn = log.normal_forces() if log.has(*[f"fn_{i + 1}" for i in range(log.n_wheels)]) else None
    g = log.geometry
    R = log.rotation()
    p = log.position()
    if fn is None:
        raise DiscrepancyError(f"{log.where}: the log has no surface in its metadata and no fn_* "
                               "columns to find it from")
    wheels, contact = _loaded_set(fn)
    if not wheels:
        raise DiscrepancyError(f"{log.where}: the log has no surface in its metadata and no wheel loaded "
                               "(fn > 1 N) in 10 samples or more to estimate it from")
    full = len(wheels) == g.n_wheels
    # Lowest point of each wheel along z_B (toward the surface): centre + radius z_B.
    centres = np.asarray(g.wheel_centres, dtype=float)
    per_wheel = []
    for i in wheels:
        local = centres[i] + np.array([0.0, 0.0, g.wheel_radius])
        per_wheel.append(p[contact] + np.einsum("tij,j->ti", R[contact], local))
    pts = np.concatenate(per_wheel)
    c = pts.mean(axis=0)
    nominal = -np.mean(R[contact][:, :, 2], axis=0)  # -z_B: from the surface toward the vehicle
    if g.n_wheels == 2:
        nominal[1] = 0.0
    nominal /= np.linalg.norm(nominal)
    if full and g.n_wheels == 2:
        # Planar: the contact points span a line in the (x, z) plane; the normal is in that plane.
        _, _, vt = np.linalg.svd((pts - c)[:, [0, 2]])
        n = np.array([vt[-1][0], 0.0, vt[-1][1]])
    elif full or len(wheels) >= 3:
        _, _, vt = np.linalg.svd(pts - c)
        n = vt[-1]
    elif len(wheels) == 2 and g.n_wheels > 2:
        u = per_wheel[1].mean(axis=0) - per_wheel[0].mean(axis=0)
        u /= np.linalg.norm(u)
        n = nominal - (nominal @ u) * u
        n /= np.linalg.norm(n)
    else:
        n = nominal
    # Outward normal points toward the vehicle (from the surface to the CoM).
    if n @ (p[contact].mean(axis=0) - c) < 0:
        n = -n
    names = ", ".join(str(i + 1) for i in wheels)
    how = ("full contact: the plane through every wheel's contact points" if full else
           f"partial contact (wheel(s) {names} loaded, the others never in 10 samples together): the plane "
           "through their contact points nearest the attitude's -z_B; its tilt about them is fitted "
           "(surface_tilt)")
    info = {"how": how, "wheels": [i + 1 for i in wheels], "samples": int(contact.sum()), "full_contact": full}
    return [float(x) for x in c], [float(x) for x in n], info


def config_from_log(log: Log, planar: bool | None = None) -> ModelConfig:
    """Return the nominal model configuration that a log's metadata implies.

    Geometry, mass, inertia, gravity, controller and surface come from the metadata (the surface
    fitted to the wheel contact points where the metadata has none); the low level is ideal (no
    lag, delay, scale or bias) and the sensors exact apart from their noise. Contact is compliant
    with stiffness, damping and friction unknown: their starting values are the design defaults
    and they are listed in ``estimated`` (nuisance parameters, fitted before any effect). An
    optional metadata block ``contact`` ({stiffness, damping, mu_roll, mu_lateral}, SI; an
    extension of the log format) states believed values: those are not estimated, and a hidden
    difference in them is an effect (``contact_stiffness``, ``contact_damping``, ``friction``,
    ``friction_anisotropy``).
    """
    meta = log.meta
    g = log.geometry
    planar = g.n_wheels == 2 if planar is None else planar
    # Contact values the metadata states (the optional ``contact`` block: a believed board
    # stiffness, a datasheet friction) are taken as known; a hidden difference in them is then an
    # effect to name. The ones it lacks are nuisance.
    known = {k: float(v) for k, v in dict(meta.get("contact") or {}).items()
             if k in ("stiffness", "damping", "mu_roll", "mu_lateral")}
    estimated = [f"contact.{k}" for k in ("stiffness", "damping", "mu_roll") if k not in known]
    surface_estimate = None
    if "surface" in meta:
        point, normal = list(meta["surface"]["point"]), list(meta["surface"]["normal"])
    else:
        point, normal, surface_estimate = _surface_from_log(log)
        estimated.append("surface")
        if not surface_estimate["full_contact"]:
            # The plane runs through the loaded wheels' contact points, which sit inside the board
            # by their penetration: its position along the normal is fitted (nuisance).
            estimated.append("surface.offset")
    ctrl = dict(meta.get("controller", {}))
    raw = {
        "scenario": {"name": "discrepancy-nominal", "model": "planar" if planar else "spatial",
                     "duration": float(log.t[-1] - log.t[0]), "dt": 1e-3},
        "geometry": {k: v for k, v in g.to_meta().items()},
        "vehicle": {"mass": float(meta["mass"]), "inertia": [list(map(float, r)) for r in meta["inertia"]],
                    "gravity": float(meta["gravity"])},
        "surface": {"point": point, "normal": normal},
        "contact": {"mode": "compliant", "stiffness": 1e4, "damping": 50.0, "mu_roll": 0.05, "mu_lateral": 0.05},
        "controller": {"name": ctrl.get("name", "normal-force") if ctrl.get("name") in ("normal-force", "impedance")
                       else "normal-force", "rate_hz": float(meta["sample_rate_hz"])},
    }
    c = raw["contact"]
    if "mu_roll" in known and "mu_lateral" not in known:
        c["mu_lateral"] = known["mu_roll"]  # isotropic unless the metadata says otherwise
    c.update(known)
    if not planar:
        # The log is real friction (a Coulomb ellipse, or whatever the engine that made it has):
        # the replay's polygon gets vertices along the body axes, the directions the task slides
        # in, so that its corners put no side force and yaw moment into a slide the log does not
        # have (8 directions from the rolling direction: 0.037 N rms lateral FT force and 4e-3
        # rad/s yaw rate against MuJoCo's 0 on the corpus slide along x; along the axes: 0).
        c["polygon_offset_deg"] = list(body_axis_offsets(g.rolling_directions))
    if planar:
        raw["geometry"].pop("wheel_angles_deg", None)
        raw["geometry"]["preset"] = "planar"
        for k in ("n_wheels", "rolling_angles_deg"):
            raw["geometry"].pop(k, None)
    cfg = ModelConfig(raw, f"{log.where} (metadata)", tuple(estimated), surface_estimate)
    cfg.scenario()
    return cfg
