"""Sensors: wheel pressure sensors, the FT sensor, and the momentum-based external wrench observer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import model
from ..geometry import EndEffector
from ..vocabulary import matvec
from .lowlevel import (
    DelayLine,
    FirstOrderLag,
    Port,
    _count,
    _n_axes,
    _per_axis,
    _ports,
    _positive,
    from_planar,
    to_planar,
)
from .noise import CounterNormal
from .plant import StepInfo, Vehicle

__all__ = ["PressureSensors", "FTSensor", "MomentumObserver"]


class _NoiseStreamMixin:
    @property
    def noise_stream(self):
        """The block's noise source.

        Its numpy Generator (``rng``) or its counter-based stream
        (:class:`~symslide.sim.noise.CounterNormal`: key and draw counter, as the compiled loop
        draws it).
        """
        return self._rng


def _noise_stream(name: str, seed, rng, tag: str):
    """Return the block's noise source.

    ``rng`` (a numpy Generator) if given, else the counter-based stream of
    (``seed``, ``tag``), which the compiled closed loop draws identically.
    """
    if rng is not None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"{name}.rng: must be a numpy.random.Generator, got {type(rng).__name__}")
        return rng
    _count(f"{name}.seed", seed)
    return CounterNormal(int(seed), tag)


def _normal_forces(source) -> np.ndarray:
    return np.asarray(source.normal_forces if isinstance(source, StepInfo) else source, dtype=float)


@dataclass(eq=False)
class PressureSensors(_NoiseStreamMixin):
    """One pressure sensor under each wheel, read once per plant step.

    Per wheel: reading = gain f_n + bias; plus Gaussian noise with
    sigma = sqrt((noise_fraction |reading|)^2 + noise_floor^2) (the paper's 10 % of the reading,
    and an independent absolute floor); clipped at 0, because a pressure sensor cannot read a
    negative load (noise on a lightly loaded or lifted wheel would otherwise report pull); then
    an optional first-order filter (the acquisition's low-pass, acting on the noisy reading)
    and an optional delay.

    Parameters
    ----------
    n_wheels : int
    dt : float
        Plant step, s.
    gain, bias : float or (n_wheels,)
        Calibration error: reading = gain f_n + bias, N.
    noise_fraction : float or (n_wheels,)
        Noise sigma as a fraction of |reading| (paper: 0.10).
    noise_floor : float or (n_wheels,)
        Absolute noise sigma, N, independent of the reading.
    time_constant : float or (n_wheels,)
        First-order filter, s (0: none).
    delay_steps : int
        Delay in plant steps.
    seed, rng
        Noise stream: ``rng`` (a numpy Generator) if given (``reset`` then continues it), else
        the counter-based stream of ``seed`` (:mod:`symslide.sim.noise`; ``reset`` replays the
        same noise, and the compiled closed loop draws the same).

    Inputs: ``normal_forces`` (n_wheels, N; or a StepInfo). Outputs: ``pressure`` (n_wheels, N).
    State: filter, delay line, noise stream.
    """

    n_wheels: int
    dt: float = 1e-3
    gain: float | tuple | np.ndarray = 1.0
    bias: float | tuple | np.ndarray = 0.0
    noise_fraction: float | tuple | np.ndarray = 0.10
    noise_floor: float | tuple | np.ndarray = 0.0
    time_constant: float | tuple | np.ndarray = 0.0
    delay_steps: int = 0
    seed: int = 0
    rng: np.random.Generator | None = None
    _filter: FirstOrderLag = field(init=False, repr=False)
    _delay: DelayLine = field(init=False, repr=False)
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self):
        n = self.n_wheels = _count("PressureSensors.n_wheels", self.n_wheels, minimum=1)
        self.dt = _positive("PressureSensors.dt", self.dt)
        self.gain = _per_axis("PressureSensors.gain", self.gain, n)
        self.bias = _per_axis("PressureSensors.bias", self.bias, n)
        self.noise_fraction = _per_axis("PressureSensors.noise_fraction", self.noise_fraction, n, minimum=0.0)
        self.noise_floor = _per_axis("PressureSensors.noise_floor", self.noise_floor, n, minimum=0.0)
        self.time_constant = _per_axis("PressureSensors.time_constant", self.time_constant, n, minimum=0.0)
        self.delay_steps = _count("PressureSensors.delay_steps", self.delay_steps)
        self._filter = FirstOrderLag(n, self.dt, self.time_constant)
        self._delay = DelayLine(n, self.delay_steps)
        self.reset()

    @classmethod
    def for_geometry(cls, geometry: EndEffector, **kw) -> "PressureSensors":
        """Build the sensors of a geometry's wheels (``kw``: the other fields)."""
        return cls(geometry.n_wheels, **kw)

    input_ports = _ports(("normal_forces", "n_wheels", "true normal force per wheel, N"))
    output_ports = _ports(("pressure", "n_wheels", "measured normal force per wheel, N, >= 0"))

    def reset(self) -> None:
        """Restart the noise, empty the filter and the delay line."""
        self._rng = _noise_stream("PressureSensors", self.seed, self.rng, "PressureSensors")
        self._filter.reset()
        self._delay.reset()

    @property
    def filter_coefficient(self) -> np.ndarray:
        """The acquisition filter's a = exp(-dt / T) per wheel (see FirstOrderLag)."""
        return self._filter.coefficient

    def sigma(self, reading) -> np.ndarray:
        """Noise standard deviation for a noise-free ``reading`` (n_wheels,)."""
        return np.hypot(self.noise_fraction * np.abs(reading), self.noise_floor)

    def measure(self, normal_forces) -> np.ndarray:
        """Advance one plant step; ``normal_forces`` (n_wheels,) or the plant's StepInfo."""
        f = _normal_forces(normal_forces)
        if f.shape != (self.n_wheels,):
            raise ValueError(f"PressureSensors.measure: expected {self.n_wheels} normal forces, got shape {f.shape}")
        reading = np.asarray(self.gain) * f + self.bias  # (arrays since __post_init__)
        noisy = np.maximum(reading + self.sigma(reading) * self._rng.standard_normal(self.n_wheels), 0.0)
        return self._delay.step(self._filter.step(noisy))


@dataclass(eq=False)
class FTSensor(_NoiseStreamMixin):
    """The 6-axis FT sensor between vehicle and end-effector, at (0, 0, h_ft) in B, axes of B.

    It reads the contact wrench about its mounting point: the force of the surface on the wheels
    and its torque about that point. The end-effector is taken massless, so nothing of its
    inertia or weight appears. Planar (``n_axes = 3``): (f_x, f_z, tau about -y_B).

    Inputs: ``contact`` (the plant's StepInfo). Outputs: ``wrench`` (n_axes, N and N m).
    State: noise stream.
    """

    ft_offset: float = 0.12
    n_axes: int = 6
    bias: float | tuple | np.ndarray = 0.0
    noise_std: float | tuple | np.ndarray = 0.0
    seed: int = 0
    rng: np.random.Generator | None = None
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self):
        try:
            self.ft_offset = float(self.ft_offset)
        except (TypeError, ValueError):
            raise ValueError(f"FTSensor.ft_offset: expected a number, got {self.ft_offset!r}") from None
        if not np.isfinite(self.ft_offset):
            raise ValueError(f"FTSensor.ft_offset: must be finite, got {self.ft_offset!r}")
        n = self.n_axes = _n_axes("FTSensor.n_axes", self.n_axes)
        self.bias = _per_axis("FTSensor.bias", self.bias, n)
        self.noise_std = _per_axis("FTSensor.noise_std", self.noise_std, n, minimum=0.0)
        self.reset()

    @classmethod
    def for_geometry(cls, geometry: EndEffector, **kw) -> "FTSensor":
        """Build the sensor of a geometry, mounted at its ``h_ft`` (``kw``: the other fields)."""
        kw.setdefault("n_axes", 3 if geometry.is_planar else 6)
        return cls(float(geometry.ft_point[2]), **kw)

    @property
    def point(self) -> np.ndarray:
        """The mounting point in B, (0, 0, -h_ft)."""
        return np.array([0.0, 0.0, self.ft_offset])

    input_ports = _ports(("contact", 1, "the plant step's StepInfo"))
    output_ports = _ports(("wrench", "n_axes", "contact wrench about the mounting point, B axes"))

    def reset(self) -> None:
        """Restart the noise."""
        self._rng = _noise_stream("FTSensor", self.seed, self.rng, "FTSensor")

    def measure(self, info: StepInfo) -> np.ndarray:
        """Return the measured contact wrench (6,) at the CoM for a plant step's ``info``."""
        w = info.wrench_at(self.point)
        w = w if self.n_axes == 6 else to_planar(w)
        return w + self.bias + self.noise_std * self._rng.standard_normal(self.n_axes)

    def at_com(self, measurement) -> np.ndarray:
        """Return the paper's transport to O_B: tau^CoM = tau_meas + F_meas x p_ft, p_ft = (0, 0, -h_ft)."""
        m = np.asarray(measurement, dtype=float)
        w = m if self.n_axes == 6 else from_planar(m)
        out = np.concatenate([w[:3], w[3:] + np.cross(w[:3], -self.point)])
        return out if self.n_axes == 6 else to_planar(out)


