"""End-effector wheel layouts: validation, presets, scaling and the contact points they imply."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Sequence

import numpy as np

from .errors import InputError, finite_number

__all__ = [
    "GeometryError",
    "EndEffector",
    "planar_two_wheel",
    "three_wheel",
    "four_wheel",
    "PRESETS",
    "preset",
    "support_edges",
]


class GeometryError(InputError):
    """An end-effector description is invalid; the message names the field."""


def _finite(name: str, value: float) -> float:
    return finite_number(name, value, GeometryError)


@dataclass(frozen=True)
class EndEffector:
    """N non-actuated wheels rigidly attached at the end-effector tip.

    The body frame B sits at the nominal centre of mass; z_B points from the vehicle toward the
    work surface and the tip centre is at (0, 0, h). Wheel i touches the tip plane at
    ``(r_d cos phi_i, r_d sin phi_i, h)``; its centre is ``wheel_radius`` behind that point along
    z_B. Wheels are numbered counter-clockwise about z_B.

    Parameters
    ----------
    wheel_distance : float
        r_d, distance from the tip centre to each wheel's contact point, m.
    tip_height : float
        h, distance from the CoM to the tip along z_B, m.
    wheel_angles_deg : sequence of float
        Angle of each wheel's contact point about z_B from x_B, counter-clockwise order.
    ft_offset : float
        h_ft, position of the FT sensor along z_B, m.
    wheel_radius : float
        Radius of each (omni)wheel, m.
    rolling_angles_deg : sequence of float, optional
        Direction each wheel rolls in, about z_B from x_B. Defaults to tangential
        (phi_i + 90 deg): axles radial, as on a three-omniwheel tip.
    """

    wheel_distance: float
    tip_height: float
    wheel_angles_deg: tuple[float, ...]
    ft_offset: float = 0.12
    wheel_radius: float = 0.02
    rolling_angles_deg: tuple[float, ...] | None = field(default=None)

    def __post_init__(self) -> None:
        object.__setattr__(self, "wheel_distance", _finite("wheel_distance", self.wheel_distance))
        object.__setattr__(self, "tip_height", _finite("tip_height", self.tip_height))
        object.__setattr__(self, "ft_offset", _finite("ft_offset", self.ft_offset))
        object.__setattr__(self, "wheel_radius", _finite("wheel_radius", self.wheel_radius))
        angles = self._angles("wheel_angles_deg", self.wheel_angles_deg)
        object.__setattr__(self, "wheel_angles_deg", angles)
        if self.rolling_angles_deg is not None:
            rolling = self._angles("rolling_angles_deg", self.rolling_angles_deg)
            if len(rolling) != len(angles):
                raise GeometryError(
                    f"rolling_angles_deg: {len(rolling)} values for {len(angles)} wheels"
                )
            object.__setattr__(self, "rolling_angles_deg", rolling)
        self._validate()

    @staticmethod
    def _angles(name: str, values: Sequence[float]) -> tuple[float, ...]:
        if isinstance(values, (str, bytes)) or not hasattr(values, "__len__"):
            raise GeometryError(f"{name}: expected a sequence of angles in degrees, got {values!r}")
        return tuple(_finite(f"{name}[{i}]", v) for i, v in enumerate(values))

    def _validate(self) -> None:
        n = len(self.wheel_angles_deg)
        if n < 2:
            raise GeometryError(f"wheel_angles_deg: need at least 2 wheels, got {n}")
        if self.wheel_distance <= 0:
            raise GeometryError(f"wheel_distance: must be > 0, got {self.wheel_distance}")
        if self.tip_height <= 0:
            raise GeometryError(f"tip_height: must be > 0, got {self.tip_height}")
        if self.wheel_radius <= 0:
            raise GeometryError(f"wheel_radius: must be > 0, got {self.wheel_radius}")
        if self.wheel_radius >= self.tip_height:
            raise GeometryError(
                f"wheel_radius: {self.wheel_radius} m must be smaller than tip_height "
                f"{self.tip_height} m (the wheel centre would lie behind the CoM)"
            )
        # Counter-clockwise order: successive steps in (0, 360) that add up to one turn.
        steps = [
            (self.wheel_angles_deg[(i + 1) % n] - self.wheel_angles_deg[i]) % 360.0
            for i in range(n)
        ]
        for i, step in enumerate(steps):
            if step < 1e-9 or step > 360.0 - 1e-9:
                j = (i + 1) % n
                raise GeometryError(
                    f"wheel_angles_deg: wheels {i + 1} and {j + 1} are repeated "
                    f"({self.wheel_angles_deg[i]} and {self.wheel_angles_deg[j]} deg)"
                )
        if abs(sum(steps) - 360.0) > 1e-6:
            raise GeometryError(
                f"wheel_angles_deg: wheels must be numbered counter-clockwise about z_B, got "
                f"{list(self.wheel_angles_deg)}"
            )
        if n >= 3 and _collinear(self.contact_points[:, :2]):
            raise GeometryError(f"wheel_angles_deg: the {n} contact points are collinear")

    # --- derived quantities -------------------------------------------------------------
    @property
    def n_wheels(self) -> int:
        """The number of wheels."""
        return len(self.wheel_angles_deg)

    @property
    def is_planar(self) -> bool:
        """Two wheels: the paper's planar system, living in the plane through both wheels."""
        return self.n_wheels == 2

    @property
    def wheel_angles(self) -> np.ndarray:
        """The wheels' angles about z_B, rad."""
        return np.deg2rad(np.asarray(self.wheel_angles_deg))

    @property
    def contact_points(self) -> np.ndarray:
        """(N, 3) nominal contact points in B (tip plane z_B = h), counter-clockwise."""
        phi = self.wheel_angles
        r = self.wheel_distance
        return np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full_like(phi, self.tip_height)])

    @property
    def wheel_centres(self) -> np.ndarray:
        """(N, 3) wheel centres in B, one wheel radius behind the contact points."""
        c = self.contact_points
        c[:, 2] -= self.wheel_radius
        return c

    @property
    def rolling_directions(self) -> np.ndarray:
        """(N, 3) unit rolling directions in the tip plane, in B."""
        if self.rolling_angles_deg is None:
            psi = self.wheel_angles + np.pi / 2
        else:
            psi = np.deg2rad(np.asarray(self.rolling_angles_deg))
        return np.column_stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)])

    @property
    def ft_point(self) -> np.ndarray:
        """FT-sensor mounting point in B."""
        return np.array([0.0, 0.0, self.ft_offset])

    def edge_distances(self) -> np.ndarray:
        """Distance from the tip centre to each support edge (N >= 3) or wheel (N = 2), m."""
        if self.is_planar:
            return np.linalg.norm(self.contact_points[:, :2], axis=1)
        p = self.contact_points[:, :2]
        q = np.roll(p, -1, axis=0)
        a = q - p
        cross = p[:, 0] * a[:, 1] - p[:, 1] * a[:, 0]
        return np.abs(cross) / np.linalg.norm(a, axis=1)

    # --- transformations ----------------------------------------------------------------
    def scaled(self, wheel_distance: float = 1.0, tip_height: float = 1.0) -> "EndEffector":
        """Return the same layout with r_d and h multiplied by the given factors (the design study)."""
        kr = _finite("wheel_distance factor", wheel_distance)
        kh = _finite("tip_height factor", tip_height)
        if kr <= 0 or kh <= 0:
            raise GeometryError(f"scale factors must be > 0, got r_d x {kr}, h x {kh}")
        return replace(
            self,
            wheel_distance=self.wheel_distance * kr,
            tip_height=self.tip_height * kh,
            wheel_radius=min(self.wheel_radius, 0.5 * self.tip_height * kh),
        )

    # --- log metadata -------------------------------------------------------------------
    def to_meta(self) -> dict[str, Any]:
        """Return the ``geometry`` block of the log format."""
        meta = {
            "n_wheels": self.n_wheels,
            "wheel_distance": self.wheel_distance,
            "tip_height": self.tip_height,
            "ft_offset": self.ft_offset,
            "wheel_radius": self.wheel_radius,
            "wheel_angles_deg": list(self.wheel_angles_deg),
        }
        if self.rolling_angles_deg is not None:
            meta["rolling_angles_deg"] = list(self.rolling_angles_deg)
        return meta

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any], where: str = "geometry") -> "EndEffector":
        """Build from the ``geometry`` block of a log's metadata; errors name ``where.key``."""
        if not isinstance(meta, Mapping):
            raise GeometryError(f"{where}: expected an object, got {type(meta).__name__}")
        known = {"n_wheels", "wheel_distance", "tip_height", "ft_offset", "wheel_radius",
                 "wheel_angles_deg", "rolling_angles_deg"}
        unknown = sorted(set(meta) - known)
        if unknown:
            raise GeometryError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
        for key in ("wheel_distance", "tip_height", "wheel_angles_deg"):
            if key not in meta:
                raise GeometryError(f"{where}.{key}: missing")
        kwargs = {k: meta[k] for k in known - {"n_wheels"} if k in meta}
        try:
            ee = cls(**kwargs)
        except GeometryError as exc:
            raise GeometryError(f"{where}.{exc}") from None
        if "n_wheels" in meta and int(meta["n_wheels"]) != ee.n_wheels:
            raise GeometryError(
                f"{where}.n_wheels: {meta['n_wheels']} but wheel_angles_deg lists {ee.n_wheels} wheels"
            )
        return ee


