"""The closed loop's Python backend, the reference the compiled backend is tested against.

Plant at the plant rate, controller at its own rate with zero-order hold, logged (the reference
the compiled backend, :mod:`symslide.loop.compiled`, is tested against).

It sits in the loop layer, above the plant, blocks, controllers and codegen it wires: the
scenario's identified uncertainty (``source = "identified"``, :mod:`symslide.uncertainty`) and
the generated C controller (``generated-c``, :mod:`symslide.codegen`) are resolved here, so
neither ``symslide.sim`` nor ``symslide.control`` imports them. The caller wires the blocks;
this module only does what every simulation shares:

    reference ─► controller ─(ZOH)─► low-level system ─► plant ─► sensors ─► controller

The controller sees the true pose and twist (the paper's motion capture + IMU estimator is
taken as exact), the momentum observer's external wrench and the pressure readings.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from .. import control
from ..control import CONTROLLERS, Controller, Gains, Measurements
from ..geometry import EndEffector
from ..io.log import Log
from ..sim.lowlevel import ActuatorModel, LowLevelSystem, WrenchUncertainty, all_axes, planar_axes
from ..sim.plant import PlanarPlant, SimulationError, SpatialPlant, StepInfo, rotation
from ..sim.scenario import Scenario, ScenarioError
from ..sim.sensors import FTSensor, MomentumObserver, PressureSensors
from ..stability import flag_intervals
from ..vocabulary import (
    Vehicle,
    from_planar,
    matvec,
    planar_angle,
    planar_quaternion,
    quaternion_from_rotation,
    to_planar,
)

__all__ = ["ClosedLoop", "Plant", "Blocks", "SimulationResult", "simulate", "build_loop", "build_blocks",
           "build_plant_side", "initial_state", "make_controller", "record_sample", "make_log", "log_rows",
           "tipover_summary"]


@dataclass(repr=False)
class SimulationResult:
    """One closed-loop run (either backend): its log, its summary and the error that ended it.

    What :func:`symslide.simulate` returns (a list of them for a list of scenarios); modelled on
    python-control's ``TimeResponseData``: the data as attributes, :meth:`to_pandas` for a
    table, :meth:`plot` for a first look.

    Attributes
    ----------
    log : symslide.io.Log
        Every controller tick in the log format (pose, twist, wrenches, sensors, references and
        the ground truth ``true_fn_*`` / ``true_gap_*``); metadata ``run`` says whether the run
        completed.
    summary : dict
        The tip-over outcome (:func:`tipover_summary`: ``status``, ``full_contact_reached``,
        ``tipover``, ``tipover_intervals``, ``max_abs_en``, ``unstable``, ...) plus run data
        (``scenario``, ``controller``, ``plant``, ``duration``, ``steps``, ``wall_seconds``, ...).
    error : str or None
        Why the run ended early (a diverged state, a solver failure); None if it completed.

    Examples
    --------
    >>> import symslide as ss
    >>> res = ss.simulate("paper-a", duration=1.0)
    >>> res.summary["status"], res.error
    ('completed', None)
    >>> res.t[:3]
    array([0.  , 0.01, 0.02])
    >>> res
    SimulationResult(scenario='paper-a', controller='normal-force', samples=100, status='completed')
    """

    log: Log
    summary: dict
    error: str | None = None

    def __repr__(self) -> str:
        s = self.summary
        return (f"SimulationResult(scenario={s.get('scenario')!r}, controller={s.get('controller')!r}, "
                f"samples={self.log.n_samples}, status={s.get('status')!r})")

    @property
    def t(self) -> np.ndarray:
        """(T,) sample times of the log, s."""
        return self.log.t

    def to_pandas(self):
        """Return the log's columns as a table.

        Returns
        -------
        pandas.DataFrame
            One row per controller tick, indexed by ``t`` (s), one column per log column
            (``pos_x`` ... ``contact_mask``, ``true_fn_1`` ...); needs pandas.

        Examples
        --------
        >>> import symslide as ss
        >>> df = ss.simulate("paper-a", duration=0.5).to_pandas()
        >>> df.index.name, len(df)
        ('t', 50)
        >>> df[["fn_1", "fn_2"]].shape
        (50, 2)
        """
        import pandas as pd

        data = {name: values for name, values in self.log.data.items() if name != "t"}
        return pd.DataFrame(data, index=pd.Index(self.log.t, name="t"))

    def plot(self, fig=None):
        """Plot the wheels' normal forces, the normal-force error e_n and the attitude.

        Parameters
        ----------
        fig : matplotlib.figure.Figure, optional
            Draw into this (empty) figure; default a new pyplot figure.

        Returns
        -------
        matplotlib.figure.Figure
            Three axes sharing the time axis: the true normal forces ``true_fn_i`` (the
            measured ``fn_i`` dotted), e_n (f_n1 - f_n2 with two wheels, f_n(i+1) - f_n(i) with
            more) and roll, pitch and yaw in degrees. Nothing is shown: call
            ``matplotlib.pyplot.show()`` or save it.

        Examples
        --------
        >>> import matplotlib.pyplot as plt
        >>> import symslide as ss
        >>> fig = ss.simulate("paper-a", duration=0.5).plot()
        >>> [ax.get_ylabel() for ax in fig.axes]
        ['normal force (N)', 'e_n (N)', 'attitude (deg)']
        >>> plt.close(fig)
        """
        if fig is None:
            import matplotlib.pyplot as plt

            fig = plt.figure(figsize=(7.0, 6.0))
        axes = fig.subplots(3, 1, sharex=True)
        log, t = self.log, self.log.t
        n = log.n_wheels
        true = log.has(*(f"true_fn_{i + 1}" for i in range(n)))
        fn = log.normal_forces(true=true)
        for i in range(n):
            line, = axes[0].plot(t, fn[:, i], label=f"wheel {i + 1}")
            if true and log.has(f"fn_{i + 1}"):
                axes[0].plot(t, log[f"fn_{i + 1}"], ":", color=line.get_color(), lw=0.8)
        axes[0].set_ylabel("normal force (N)")
        if true:
            axes[0].set_title("ground truth; dotted: pressure sensors", fontsize="small")
        axes[0].legend(loc="best", fontsize="small")
        if n == 2:
            axes[1].plot(t, fn[:, 0] - fn[:, 1], label="f_n1 - f_n2")
        else:
            e = np.roll(fn, -1, axis=1) - fn
            for i in range(n):
                axes[1].plot(t, e[:, i], label=f"f_n{(i + 1) % n + 1} - f_n{i + 1}")
        axes[1].axhline(0.0, color="0.6", lw=0.6)
        axes[1].set_ylabel("e_n (N)")
        axes[1].legend(loc="best", fontsize="small")
        w, x, y, z = np.asarray(log.quaternion(), float).T
        roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        for name, angle in (("roll", roll), ("pitch", pitch), ("yaw", yaw)):
            axes[2].plot(t, np.degrees(angle), label=name)
        axes[2].set_ylabel("attitude (deg)")
        axes[2].set_xlabel("t (s)")
        axes[2].legend(loc="best", fontsize="small")
        s = self.summary
        fig.suptitle(f"{s.get('scenario', '')}: {s.get('controller', '')}, {s.get('status', '')}")
        return fig


class Plant(Protocol):
    """What the loop steps: SpatialPlant, PlanarPlant, their compiled versions or a MuJoCo peer."""

    dt: float

    def step(self, x: np.ndarray, wrench: np.ndarray, k: int = 0) -> tuple[np.ndarray, StepInfo]:
        """Advance the state ``x`` by one time step under the actuation ``wrench`` (in B)."""


@dataclass
class ClosedLoop:
    """The wired blocks of one scenario."""

    scenario: Scenario
    plant: Plant
    controller: Controller
    lowlevel: LowLevelSystem
    pressure: PressureSensors
    ft: FTSensor
    observer: MomentumObserver
    planar: bool = field(init=False)

    def __post_init__(self):
        self.planar = self.scenario.model == "planar"

    # --- conventions: the log and the controller speak the spatial convention ---------------
    def spatial_state(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(p_W, quat, v_W, omega_B) of a plant state."""
        if self.planar:
            th = x[2]
            q = planar_quaternion(th)
            R = rotation(q)
            v_b = np.array([x[3], 0.0, x[4]])
            return np.array([x[0], 0.0, x[1]]), q, matvec(R, v_b), np.array([0.0, -x[5], 0.0])
        R = rotation(x[3:7])
        return x[:3].copy(), x[3:7].copy(), matvec(R, x[7:10]), x[10:13].copy()

    def initial_state(self) -> np.ndarray:
        """Return the plant state the run starts from (see :func:`initial_state`)."""
        return initial_state(self.scenario)


