"""The low-level system: actuator delay, lag and saturation, injected wrench uncertainty, gravity compensation."""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .. import model
from ..vocabulary import PLANAR_AXES, SPATIAL_AXES, Vehicle, from_planar, to_planar

__all__ = [
    "Port",
    "UncertaintySource",
    "SPATIAL_AXES",
    "PLANAR_AXES",
    "planar_axes",
    "all_axes",
    "to_planar",
    "from_planar",
    "WrenchUncertainty",
    "FirstOrderLag",
    "DelayLine",
    "ActuatorModel",
    "LowLevelSystem",
    "ZeroOrderHold",
    "gravity_compensation",
]

# SPATIAL_AXES, PLANAR_AXES, to_planar and from_planar (the planar conventions) live in
# symslide.vocabulary; re-exported here.


@dataclass(frozen=True)
class Port:
    """A declared input or output of a block: its name, size and meaning (frame, unit)."""

    name: str
    size: int
    description: str = ""


def _ports(*declared: tuple[str, int | str, str]) -> property:
    """Return a block's ``input_ports`` or ``output_ports`` property: one (name, size, description) per port.

    A size that is a string names the block's attribute holding it (``"n_axes"``).
    """
    def ports(self) -> tuple[Port, ...]:
        return tuple(Port(name, size if isinstance(size, int) else getattr(self, size), description)
                     for name, size, description in declared)

    ports.__doc__ = "The block's ports: " + ", ".join(f"``{name}``" for name, _, _ in declared) + "."
    return property(ports)


# ---------------------------------------------------------------------------------------------
# Validation and randomness shared by the blocks (and by ``sensors``).


def _per_axis(name: str, value, n: int, *, minimum: float = -np.inf, allow_inf: bool = False) -> np.ndarray:
    """``value`` as an (n,) float array: a scalar is broadcast; errors name the field."""
    try:
        v = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number or {n} numbers, got {value!r}") from None
    if v.ndim == 0:
        v = np.full(n, float(v))
    if v.shape != (n,):
        raise ValueError(f"{name}: expected a number or {n} numbers, got {value!r}")
    if np.any(np.isnan(v)) or (not allow_inf and not np.all(np.isfinite(v))):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    if np.any(v < minimum):
        raise ValueError(f"{name}: must be >= {minimum}, got {value!r}")
    return v


def _positive(name: str, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name}: must be finite and > 0, got {value!r}")
    return value


def _count(name: str, value, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name}: must be >= {minimum}, got {value}")
    return int(value)


def _n_axes(name: str, value) -> int:
    if value not in (3, 6):
        raise ValueError(f"{name}: expected 6 (spatial) or 3 (planar: f_x, f_z, tau about -y), got {value!r}")
    return int(value)


def _generator(name: str, seed, rng, tag: str) -> np.random.Generator:
    """Return the block's random stream.

    It is ``rng`` if given, else one seeded from ``seed`` and the block's ``tag``, so that two block
    types given the same seed still draw independent noise.
    """
    if rng is not None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"{name}.rng: must be a numpy.random.Generator, got {type(rng).__name__}")
        return rng
    _count(f"{name}.seed", seed)
    return np.random.default_rng([int(seed), zlib.crc32(tag.encode())])


# ---------------------------------------------------------------------------------------------
# Axes: masks and the planar map.


def all_axes() -> np.ndarray:
    """Mask injecting all six axes (the paper's three-wheel simulations)."""
    return np.ones(6, dtype=bool)


def planar_axes() -> np.ndarray:
    """Mask of the planar system's axes: f_x, f_z and the torque about y_B (the plane's normal).

    The paper writes tau_B^sim = tau_B - [1 0 0] tau_unc; in this project's planar model the
    plane is (x_B, z_B), so the torque acting in it is the one about y_B (see ``to_planar``).
    """
    return np.array([True, False, True, False, True, False])


# ---------------------------------------------------------------------------------------------
# Uncertainty sources: each maps a time (or array of times) to (6,) or (T, 6) raw values.


class UncertaintySource(Protocol):
    """What :class:`WrenchUncertainty` samples: raw six-axis values over time, restartable."""

    def __call__(self, t) -> np.ndarray:
        """Return the raw values (6,) at a time, or (T, 6) at an array of times."""

    def reset(self) -> None:
        """Restart the source (a seeded random one redraws the same realization)."""