@dataclass(eq=False)
class MomentumObserver(_NoiseStreamMixin):
    """Generalized-momentum observer of the external wrench (De Luca; Haddadin), in B.

    With the body-frame Newton-Euler model M nu' + Cv + G = w_a + w_e and M constant in B, the
    momentum p = M nu obeys p' = w_a + w_e - Cv - G, so the residual

        r = K_o (p - p_0 - int (w_a - Cv - G + r) dt)

    obeys r' = K_o (w_e - r): a first-order estimate of w_e with time constant 1 / K_o. M, Cv
    and G come from the derived model (``rigid_body_spatial`` / ``rigid_body_planar``) for the
    believed ``vehicle``. Discretized at the plant rate with the integral as a forward sum and
    the gain K_d = (1 - exp(-K_o dt)) / dt (-> K_o as dt -> 0), so that when the plant takes
    the same forward step the error decays exactly as exp(-K_o t) at the samples.

    ``w_a`` must be the *commanded* (believed) wrench: the true one is unknown on the real
    system. Whatever the low-level system does differently (lag, saturation, thrust-model error,
    the injected uncertainty) and whatever the believed model misses (a CoM offset) therefore
    shows up in the estimate as part of w_e; this is how the paper's F_unc = F_meas - F_est
    arises. Bias and noise are added to the output only, not fed back into the residual.

    Inputs: ``state`` (plant state: 13 spatial, 6 planar), ``commanded_wrench`` (n_axes).
    Outputs: ``external_wrench`` (n_axes). State: p_0, the integral, r.
    """

    vehicle: Vehicle = field(default_factory=Vehicle)
    n_axes: int = 6
    dt: float = 1e-3
    gain: float = 30.0
    bias: float | tuple | np.ndarray = 0.0
    noise_std: float | tuple | np.ndarray = 0.0
    seed: int = 0
    rng: np.random.Generator | None = None
    residual: np.ndarray = field(init=False, repr=False)
    _p0: np.ndarray | None = field(init=False, repr=False)
    _integral: np.ndarray = field(init=False, repr=False)
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.vehicle, Vehicle):
            raise ValueError(f"MomentumObserver.vehicle: expected a Vehicle, got {type(self.vehicle).__name__}")
        n = self.n_axes = _n_axes("MomentumObserver.n_axes", self.n_axes)
        self.dt = _positive("MomentumObserver.dt", self.dt)
        self.gain = _positive("MomentumObserver.gain", self.gain)
        self.bias = _per_axis("MomentumObserver.bias", self.bias, n)
        self.noise_std = _per_axis("MomentumObserver.noise_std", self.noise_std, n, minimum=0.0)
        self._rb = model.function("rigid_body_spatial" if n == 6 else "rigid_body_planar")
        self.reset()

    @property
    def discrete_gain(self) -> float:
        """K_d = (1 - exp(-K_o dt)) / dt, the gain on the momentum residual per step, 1/s."""
        return -np.expm1(-self.gain * self.dt) / self.dt

    @property
    def input_ports(self):
        """The block's inputs: the state and the applied wrench."""
        return (Port("state", 13 if self.n_axes == 6 else 6, "plant state"),
                Port("commanded_wrench", self.n_axes, "believed actuation wrench w_a in B"))

    @property
    def output_ports(self):
        """The block's output: the estimated external wrench."""
        return (Port("external_wrench", self.n_axes, "estimated w_e at O_B, in B"),)

    def reset(self, x0=None) -> None:
        """Forget the past; the first ``step`` (or ``x0``) sets p_0 = M nu_0 and r = 0."""
        self._rng = _noise_stream("MomentumObserver", self.seed, self.rng, "MomentumObserver")
        self._integral = np.zeros(self.n_axes)
        self.residual = np.zeros(self.n_axes)
        self._p0 = None if x0 is None else self._terms(x0)[0]

    def _terms(self, x):
        """(p, Cv + G) at state x, from the derived model."""
        x = np.asarray(x, dtype=float)
        v = self.vehicle
        r_c = np.asarray(v.com_offset, dtype=float)
        if self.n_axes == 6:
            if x.shape != (13,):
                raise ValueError(f"MomentumObserver.step: expected a spatial state (13,), got shape {x.shape}")
            nu = x[7:]
            M, Cv, G = self._rb(nu, x[3:7], v.mass, v.inertia_entries, r_c, v.gravity)
        else:
            if x.shape != (6,):
                raise ValueError(f"MomentumObserver.step: expected a planar state (6,), got shape {x.shape}")
            nu = x[3:]
            J = np.asarray(v.inertia, dtype=float)
            M, Cv, G = self._rb(nu, x[2], v.mass, J[1, 1], r_c[[0, 2]], v.gravity)
        return matvec(M, nu), np.asarray(Cv).ravel() + np.asarray(G).ravel()

    def step(self, x, w_commanded) -> np.ndarray:
        """Estimate at the state ``x`` (step k), then account for ``w_commanded`` held over step k.

        The estimate depends on the inputs of steps before k only, so a controller may use it
        to compute this step's command without an algebraic loop.
        """
        w_a = _per_axis("MomentumObserver.step: w_commanded", w_commanded, self.n_axes)
        p, bias = self._terms(x)
        if self._p0 is None:
            self._p0 = p
        self.residual = self.discrete_gain * (p - self._p0 - self._integral)
        self._integral = self._integral + self.dt * (w_a - bias + self.residual)
        return self.residual + self.bias + self.noise_std * self._rng.standard_normal(self.n_axes)