def initial_state(sc: Scenario) -> np.ndarray:
    """Return the plant state a run starts from: at rest at the reference's start pose."""
    ref = sc.reference(0.0)
    if sc.model == "planar":
        th = planar_angle(quaternion_from_rotation(ref.attitude))
        return np.array([ref.position[0], ref.position[2], th, 0.0, 0.0, 0.0])
    return np.concatenate([ref.position, quaternion_from_rotation(ref.attitude), np.zeros(6)])


@dataclass
class Blocks:
    """Every block of a scenario's closed loop but the plant (they hold its parameters)."""

    controller: Controller
    lowlevel: LowLevelSystem
    pressure: PressureSensors
    ft: FTSensor
    observer: MomentumObserver


def _uncertainty(sc: Scenario) -> WrenchUncertainty:
    u = sc.uncertainty
    mask = planar_axes() if (u.get("axes") == "planar" or (sc.model == "planar" and "axes" not in u)) else all_axes()
    base = _uncertainty_source(sc, u, mask)
    scale = np.asarray(u.get("scale", 1.0), dtype=float)
    return base if np.all(scale == 1.0) else base.scaled(scale)


def _uncertainty_source(sc: Scenario, u: dict, mask) -> WrenchUncertainty:
    kind = u.get("source", "none")
    try:
        if kind == "none":
            return WrenchUncertainty.zero()
        if kind == "constant":
            return WrenchUncertainty.constant(np.asarray(u.get("bias", np.zeros(6)), float), mask=mask)
        if kind == "bounded":
            return WrenchUncertainty.bounded(np.asarray(u["lower"], float), np.asarray(u["upper"], float),
                                             seed=sc.seed, kind=u.get("kind", "uniform-constant"), mask=mask)
        if kind == "identified":
            return _identified(sc, u, mask)
        path = Path(u["file"])
        if not path.is_absolute():
            path = Path(sc.source).parent / path
        t, values = _read_series(path)
        return WrenchUncertainty.series(t, values, mask=mask)
    except KeyError as exc:
        raise ScenarioError(f"{sc.source}: uncertainty.{exc.args[0]}: required for source = {kind!r}") from None