class _Scaled:
    def __init__(self, source, factor: np.ndarray):
        self.source, self.factor = source, factor

    def reset(self):
        self.source.reset()

    def __call__(self, t):
        return self.factor * np.asarray(self.source(t), dtype=float)


class _Constant:
    def __init__(self, bias):
        self.bias = _per_axis("WrenchUncertainty.constant: bias", bias, 6)

    def reset(self):
        pass

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        return np.broadcast_to(self.bias, t.shape + (6,)).copy()


class _Series:
    def __init__(self, times, values, interpolation, outside):
        name = "WrenchUncertainty.series"
        t = np.asarray(times, dtype=float).ravel()
        v = np.asarray(values, dtype=float)
        if t.size == 0 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError(f"{name}: t must be non-empty, finite and strictly increasing")
        if v.shape != (t.size, 6) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name}: values must be finite with shape ({t.size}, 6), got {v.shape}")
        if interpolation not in ("linear", "zoh"):
            raise ValueError(f"{name}: interpolation must be 'linear' or 'zoh', got {interpolation!r}")
        if outside not in ("hold", "zero"):
            raise ValueError(f"{name}: outside must be 'hold' or 'zero', got {outside!r}")
        self.times, self.values, self.interpolation, self.outside = t, v, interpolation, outside

    def reset(self):
        pass

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        tq = np.clip(t, self.times[0], self.times[-1]).ravel()
        # Index of the sample at or before each query; searchsorted once for all six axes.
        i = np.clip(np.searchsorted(self.times, tq, side="right") - 1, 0, self.times.size - 1)
        out = self.values[i].copy()
        if self.interpolation == "linear" and self.times.size > 1:
            j = np.minimum(i + 1, self.times.size - 1)
            span = np.where(j > i, self.times[j] - self.times[i], 1.0)
            a = ((tq - self.times[i]) / span)[:, None]
            out = (1 - a) * self.values[i] + a * self.values[j]
        if self.outside == "zero":
            out[((t < self.times[0]) | (t > self.times[-1])).ravel()] = 0.0
        return out.reshape(t.shape + (6,))


class _Bounded:
    def __init__(self, lower, upper, seed, rng, kind, walk_std, walk_dt):
        name = "WrenchUncertainty.bounded"
        self.lower = _per_axis(f"{name}: lower", lower, 6)
        self.upper = _per_axis(f"{name}: upper", upper, 6)
        if np.any(self.lower > self.upper):
            raise ValueError(f"{name}: lower must be <= upper on every axis, got {lower!r} > {upper!r}")
        if kind not in ("uniform-constant", "random-walk"):
            raise ValueError(f"{name}: kind must be 'uniform-constant' or 'random-walk', got {kind!r}")
        width = self.upper - self.lower
        # Default walk: a tenth of the set's width per sqrt(second), so it roams the set in ~100 s.
        self.walk_std = _per_axis(f"{name}: walk_std", 0.1 * width if walk_std is None else walk_std,
                                  6, minimum=0.0)
        self.walk_dt = _positive(f"{name}: walk_dt", walk_dt)
        self.kind, self.seed, self._given_rng = kind, seed, rng
        _generator(name, seed, rng, "WrenchUncertainty")  # validates seed / rng now
        self.reset()

    def reset(self):
        self._rng = _generator("WrenchUncertainty.bounded", self.seed, self._given_rng, "WrenchUncertainty")
        start = self._rng.uniform(self.lower, self.upper)
        self._grid = [start]  # walk values at k * walk_dt, extended on demand

    def _reflect(self, x):
        # Fold into [lower, upper] (mirror at the bounds) so the walk never leaves the set.
        width = self.upper - self.lower
        safe = np.where(width > 0, width, 1.0)
        y = np.mod(x - self.lower, 2 * safe)
        y = np.where(y > safe, 2 * safe - y, y)
        return np.where(width > 0, self.lower + y, self.lower)

    def _extend(self, n):
        # Generated strictly in grid order, so the values do not depend on the query pattern.
        scale = self.walk_std * np.sqrt(self.walk_dt)
        while len(self._grid) < n:
            self._grid.append(self._reflect(self._grid[-1] + scale * self._rng.standard_normal(6)))

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        if self.kind == "uniform-constant":
            return np.broadcast_to(self._grid[0], t.shape + (6,)).copy()
        s = np.maximum(t.ravel(), 0.0) / self.walk_dt
        i = np.floor(s).astype(int)
        self._extend(int(i.max(initial=0)) + 2)
        grid = np.asarray(self._grid)
        a = (s - i)[:, None]
        return ((1 - a) * grid[i] + a * grid[i + 1]).reshape(t.shape + (6,))