def _collinear(points: np.ndarray) -> bool:
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return bool(len(s) < 2 or s[1] <= 1e-9 * max(s[0], 1e-300))


def support_edges(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end points (E, 3) of the tip-over axes of a support of N contact points.

    For N >= 3, edge i joins point i to point i+1 (the last joins back to the first), as the
    paper's support polygon. For N = 2 (the planar system) the support is a segment and the
    tip-over axes run through each wheel perpendicular to the plane of motion; edge i passes
    through point i, oriented so that a push along z_B is inside (positive angle) for both.
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
        raise GeometryError(f"points: expected shape (N, 3) with N >= 2, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise GeometryError("points: contact points must be finite")
    if p.shape[0] >= 3:
        if _collinear(p):
            raise GeometryError(f"points: the {p.shape[0]} contact points are collinear")
        return p, np.roll(p, -1, axis=0)
    d = p[1] - p[0]
    u = np.cross([0.0, 0.0, 1.0], d)
    norm = np.linalg.norm(u)
    if norm <= 0:
        raise GeometryError("points: the two wheels coincide in the tip plane")
    u /= norm
    start = np.stack([p[0] + u, p[1] - u])
    end = np.stack([p[0] - u, p[1] + u])
    return start, end


def planar_two_wheel(wheel_distance: float = 0.084, tip_height: float = 0.3, **kw: Any) -> EndEffector:
    """Return the paper's planar system: wheel 1 at x_B = -r_d, wheel 2 at x_B = +r_d."""
    return EndEffector(wheel_distance, tip_height, (180.0, 0.0), **kw)


def three_wheel(wheel_distance: float = 0.084, tip_height: float = 0.3, **kw: Any) -> EndEffector:
    """Return the paper's platform: three omniwheels at 90, 210 and 330 deg about z_B."""
    return EndEffector(wheel_distance, tip_height, (90.0, 210.0, 330.0), **kw)


def four_wheel(wheel_distance: float = 0.084, tip_height: float = 0.3, **kw: Any) -> EndEffector:
    """Return a square four-wheel layout at 45, 135, 225 and 315 deg about z_B."""
    return EndEffector(wheel_distance, tip_height, (45.0, 135.0, 225.0, 315.0), **kw)


PRESETS = {"planar": planar_two_wheel, "3-wheel": three_wheel, "4-wheel": four_wheel}


def preset(name: str) -> EndEffector:
    """Return a preset layout by name: ``planar``, ``3-wheel`` or ``4-wheel``."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise GeometryError(f"preset: unknown layout {name!r}; known: {sorted(PRESETS)}") from None
