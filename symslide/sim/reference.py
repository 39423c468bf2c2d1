"""Push-and-slide references: approach the surface, push along z_B, slide back and forth."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["PushSlideReference", "ReferenceSample", "surface_frame"]


def surface_frame(normal) -> np.ndarray:
    """Rotation B -> W of the nominal pushing attitude: z_B = -normal, x_B as close to x_W as possible."""
    n = np.asarray(normal, dtype=float)
    z_b = -n / np.linalg.norm(n)
    ref = np.array([1.0, 0, 0]) if abs(z_b[0]) < 0.9 else np.array([0, 1.0, 0])
    x_b = ref - z_b * (ref @ z_b)
    x_b /= np.linalg.norm(x_b)
    return np.column_stack([x_b, np.cross(z_b, x_b), z_b])


def _smoothstep(s: float) -> tuple[float, float, float]:
    """Quintic 0 -> 1 with zero rate and curvature at both ends: value, d/ds, d2/ds2."""
    s = min(max(s, 0.0), 1.0)
    return (10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4,
            60 * s - 180 * s**2 + 120 * s**3)


@dataclass(frozen=True)
class ReferenceSample:
    """The reference at one time: CoM position, velocity and acceleration, push force, attitude."""

    position: np.ndarray  # (3,) W, nominal CoM
    velocity: np.ndarray  # (3,) W
    acceleration: np.ndarray  # (3,) W
    push_force: float  # N along z_B; 0 before the push starts
    attitude: np.ndarray  # (3, 3) rotation B -> W that the vehicle believes faces the surface


@dataclass(frozen=True)
class PushSlideReference:
    """The push-and-slide task of the paper's experiments and simulations.

    The position reference rises from ``standoff`` (gap between wheels and surface) to
    ``press_depth`` beyond the surface over ``approach_time``; from ``push_start`` the axial
    force reference is ``push_force``; from ``slide_start`` the reference slides along the
    surface axes ``slide_axes`` with a sinusoid of peak acceleration ``a_max`` and ``period``,
    for ``cycles`` back-and-forth cycles per axis (axes one after the other). The attitude
    reference is the nominal pushing attitude rotated by ``attitude_error_deg`` (about x_B, then
    y_B): the believed surface orientation, wrong by delta_beta on an unknown surface.
    """

    tip_height: float = 0.3
    surface_point: tuple = (0.0, 0.0, 2.0)
    surface_normal: tuple = (0.0, 0.0, -1.0)
    standoff: float = 0.15
    press_depth: float = 0.0
    approach_time: float = 3.0
    push_start: float = 3.0
    push_force: float = 10.0
    slide_start: float = 6.0
    slide_axes: tuple = ("x",)
    a_max: float = 0.5
    period: float = 4.0
    cycles: int = 2
    attitude_error_deg: tuple = (0.0, 0.0)
    wheel_radius: float = 0.02
    _frame: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        for key in ("standoff", "approach_time", "period"):
            if not getattr(self, key) > 0:
                raise ValueError(f"reference.{key}: must be > 0, got {getattr(self, key)!r}")
        for key in ("push_force", "a_max", "push_start", "slide_start", "press_depth"):
            if not (np.isfinite(getattr(self, key)) and getattr(self, key) >= 0):
                raise ValueError(f"reference.{key}: must be finite and >= 0, got {getattr(self, key)!r}")
        bad = [a for a in self.slide_axes if a not in ("x", "y")]
        if bad:
            raise ValueError(f"reference.slide_axes: expected 'x' and/or 'y', got {bad}")
        if int(self.cycles) != self.cycles or self.cycles < 0:
            raise ValueError(f"reference.cycles: a whole number >= 0, got {self.cycles!r}")
        object.__setattr__(self, "_frame", surface_frame(self.surface_normal))

    @property
    def slide_end(self) -> float:
        """The time the sliding ends, s."""
        return self.slide_start + len(self.slide_axes) * self.cycles * self.period

    def contact_position(self) -> np.ndarray:
        """Where the nominal CoM is when the aligned wheels just touch the surface."""
        n = np.asarray(self.surface_normal, float)
        n /= np.linalg.norm(n)
        return np.asarray(self.surface_point, float) + n * self.tip_height

    def attitude(self) -> np.ndarray:
        """Return the rotation B -> W that the vehicle believes faces the surface (with the attitude error)."""
        ax, ay = np.deg2rad(self.attitude_error_deg)
        cx, sx, cy, sy = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)
        Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        return self._frame @ Rx @ Ry

    def __call__(self, t: float) -> ReferenceSample:
        """Return the reference at time ``t`` (s): approach, press, then slide."""
        z_b = self._frame[:, 2]
        start = self.contact_position() - z_b * self.standoff
        travel = self.standoff + self.press_depth
        s, ds, dds = _smoothstep(t / self.approach_time)
        pos = start + z_b * travel * s
        vel = z_b * travel * ds / self.approach_time
        acc = z_b * travel * dds / self.approach_time**2
        lateral = self._slide(t)
        return ReferenceSample(pos + lateral[0], vel + lateral[1], acc + lateral[2],
                               self.push_force if t >= self.push_start else 0.0, self.attitude())

    def _slide(self, t: float):
        zero = (np.zeros(3), np.zeros(3), np.zeros(3))
        tau = t - self.slide_start
        if tau < 0 or self.cycles == 0 or t >= self.slide_end:
            return zero
        per_axis = self.cycles * self.period
        k = int(tau // per_axis)
        axis = self._frame[:, 0 if self.slide_axes[k] == "x" else 1]
        w = 2 * np.pi / self.period
        amp = self.a_max / w**2
        phase = w * (tau - k * per_axis)
        # x = A (1 - cos(w tau)): out and back once per period, at rest at both ends, with the
        # peak acceleration A w^2 = a_max (at the turning points and the ends).
        return (axis * amp * (1 - np.cos(phase)), axis * amp * w * np.sin(phase),
                axis * amp * w**2 * np.cos(phase))