class WrenchUncertainty:
    """The paper's F_unc, tau_unc (in B, at the CoM) as a function of time, with an axis mask.

    Build it with ``constant``, ``series`` or ``bounded``. ``value(t)`` returns the masked
    six-axis uncertainty (f_x, f_y, f_z, tau_x, tau_y, tau_z); the low-level system subtracts it
    from the actuation wrench (the paper's f^sim = f - F_unc), ``planar(t)`` gives the same on
    the planar axes via ``to_planar``.

    Outputs: ``uncertainty`` (6), N and N m, in B.
    """

    output_ports = (Port("uncertainty", 6, "masked (F_unc, tau_unc) in B, N and N m"),)

    def __init__(self, source: UncertaintySource, mask=None, kind: str = "custom"):
        m = all_axes() if mask is None else np.asarray(mask)
        if m.shape != (6,) or m.dtype.kind not in "bi" or not np.all(np.isin(m, (0, 1))):
            raise ValueError("WrenchUncertainty.mask: expected 6 booleans (see planar_axes(), all_axes()), "
                             f"got {mask!r}")
        self.mask, self.kind, self._source = m.astype(bool), kind, source

    @classmethod
    def constant(cls, bias, mask=None) -> "WrenchUncertainty":
        """Return a constant bias (6,) on the six axes."""
        return cls(_Constant(bias), mask, "constant")

    @classmethod
    def zero(cls) -> "WrenchUncertainty":
        """No uncertainty."""
        return cls.constant(np.zeros(6))

    @classmethod
    def series(cls, t, values, interpolation: str = "linear", outside: str = "hold",
               mask=None) -> "WrenchUncertainty":
        """Return a measured time series: ``t`` (T,) strictly increasing, ``values`` (T, 6).

        Resampled onto any query time by linear interpolation or zero-order hold (the sample at
        or before the query). Outside [t_0, t_end] the end values are held (``outside="hold"``)
        or the uncertainty is zero (``outside="zero"``).
        """
        return cls(_Series(t, values, interpolation, outside), mask, "series")

    @classmethod
    def bounded(cls, lower, upper, seed: int = 0, kind: str = "uniform-constant", *, walk_std=None,
                walk_dt: float = 0.01, rng: np.random.Generator | None = None,
                mask=None) -> "WrenchUncertainty":
        """Return a member of the box [lower, upper] (6 each), drawn reproducibly from ``seed`` (or ``rng``).

        ``kind="uniform-constant"``: one uniform draw, held for the run. ``kind="random-walk"``:
        starts at a uniform draw and walks with increments N(0, walk_std^2 walk_dt) every
        ``walk_dt`` seconds (default walk_std: 0.1 (upper - lower) per sqrt(s)), mirrored at the
        bounds, linearly interpolated between its grid points. ``reset()`` redraws the same
        realization when seeded from ``seed``; with ``rng`` it continues that generator.
        """
        return cls(_Bounded(lower, upper, seed, rng, kind, walk_std, walk_dt), mask, "bounded")

    def reset(self) -> None:
        """Restart the source (a seeded random one redraws the same realization)."""
        self._source.reset()

    def scaled(self, factor) -> "WrenchUncertainty":
        """Return the same uncertainty multiplied by ``factor``.

        ``factor`` is one number or one per axis (a sensitivity study's knob).
        """
        f = _per_axis("WrenchUncertainty.scaled: factor", factor, 6, minimum=0.0)
        label = f"{f[0]:g}" if np.all(f == f[0]) else "(" + ", ".join(f"{v:g}" for v in f) + ")"
        return WrenchUncertainty(_Scaled(self._source, f), mask=self.mask, kind=f"{self.kind} x {label}")

    def as_table(self, duration: float) -> dict:
        """Return the uncertainty as data over [0, duration], for the compiled closed loop.

        ``kind`` 0 (constant: ``values`` (6,)), 1 (series, linear interpolation), 3 (series,
        zero-order hold) with ``times`` (T,) and ``values`` (T, 6) and ``outside`` (0 hold, 1
        zero), or 2 (the bounded random walk's grid: ``values`` (T, 6) at multiples of
        ``period``); ``factor`` (6,) the scale, ``mask`` (6,). Raises ValueError for a custom
        source (a Python callable has no table).
        """
        src, factor = self._source, np.ones(6)
        if isinstance(src, _Scaled):
            src, factor = src.source, src.factor
        table = {"factor": np.asarray(factor, dtype=float), "mask": self.mask.astype(float), "outside": 0,
                 "period": 0.0, "times": np.zeros(0)}
        if isinstance(src, _Constant):
            return {**table, "kind": 0, "values": src.bias.copy()}
        if isinstance(src, _Bounded):
            src.reset()
            if src.kind == "uniform-constant":
                return {**table, "kind": 0, "values": np.asarray(src._grid[0], dtype=float).copy()}
            src._extend(int(np.floor(max(duration, 0.0) / src.walk_dt)) + 3)
            return {**table, "kind": 2, "values": np.asarray(src._grid, dtype=float), "period": src.walk_dt}
        if isinstance(src, _Series):
            return {**table, "kind": 1 if src.interpolation == "linear" else 3, "times": src.times.copy(),
                    "values": src.values.copy(), "outside": int(src.outside == "zero")}
        raise ValueError(f"WrenchUncertainty ({self.kind}): a custom source has no table for the compiled "
                         "closed loop; use constant, series or bounded")

    def raw(self, t) -> np.ndarray:
        """Unmasked values at time(s) ``t``: (6,) or (T, 6)."""
        return np.asarray(self._source(t), dtype=float)

    def value(self, t) -> np.ndarray:
        """Masked values at time(s) ``t``: (6,) or (T, 6)."""
        return self.raw(t) * self.mask

    __call__ = value

    def planar(self, t) -> np.ndarray:
        """Masked values on the planar axes (f_x, f_z, tau about -y_B): (3,) or (T, 3)."""
        return to_planar(self.value(t))