def _identified(sc: Scenario, u: dict, mask) -> WrenchUncertainty:
    """Return the identified wrench uncertainty of a log, as a series, a set or a noise model.

    The paper's identified F_unc, tau_unc (FT sensor vs estimator) from a log, replayed from
    the scenario's push start (series), or as a set or noise model drawn with the seed.
    """
    from ..io import read_log
    from ..uncertainty import identify

    name = u.get("log", "embedded")
    if name == "embedded":
        path = Path(__file__).resolve().parents[1] / "data" / "push-and-slide-1.csv"
    else:
        path = Path(name) if Path(name).is_absolute() else Path(sc.source).parent / name
    # Touchdown impacts show up as F_unc only because the estimator lags the FT sensor; drop them.
    ident = _identification(path, float(u.get("settle", 0.1)), identify, read_log)
    # Identified in contact: replayed from the push start, and zero outside the recorded span.
    return ident.to_wrench_uncertainty(u.get("kind", "series"), mask=mask, seed=sc.seed,
                                       quantile=u.get("quantile"), t0=sc.reference.push_start,
                                       duration=sc.duration, outside="zero")


_IDENTIFIED: dict = {}


def _identification(path: Path, settle: float, identify, read_log):
    """Return the identification of a log, cached per process.

    It is computed once per (file, modification time, settle) per process: a Monte Carlo builds
    thousands of scenarios on the same log.
    """
    key = (str(path.resolve()), path.stat().st_mtime_ns if path.exists() else None, settle)
    if key not in _IDENTIFIED:
        _IDENTIFIED[key] = identify(read_log(path), settle=settle)
    return _IDENTIFIED[key]