# ---------------------------------------------------------------------------------------------
# Elementary blocks.


@dataclass(eq=False)
class _SignalBlock:
    """A signal block: one input ``u`` and one output ``y`` of ``size`` entries, starting at ``initial``.

    ``initial`` is keyword-only and broadcast to ``size``; a subclass checks its own fields after
    ``super().__post_init__()``.
    """

    size: int
    initial: float | tuple | np.ndarray = field(default=0.0, kw_only=True)

    input_ports = _ports(("u", "size", ""))
    output_ports = _ports(("y", "size", ""))

    def __post_init__(self):
        block = type(self).__name__
        self.size = _count(f"{block}.size", self.size)
        self.initial = _per_axis(f"{block}.initial", self.initial, self.size)


@dataclass(eq=False)
class FirstOrderLag(_SignalBlock):
    """y' = (u - y) / T per axis, discretized exactly for an input held over each step.

    ``step(u)`` advances one ``dt`` and returns y at the end of the step:
    y+ = a y + (1 - a) u with a = exp(-dt / T), so a step input gives 1 - exp(-t/T) exactly at
    the sample times. T = 0 passes the input through. ``lower``/``upper`` clamp the state itself
    (what a saturating actuator does: it never winds up beyond its limits).

    Inputs: ``u`` (size). Outputs: ``y`` (size). State: y.
    """

    dt: float = 1e-3
    time_constant: float | tuple | np.ndarray = 0.0
    lower: float | tuple | np.ndarray = -np.inf
    upper: float | tuple | np.ndarray = np.inf
    _a: np.ndarray = field(init=False, repr=False)
    state: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        super().__post_init__()
        self.dt = _positive("FirstOrderLag.dt", self.dt)
        self.time_constant = _per_axis("FirstOrderLag.time_constant", self.time_constant, self.size, minimum=0.0)
        self.lower = _per_axis("FirstOrderLag.lower", self.lower, self.size, allow_inf=True)
        self.upper = _per_axis("FirstOrderLag.upper", self.upper, self.size, allow_inf=True)
        if np.any(self.lower > self.upper):
            raise ValueError(f"FirstOrderLag.lower: must be <= upper on every axis, got {self.lower} > {self.upper}")
        with np.errstate(divide="ignore"):
            self._a = np.where(self.time_constant > 0, np.exp(-self.dt / self.time_constant), 0.0)
        self.reset()

    @property
    def coefficient(self) -> np.ndarray:
        """A = exp(-dt / T) per axis (0 where T = 0): y+ = a y + (1 - a) u."""
        return self._a.copy()

    def reset(self, initial=None) -> None:
        """Set the state to ``initial`` (default the ``initial`` field), clamped to the limits."""
        y0 = self.initial if initial is None else _per_axis("FirstOrderLag.reset: initial", initial, self.size)
        self.state = np.clip(y0, self.lower, self.upper)

    def step(self, u) -> np.ndarray:
        """Advance one ``dt`` with the input ``u`` held; return y at the end of the step."""
        u = np.asarray(u, dtype=float)
        self.state = np.clip(self._a * self.state + (1.0 - self._a) * u, self.lower, self.upper)
        return self.state.copy()


@dataclass(eq=False)
class DelayLine(_SignalBlock):
    """Pure delay of ``steps`` samples.

    The output at call k is the input of call k - steps (``initial`` before that). ``steps = 0``
    passes the input through.

    Inputs: ``u`` (size). Outputs: ``y`` (size). State: the last ``steps`` inputs.
    """

    steps: int = 0
    _buffer: np.ndarray = field(init=False, repr=False)
    _head: int = field(init=False, repr=False)

    def __post_init__(self):
        super().__post_init__()
        self.steps = _count("DelayLine.steps", self.steps)
        self.reset()

    def reset(self) -> None:
        """Fill the line with ``initial``."""
        self._buffer = np.tile(self.initial, (self.steps, 1))
        self._head = 0

    def step(self, u) -> np.ndarray:
        """Push the input ``u``; return the input of ``steps`` calls ago."""
        u = np.array(u, dtype=float)
        if self.steps == 0:
            return u
        out = self._buffer[self._head].copy()  # ring buffer: the oldest entry is at the head
        self._buffer[self._head] = u
        self._head = (self._head + 1) % self.steps
        return out


@dataclass(eq=False)
class ZeroOrderHold(_SignalBlock):
    """Holds a slower block's output for ``period_steps`` plant steps.

    A controller at 100 Hz on a 1 kHz plant is held for 10. ``due`` says whether the next
    ``step`` latches a new value; the caller evaluates the controller only then.

    Inputs: ``u`` (size, read only when due). Outputs: ``y`` (size). State: held value, counter.
    """

    period_steps: int = 10
    held: np.ndarray = field(init=False, repr=False)
    _k: int = field(init=False, repr=False)

    def __post_init__(self):
        super().__post_init__()
        self.period_steps = _count("ZeroOrderHold.period_steps", self.period_steps, minimum=1)
        self.reset()

    @classmethod
    def from_rates(cls, size: int, plant_dt: float, control_dt: float, **kw) -> "ZeroOrderHold":
        """Return the hold for a controller period ``control_dt`` that must be a whole number of plant steps."""
        ratio = _positive("ZeroOrderHold.control_dt", control_dt) / _positive("ZeroOrderHold.plant_dt", plant_dt)
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ValueError(f"ZeroOrderHold.control_dt: {control_dt} is not a whole multiple of plant_dt {plant_dt}")
        return cls(size, int(round(ratio)), **kw)

    @property
    def due(self) -> bool:
        """Tell whether the next :meth:`step` latches a new input."""
        return self._k % self.period_steps == 0

    def reset(self) -> None:
        """Hold ``initial`` and restart the counter (the next step is due)."""
        self.held, self._k = np.array(self.initial, dtype=float), 0  # a copy

    def step(self, u=None) -> np.ndarray:
        """Advance one plant step, latching ``u`` when due; return the held value.

        Raises
        ------
        ValueError
            When a new input is due and ``u`` is None.
        """
        if self.due:
            if u is None:
                raise ValueError(f"ZeroOrderHold.step: a new input is due at step {self._k}")
            self.held = _per_axis("ZeroOrderHold.step: u", u, self.size)
        self._k += 1
        return self.held.copy()


# ---------------------------------------------------------------------------------------------
# Actuators and the low-level system.