def _read_series(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Return a CSV with a header: t and six wrench columns (F_unc, tau_unc in B)."""
    if not path.exists():
        raise ScenarioError(f"uncertainty.file: {path} does not exist")
    with path.open() as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    if len(header) != 7 or header[0] != "t":
        raise ScenarioError(f"{path}: expected the header t and six wrench columns, got {header}")
    try:
        data = np.array([[float(c) for c in r] for r in body if r])
    except ValueError as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    return data[:, 0], data[:, 1:]


def build_loop(sc: Scenario, controller: Controller | str | None = None, plant: str = "symslide") -> ClosedLoop:
    """Wire the blocks of a scenario; ``controller`` defaults to the scenario's."""
    p: Plant
    if plant == "symslide":
        cls = PlanarPlant if sc.model == "planar" else SpatialPlant
        p = cls(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
    elif plant == "compiled":
        # The same plant, its step generated and compiled (same results to round-off).
        from ..sim.compiled_plant import CompiledPlanarPlant, CompiledSpatialPlant

        cls = CompiledPlanarPlant if sc.model == "planar" else CompiledSpatialPlant
        p = cls(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
    elif plant == "mujoco":
        if sc.model == "planar":
            from ..sim.mujoco_planar import MujocoPlanarPlant

            p = MujocoPlanarPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
        else:
            from ..sim.mujoco_peer import MujocoPlant

            p = MujocoPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
    else:
        raise ScenarioError(f"plant: expected 'symslide', 'compiled' or 'mujoco', got {plant!r}")
    b = build_blocks(sc, controller)
    return ClosedLoop(sc, p, b.controller, b.lowlevel, b.pressure, b.ft, b.observer)


def make_controller(name: str, geometry: EndEffector, vehicle: Vehicle = Vehicle(), gains: Gains = Gains(),
                    rate_hz: float = 100.0) -> Controller:
    """Return the controller block ``name``.

    A block of :mod:`symslide.control` (``normal-force``,
    ``impedance``) or the generated C controller of :mod:`symslide.codegen` (``generated-c``,
    built on first use).

    The closed loop resolves ``generated-c``, not :func:`symslide.control.make_controller`: the
    loop sits above both the controllers and the generated code, and the controllers do not
    import codegen.
    """
    if name == "generated-c":
        from ..codegen.bindings import GeneratedController

        return GeneratedController(geometry, vehicle, gains, rate_hz)
    if name not in CONTROLLERS:
        known = sorted([*CONTROLLERS, "generated-c"])
        raise ValueError(f"controller.name: unknown controller {name!r}; known: {known}")
    return control.make_controller(name, geometry, vehicle, gains, rate_hz)


def build_blocks(sc: Scenario, controller: Controller | str | None = None) -> Blocks:
    """Return the controller, low-level system and sensors of a scenario.

    ``controller`` defaults to the scenario's.
    """
    if controller is None or isinstance(controller, str):
        controller = make_controller(controller or sc.controller, sc.geometry, sc.vehicle, sc.gains,
                                     sc.controller_rate_hz)
    return Blocks(controller, *build_plant_side(sc))


def build_plant_side(sc: Scenario) -> tuple[LowLevelSystem, PressureSensors, FTSensor, MomentumObserver]:
    """Return the low-level system and the sensors of a scenario.

    Every block but the controller and the plant.
    """
    a = sc.actuator
    inf = np.inf
    f_lim, t_lim = a.get("force_limit", inf), a.get("torque_limit", inf)
    upper = np.array([f_lim] * 3 + [t_lim] * 3, dtype=float)
    actuator = ActuatorModel(n_axes=6, dt=sc.dt, time_constant=a.get("time_constant", 0.0),
                             delay_steps=a.get("delay_steps", 0), lower=-upper, upper=upper)
    s = sc.sensors
    pressure = PressureSensors.for_geometry(
        sc.geometry, dt=sc.dt, noise_fraction=s.get("pressure_noise", 0.10), gain=s.get("pressure_gain", 1.0),
        bias=s.get("pressure_bias", 0.0), time_constant=s.get("pressure_time_constant", 0.0),
        delay_steps=s.get("pressure_delay_steps", 0), seed=sc.seed)
    ft = FTSensor.for_geometry(sc.geometry, n_axes=6, noise_std=s.get("ft_noise", 0.0), seed=sc.seed)
    observer = MomentumObserver(vehicle=sc.vehicle, n_axes=3 if sc.model == "planar" else 6, dt=sc.dt,
                                gain=s.get("observer_gain", 30.0), seed=sc.seed)
    return LowLevelSystem(actuator, _uncertainty(sc)), pressure, ft, observer


def simulate(sc: Scenario, controller: Controller | str | None = None, plant: str = "symslide",
             progress: bool = False, duration: float | None = None) -> SimulationResult:
    """Run a scenario in closed loop and return its log (the log format) and a summary.

    A solver failure ends the run: the log keeps every sample up to it and the summary carries
    the error (step, state, problem data) instead of hiding it.
    """
    loop = build_loop(sc, controller, plant)
    duration = sc.duration if duration is None else duration
    dt = sc.dt
    n_steps = int(round(duration / dt))
    every = int(round(1.0 / (loop.controller.rate_hz * dt)))
    loop.controller.reset()
    loop.lowlevel.reset()
    loop.pressure.reset()
    x = loop.initial_state()
    loop.observer.reset(x)
    n = sc.geometry.n_wheels
    rows: dict[str, list] = {}
    cmd6 = np.zeros(6)
    est6 = np.zeros(6)
    reading = np.zeros(n)
    info = None
    error = None
    bar = _progress(n_steps, sc.name) if progress else None
    t0 = time.perf_counter()
    residual_max, penetration_max = 0.0, 0.0
    fault_ticks = 0  # controller ticks with a non-finite input (replaced, flagged by the shell)
    for k in range(n_steps):
        t = k * dt
        if k % every == 0:
            p, q, v, w = loop.spatial_state(x)
            ref = sc.reference(t)
            meas = Measurements(t=t, position=p, quaternion=q, velocity=v, omega=w, est_wrench=est6,
                                pressure=reading, ref_position=ref.position, ref_velocity=ref.velocity,
                                ref_acceleration=ref.acceleration,
                                ref_quaternion=quaternion_from_rotation(ref.attitude), ref_force=ref.push_force)
            out = loop.controller(meas)
            fault_ticks += bool(out.fault)
            cmd6 = np.asarray(out.wrench, dtype=float)
            record_sample(rows, loop, t, x, cmd6, est6, reading, ref, out, info, n)
            if bar is not None:
                bar.update(every)
        applied6 = loop.lowlevel.step(cmd6, t)
        cmd_plant = to_planar(cmd6) if loop.planar else cmd6
        try:
            x_next, info = loop.plant.step(x, to_planar(applied6) if loop.planar else applied6, k)
        except SimulationError as exc:
            error = str(exc)
            break
        est = loop.observer.step(x, cmd_plant)
        est6 = from_planar(est) if loop.planar else np.asarray(est, dtype=float)
        reading = loop.pressure.measure(info)
        residual_max = max(residual_max, info.residual)
        penetration_max = max(penetration_max, float(-info.gaps.min()))
        x = x_next
        if not np.all(np.isfinite(x)):
            error = f"step {k} (t = {t:.6g} s): the state became non-finite: {x!r}"
            break
    if bar is not None:
        bar.close()
    return make_result(rows, sc, loop.controller.name, loop.controller.rate_hz, plant=plant, duration=duration,
                       steps=k + 1, wall_seconds=time.perf_counter() - t0, residual_max=residual_max,
                       penetration_max=penetration_max, error=error, error_t=float(k * dt), error_step=int(k),
                       controller_fault_ticks=fault_ticks)


def make_result(rows: dict, sc: Scenario, controller: str, rate_hz: float, *, plant: str, duration: float,
                steps: int, wall_seconds: float, residual_max: float, penetration_max: float,
                error: str | None, error_t: float, error_step: int, **extra) -> SimulationResult:
    """Return the log and summary of a run from its recorded rows (both closed-loop backends)."""
    log = make_log(rows, sc, controller, rate_hz)
    # A run that ends early (non-finite state, solver failure) is a failure, not an outcome: the log
    # says so in its metadata, and the summary's status, so no reader takes its tail for a result.
    log.meta["run"] = ({"status": "completed"} if error is None else
                       {"status": "diverged", "t": error_t, "step": error_step, "reason": error})
    summary = tipover_summary(log, sc.gains.delta_F)
    summary.update(scenario=sc.name, controller=controller, plant=plant, duration=duration,
                   steps=steps, wall_seconds=wall_seconds, complementarity_residual_max=residual_max,
                   penetration_max=penetration_max, error=error, unstable=summary["unstable"] or error is not None,
                   **extra)
    return SimulationResult(log, summary, error)


def _progress(total: int, name: str):
    from ..progress import progress_bar

    return progress_bar(total=total, desc=name, unit="step", unit_scale=True, leave=False, min_interval=10.0)


def record_sample(rows: dict, loop: ClosedLoop, t: float, x, cmd6, est6, reading, ref, out, info, n: int) -> None:
    """Append one controller tick to ``rows`` (name -> values, the order of :func:`log_rows`).

    ``x`` is the plant state, ``cmd6`` / ``est6`` the commanded and observed wrenches (spatial,
    in B), ``reading`` the pressure readings, ``ref`` the reference sample (``position``,
    ``velocity``, ``acceleration``, ``push_force``), ``out`` the controller's output (its
    ``contact_mask``), ``info`` the last plant step's :class:`~symslide.sim.plant.StepInfo` (None
    before the first step) and ``n`` the wheel count. :func:`make_log` turns the rows into a log.
    """
    p, q, v, w = loop.spatial_state(x)
    ft = loop.ft.measure(info) if info is not None else np.zeros(6)
    true_fn = info.normal_forces if info is not None else np.zeros(n)
    gaps = info.gaps if info is not None else np.full(n, np.nan)
    values = {"t": t, "pos": p, "quat": q, "vel": v, "omega": w, "cmd_f": cmd6[:3], "cmd_t": cmd6[3:],
              "est_f": est6[:3], "est_t": est6[3:], "ft_f": ft[:3], "ft_t": ft[3:]}
    for key, val in values.items():
        if key == "t":
            rows.setdefault("t", []).append(t)
            continue
        names = ("w", "x", "y", "z") if key == "quat" else ("x", "y", "z")
        for name, component in zip(names, val):
            rows.setdefault(f"{key}_{name}", []).append(float(component))
    for i in range(n):
        rows.setdefault(f"fn_{i + 1}", []).append(float(reading[i]))
        rows.setdefault(f"true_fn_{i + 1}", []).append(float(true_fn[i]))
        rows.setdefault(f"true_gap_{i + 1}", []).append(float(gaps[i]) if np.isfinite(gaps[i]) else 1.0)
    for name, val in zip(("x", "y", "z"), ref.position):
        rows.setdefault(f"ref_{name}", []).append(float(val))
    for name, val in zip(("vx", "vy", "vz"), ref.velocity):
        rows.setdefault(f"ref_{name}", []).append(float(val))
    for name, val in zip(("ax", "ay", "az"), ref.acceleration):
        rows.setdefault(f"ref_{name}", []).append(float(val))
    rows.setdefault("ref_fz", []).append(float(ref.push_force))
    rows.setdefault("contact_mask", []).append(int(out.contact_mask))


#: Column groups of a simulated log, in the order the rows are recorded: name, components.
LOG_GROUPS = (("pos", ("x", "y", "z")), ("quat", ("w", "x", "y", "z")), ("vel", ("x", "y", "z")),
              ("omega", ("x", "y", "z")), ("cmd_f", ("x", "y", "z")), ("cmd_t", ("x", "y", "z")),
              ("est_f", ("x", "y", "z")), ("est_t", ("x", "y", "z")), ("ft_f", ("x", "y", "z")),
              ("ft_t", ("x", "y", "z")))


def log_rows(n_wheels: int) -> list[str]:
    """Return the recorded row names of a run, in order (before the log's renames)."""
    names = ["t"] + [f"{key}_{c}" for key, comps in LOG_GROUPS for c in comps]
    for i in range(n_wheels):
        names += [f"fn_{i + 1}", f"true_fn_{i + 1}", f"true_gap_{i + 1}"]
    return names + ["ref_x", "ref_y", "ref_z", "ref_vx", "ref_vy", "ref_vz", "ref_ax", "ref_ay", "ref_az",
                    "ref_fz", "contact_mask"]


def make_log(rows: dict, sc: Scenario, controller: str, rate_hz: float) -> Log:
    """Return the log (the log format) of recorded rows: name -> values per controller tick."""
    rename = {f"{g}_{c}": f"{g[:-2]}_{g[-1]}{c}" for g in ("est_f", "est_t", "ft_f", "ft_t", "cmd_f", "cmd_t")
              for c in "xyz"}
    data = {rename.get(k, k): np.asarray(v) for k, v in rows.items()}
    g = sc.gains
    meta = {
        "format": "symslide-log/1", "source": "simulation",
        "description": f"symslide scenario {sc.name}: {sc.description}".strip(),
        "sample_rate_hz": rate_hz, "geometry": sc.geometry.to_meta(), "mass": sc.vehicle.mass,
        "inertia": [list(r) for r in np.asarray(sc.vehicle.inertia, float)], "gravity": sc.vehicle.gravity,
        "controller": {"name": controller, "rate_hz": rate_hz, "params": g.to_dict()},
        "surface": {"point": list(sc.surface.point), "normal": list(sc.surface.normal)},
    }
    return Log(meta=meta, data=data)


def tipover_summary(log: Log, delta_F: float = 1.0, settle: float = 0.1) -> dict:
    """Tip-over outcome from a simulated log's true normal forces.

    Full contact counts as reached once every wheel carries at least delta_F for ``settle``
    seconds in a row (so the bounces of the first touch do not count); from then on a
    tip-over is any sample where some wheel is below delta_F while another is not, and a
    detachment any sample with no wheel in contact.

    ``status`` is ``"completed"``, or ``"diverged"`` (with ``diverged_t`` and ``reason``) when
    the log's metadata ``run`` says the simulation ended early: then the outcome describes only
    the part before and is no result.
    """
    summary = _tipover_outcome(log, delta_F, settle)
    run = log.meta.get("run")
    if not isinstance(run, dict):
        run = {}
    if run.get("status") == "diverged":
        summary.update(status="diverged", diverged_t=run.get("t"), reason=run.get("reason"), unstable=True)
    else:
        summary["status"] = "completed"
    return summary


def _tipover_outcome(log: Log, delta_F: float, settle: float) -> dict:
    fn = log.normal_forces(true=True)
    t = log.t
    in_contact = fn >= delta_F
    full, some = np.asarray(in_contact.all(axis=1)), np.asarray(in_contact.any(axis=1))
    need = max(1, int(round(settle * log.meta["sample_rate_hz"])))
    held = np.convolve(full.astype(int), np.ones(need, int), mode="full")[:len(full)] >= need
    settled = np.flatnonzero(held)
    if len(settled) == 0:
        return {"full_contact_reached": False, "first_full_contact_t": None, "tipover": False,
                "detached": False, "tipover_intervals": [], "max_abs_en": None, "unstable": True,
                "note": "full contact was never reached"}
    k0 = int(settled[0]) - need + 1
    after = slice(k0, None)
    lost = (~full)[after] & some[after]
    detached = (~some)[after]
    intervals = flag_intervals(t[after], lost | detached)
    n = fn.shape[1]
    if n == 2:
        e_n = fn[:, 0] - fn[:, 1]
        max_en = float(np.max(np.abs(e_n[after])))
    else:
        e = np.roll(fn, -1, axis=1) - fn
        max_en = float(np.max(np.abs(e[after])))
    # Instability: the vehicle leaves the surface for good, or tilts away from it.
    R = log.rotation()
    normal = np.asarray(log.meta["surface"]["normal"], float)
    normal /= np.linalg.norm(normal)
    tilt = np.degrees(np.arccos(np.clip(-(R[:, :, 2] @ normal), -1, 1)))
    unstable = bool(detached[-max(1, int(0.5 * log.meta["sample_rate_hz"])):].all() or tilt[after].max() > 45.0)
    return {"full_contact_reached": True, "first_full_contact_t": float(t[k0]), "tipover": bool(lost.any()),
            "detached": bool(detached.any()), "tipover_intervals": intervals, "max_abs_en": max_en,
            "max_tilt_deg": float(tilt[after].max()), "unstable": unstable}