@dataclass(eq=False)
class ActuatorModel:
    """What the propulsion system produces for a commanded wrench.

    Delay, first-order lag,
    saturation, per axis, at the plant rate.

    Parameters
    ----------
    n_axes : {6, 3}
        Spatial (f, tau in B) or planar (f_x, f_z, tau about -y_B).
    dt : float
        Plant step, s.
    time_constant : float or (n_axes,)
        Lag time constant per axis, s (0: none).
    delay_steps : int
        Pure delay in plant steps, applied to the command first.
    lower, upper : float or (n_axes,)
        Saturation of the wrench actually produced (N, N m); +-inf: none. The paper's planar
        study saturates the torque at +-5 N m (``with_torque_limit``).

    Inputs: ``command`` (n_axes). Outputs: ``produced`` (n_axes). State: delay buffer, lag state.
    """

    n_axes: int = 6
    dt: float = 1e-3
    time_constant: float | tuple | np.ndarray = 0.0
    delay_steps: int = 0
    lower: float | tuple | np.ndarray = -np.inf
    upper: float | tuple | np.ndarray = np.inf
    _delay: DelayLine = field(init=False, repr=False)
    _lag: FirstOrderLag = field(init=False, repr=False)

    def __post_init__(self):
        n = self.n_axes = _n_axes("ActuatorModel.n_axes", self.n_axes)
        self.dt = _positive("ActuatorModel.dt", self.dt)
        self.time_constant = _per_axis("ActuatorModel.time_constant", self.time_constant, n, minimum=0.0)
        self.delay_steps = _count("ActuatorModel.delay_steps", self.delay_steps)
        self.lower = _per_axis("ActuatorModel.lower", self.lower, n, allow_inf=True)
        self.upper = _per_axis("ActuatorModel.upper", self.upper, n, allow_inf=True)
        if np.any(self.lower > self.upper):
            raise ValueError(f"ActuatorModel.lower: must be <= upper on every axis, got {self.lower} > {self.upper}")
        self._delay = DelayLine(n, self.delay_steps)
        self._lag = FirstOrderLag(n, self.dt, self.time_constant, self.lower, self.upper)

    @classmethod
    def with_torque_limit(cls, tau_max: float, n_axes: int = 6, **kw) -> "ActuatorModel":
        """Torque axes saturated at +-``tau_max``, forces unlimited (the paper's +-5 N m)."""
        tau_max = _positive("ActuatorModel.tau_max", tau_max)
        limit = np.full(_n_axes("ActuatorModel.n_axes", n_axes), np.inf)
        limit[slice(3, 6) if n_axes == 6 else slice(2, 3)] = tau_max
        return cls(n_axes=n_axes, lower=-limit, upper=limit, **kw)

    input_ports = _ports(("command", "n_axes", "commanded wrench in B, gravity compensation included"))
    output_ports = _ports(("produced", "n_axes", "wrench produced by the propulsion, in B"))

    @property
    def produced(self) -> np.ndarray:
        """The wrench the propulsion produces now (the lag's state, a copy)."""
        return self._lag.state.copy()

    @property
    def lag_coefficient(self) -> np.ndarray:
        """The lag's a = exp(-dt / T) per axis (see FirstOrderLag)."""
        return self._lag.coefficient

    def reset(self, initial=None) -> None:
        """Empty the delay line; start the lag at ``initial``.

        ``initial`` defaults to zero; set it to the hover wrench to start a run in trimmed
        flight.
        """
        self._delay.initial = np.zeros(self.n_axes) if initial is None else \
            _per_axis("ActuatorModel.reset: initial", initial, self.n_axes)
        self._delay.reset()
        self._lag.reset(self._delay.initial)

    def step(self, command) -> np.ndarray:
        """Advance one plant step with ``command`` held; return the wrench produced over it.

        That is the lag's value at the end of the step, as the plant's semi-implicit step uses
        end-of-step velocities.
        """
        command = _per_axis("ActuatorModel.step: command", command, self.n_axes)
        return self._lag.step(self._delay.step(command))


@dataclass(eq=False)
class LowLevelSystem:
    """The real low-level system as the high-level controller sees it.

    Its commanded wrench in,
    the wrench acting on the plant out.

        applied(t_k) = saturate(lag(delay(command)))_k - mask * unc(t_k)

    in that order because the delay is transport (bus, allocation) of the set-point before any
    physics, the lag is the rotors' and tilt arms' response to that set-point, the saturation
    bounds what the propulsion can physically produce (it clamps the lag's state, so nothing
    winds up beyond the limits), and the uncertainty comes last and bypasses all three because
    the paper identifies it as measured-minus-estimated wrench of the whole real system (CoM
    offset, thrust-model and state-estimation errors) and injects it directly on the actuation
    wrenches, f^sim = f - F_unc. Planar systems (``n_axes = 3``) receive the uncertainty on
    (f_x, f_z, tau about -y_B) via ``to_planar``. The command carries gravity compensation
    already (the controller adds ``gravity_compensation``).

    Inputs: ``command`` (n_axes). Outputs: ``applied`` (n_axes); also ``produced`` and
    ``injected`` of the last step. State: the actuator's, the step counter.
    """

    actuator: ActuatorModel = field(default_factory=ActuatorModel)
    uncertainty: WrenchUncertainty = field(default_factory=WrenchUncertainty.zero)
    t0: float = 0.0

    def __post_init__(self):
        if not isinstance(self.actuator, ActuatorModel):
            raise ValueError(f"LowLevelSystem.actuator: expected an ActuatorModel, got {type(self.actuator).__name__}")
        if not isinstance(self.uncertainty, WrenchUncertainty):
            raise ValueError("LowLevelSystem.uncertainty: expected a WrenchUncertainty, got "
                             f"{type(self.uncertainty).__name__}")
        if not np.isfinite(self.t0):
            raise ValueError(f"LowLevelSystem.t0: must be finite, got {self.t0!r}")
        self.t0 = float(self.t0)
        self.reset()

    @property
    def n_axes(self) -> int:
        """The number of wrench axes (6 spatial, 3 planar)."""
        return self.actuator.n_axes

    @property
    def dt(self) -> float:
        """The plant time step, s."""
        return self.actuator.dt

    @property
    def input_ports(self):
        """The system's input: the actuator's commanded wrench."""
        return self.actuator.input_ports

    output_ports = _ports(("applied", "n_axes", "wrench acting on the plant, in B"),
                          ("produced", "n_axes", "actuator output before the uncertainty"),
                          ("injected", "n_axes", "mask * uncertainty subtracted this step"))

    def reset(self, initial=None) -> None:
        """Restart the actuator (its lag at ``initial``, default zero) and the uncertainty."""
        self.actuator.reset(initial)
        self.uncertainty.reset()
        self.k = 0
        self.produced = self.actuator.produced
        self.injected = np.zeros(self.n_axes)
        self.applied = self.produced - self.injected

    def step(self, command, t: float | None = None) -> np.ndarray:
        """Advance one plant step with ``command`` (n_axes) held; return the applied wrench.

        One plant step: ``command`` (n_axes) held over it; ``t`` defaults to t0 + k dt, the
        start of the step, where the uncertainty is sampled.
        """
        t = self.t0 + self.k * self.dt if t is None else float(t)
        self.produced = self.actuator.step(command)
        unc = self.uncertainty.value(t)
        self.injected = unc if self.n_axes == 6 else to_planar(unc)
        self.applied = self.produced - self.injected
        self.k += 1
        return self.applied.copy()


def gravity_compensation(attitude, vehicle: Vehicle = Vehicle(), com_offset=None) -> np.ndarray:
    """Return the wrench that cancels the model's gravity term G: add it to the commanded wrench.

    ``attitude`` is a quaternion B -> W (w, x, y, z) for the spatial model (returns (6,)) or the
    planar body angle theta about -y (returns (3,)). G comes from ``rigid_body_spatial`` /
    ``rigid_body_planar`` with the nominal CoM, ``com_offset = 0`` (the controller does not know
    the true one; pass an identified offset, (3,) in B, to compensate it too).
    """
    r_c = np.zeros(3) if com_offset is None else _per_axis("gravity_compensation: com_offset", com_offset, 3)
    att = np.asarray(attitude, dtype=float)
    if att.size == 1:
        J = np.asarray(vehicle.inertia, dtype=float)
        _, _, G = model.function("rigid_body_planar")(np.zeros(3), float(att), vehicle.mass, J[1, 1],
                                                      r_c[[0, 2]], vehicle.gravity)
    elif att.shape == (4,):
        _, _, G = model.function("rigid_body_spatial")(np.zeros(6), att, vehicle.mass,
                                                       vehicle.inertia_entries, r_c, vehicle.gravity)
    else:
        raise ValueError(f"gravity_compensation: attitude must be a quaternion (4,) or an angle, got shape {att.shape}")
    return np.asarray(G, dtype=float).ravel()
