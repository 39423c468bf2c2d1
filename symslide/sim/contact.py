"""Contact and surface parameters, and the complementarity problem of one time step.

Velocity-level time stepping after Stewart-Trinkle and Anitescu-Potra: with the free velocity
nu* = nu + h M^-1 (w - C nu - g), the impulses (lambda_n, beta) and the slack s solve

    0 <= lambda_n  _|_  J_n nu+ + phi(gap, lambda_n)           >= 0
    0 <= beta      _|_  D^T nu+ + E s                          >= 0
    0 <= s         _|_  lambda_n - E^T beta                    >= 0

with nu+ = nu* + M^-1 (J_n^T lambda_n + D beta). D holds, per wheel, friction directions
mu_roll cos(phi_j) t1 + mu_lat sin(phi_j) t2: a polygon inscribed in the (anisotropic) Coulomb
ellipse, so the friction impulse lies in the cone mu * lambda_n. Rigid contact uses
phi = gamma gap / h (position stabilization: no penetration at the next step when gamma = 1);
compliant contact regularizes it with the implicit spring-damper
phi = k gap / (k h + c) + lambda_n / (h (k h + c)), so that f_n = -k gap' - c gap_rate' at the
end of the step when the wheel is pressed (gap' = gap + h gap_rate').
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .lcp import LCPError, LCPResult, complementarity_residual, solve_lcp

__all__ = ["Surface", "ContactParams", "ContactProblem", "ContactSolution", "MODES", "friction_polygon",
           "body_axis_offsets", "damping_for_ratio", "damping_ratio"]

MODES = ("separated", "sticking", "sliding")


def damping_for_ratio(stiffness, zeta, mass, n_wheels: int):
    """Return the per-wheel damping c = 2 zeta sqrt(k m / N): each wheel's normal mode carries m / N.

    Every argument but ``n_wheels`` may be an array (broadcast); :func:`damping_ratio` is the inverse.
    """
    return 2.0 * zeta * np.sqrt(stiffness * mass / n_wheels)


def damping_ratio(damping, stiffness, mass, n_wheels: int):
    """Return zeta = c / (2 sqrt(k m / N)), the damping ratio of each wheel's normal mode."""
    return damping / (2.0 * np.sqrt(stiffness * mass / n_wheels))


@dataclass(frozen=True)
class Surface:
    """A flat work surface: a point on it and its outward normal (toward the vehicle), in W."""

    point: tuple[float, float, float] = (0.0, 0.0, 2.0)
    normal: tuple[float, float, float] = (0.0, 0.0, -1.0)

    def __post_init__(self):
        for key in ("point", "normal"):
            v = np.asarray(getattr(self, key), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"surface.{key}: expected three finite numbers, got {getattr(self, key)!r}")
        if np.linalg.norm(self.normal) < 1e-12:
            raise ValueError(f"surface.normal: zero length {self.normal!r}")

    @property
    def unit_normal(self) -> np.ndarray:
        """Return the outward normal scaled to unit length."""
        n = np.asarray(self.normal, dtype=float)
        return n / np.linalg.norm(n)


@dataclass(frozen=True)
class ContactParams:
    """How wheels meet the surface.

    Parameters
    ----------
    mode : {"rigid", "compliant"}
    stiffness, damping : float or per-wheel sequence
        Compliant contact: normal stiffness N/m and damping N s/m per wheel.
    mu_roll, mu_lateral : float or per-wheel sequence
        Effective Coulomb coefficients along the rolling direction and across it (an omniwheel
        resists little either way; a plain wheel resists much more across).
    friction_directions : int
        Edges of the friction polygon per wheel (spatial; the planar model uses 2).
    polygon_offset_deg : float or per-wheel sequence
        Spatial: rotation of each wheel's friction polygon from its rolling direction, deg (0: the
        first vertex along it). Sliding along a vertex meets the full coefficient straight
        against the motion; between two vertices the force leans to the nearer one, a side force
        and a yaw moment the Coulomb ellipse does not have (up to sin(180/K deg) of the friction).
        :func:`body_axis_offsets` puts vertices along the body axes, the directions a
        push-and-slide task slides in.
    stabilization : float
        Rigid mode: fraction of the gap closed per step (1: no penetration at the next step).
    activation_margin : float
        Wheels with gap below this (m) enter the complementarity problem.
    """

    mode: str = "rigid"
    stiffness: float | tuple = 1e4
    damping: float | tuple = 50.0
    mu_roll: float | tuple = 0.05
    mu_lateral: float | tuple = 0.05
    friction_directions: int = 8
    polygon_offset_deg: float | tuple = 0.0
    stabilization: float = 1.0
    activation_margin: float = 0.01

    def __post_init__(self):
        if self.mode not in ("rigid", "compliant"):
            raise ValueError(f"contact.mode: expected 'rigid' or 'compliant', got {self.mode!r}")
        for key in ("stiffness", "damping", "mu_roll", "mu_lateral"):
            v = np.atleast_1d(np.asarray(getattr(self, key), dtype=float))
            if not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"contact.{key}: must be finite and >= 0, got {getattr(self, key)!r}")
        if self.mode == "compliant" and np.any(np.atleast_1d(self.stiffness) <= 0):
            raise ValueError(f"contact.stiffness: must be > 0 in compliant mode, got {self.stiffness!r}")
        if not np.all(np.isfinite(np.atleast_1d(np.asarray(self.polygon_offset_deg, dtype=float)))):
            raise ValueError(f"contact.polygon_offset_deg: must be finite, got {self.polygon_offset_deg!r}")
        if self.friction_directions < 2 or self.friction_directions % 2:
            raise ValueError(f"contact.friction_directions: an even number >= 2, got {self.friction_directions}")
        if not 0 < self.stabilization <= 1:
            raise ValueError(f"contact.stabilization: in (0, 1], got {self.stabilization}")

    def per_wheel(self, key: str, n: int) -> np.ndarray:
        """Return the field ``key`` as one value per wheel (n,): one number broadcast, or n values.

        Raises
        ------
        ValueError
            When the field has another number of values.
        """
        v = np.atleast_1d(np.asarray(getattr(self, key), dtype=float))
        if v.size == 1:
            return np.full(n, float(v[0]))
        if v.size != n:
            raise ValueError(f"contact.{key}: {v.size} values for {n} wheels")
        return v


@dataclass
class ContactSolution:
    """Impulses of one step and what they mean."""

    lambda_n: np.ndarray  # (N,) normal impulses, N s (zero for inactive wheels)
    friction: np.ndarray  # (N, T) tangential impulses along the tangents, N s
    nu_next: np.ndarray
    mode: np.ndarray  # (N,) index into MODES
    lcp: LCPResult | None
    residual: float


def friction_polygon(params: ContactParams, n_wheels: int, n_tangents: int) -> np.ndarray:
    """Return the friction directions (N, K, T) of every wheel, the coefficients absorbed.

    Spatial contact (T = 2 tangents) uses ``params.friction_directions`` directions evenly
    spaced on the anisotropic Coulomb ellipse (mu_roll along t1, mu_lateral along t2); planar
    contact (T = 1) uses the two directions +-t1.
    """
    if n_tangents == 1:
        phi = np.broadcast_to(np.array([0.0, np.pi]), (n_wheels, 2))
    else:
        K = params.friction_directions
        offset = np.deg2rad(params.per_wheel("polygon_offset_deg", n_wheels))
        phi = offset[:, None] + np.arange(K)[None, :] * 2 * np.pi / K
    mu = np.stack([params.per_wheel("mu_roll", n_wheels), params.per_wheel("mu_lateral", n_wheels)], axis=1)
    unit = np.stack([np.cos(phi), np.sin(phi)], axis=-1)[:, :, :n_tangents]  # (N, K, T)
    return mu[:, None, :n_tangents] * unit


def body_axis_offsets(rolling_directions: np.ndarray, friction_directions: int = 8,
                      detune_deg: float = 0.5) -> tuple[float, ...]:
    """Return per-wheel ``polygon_offset_deg`` that put polygon vertices next to the body axes.

    ``rolling_directions`` (N, 3) in B. With K a multiple of 4, +-x_B and +-y_B are then vertices
    of every wheel's polygon (for isotropic friction), so a slide along a body axis meets almost
    no side force from the polygon's corners. Wheel i's polygon is turned a further
    ``i * detune_deg``: directions exactly parallel on two wheels make the contact LCP degenerate
    (Lemke's solution missed its verification at 6e-9 on a MuJoCo corpus log), and half a degree
    leaves a side force below 1 % of the friction. The polygon's angle, in the wheel's tangents (t1
    the rolling direction, t2 = n x t1 with n the surface normal toward the vehicle, i.e. -z_B),
    runs against the body's angle about z_B: a vertex at phi lies at body angle a - phi.
    """
    step = 360.0 / friction_directions
    angles = np.degrees(np.arctan2(rolling_directions[:, 1], rolling_directions[:, 0]))
    return tuple(float(a % step + i * detune_deg) for i, a in enumerate(angles))


@dataclass
class ContactProblem:
    """One step's contact complementarity problem for the wheels whose gap is small.

    ``J_n`` (N, n_dof), ``J_t`` (N, T, n_dof) with T tangents per wheel (2 spatial, 1 planar).
    """

    M: np.ndarray
    nu_free: np.ndarray
    gaps: np.ndarray
    J_n: np.ndarray
    J_t: np.ndarray
    h: float
    params: ContactParams
    directions: np.ndarray = field(init=False)  # (N, K, T) friction polygon, mu absorbed

    def __post_init__(self):
        self.directions = friction_polygon(self.params, len(self.gaps), self.J_t.shape[1])

    def solve(self) -> ContactSolution:
        """Solve the step's LCP over the active wheels: impulses, next velocity and contact modes.

        Raises
        ------
        LCPError
            When neither the full nor the reduced problem has a verified solution.
        """
        p = self.params
        n_all = len(self.gaps)
        active = np.flatnonzero(self.gaps < p.activation_margin)
        lam = np.zeros(n_all)
        fric = np.zeros((n_all, self.J_t.shape[1]))
        mode = np.zeros(n_all, dtype=np.int64)
        if len(active) == 0:
            return ContactSolution(lam, fric, self.nu_free.copy(), mode, None, 0.0)
        Minv = np.linalg.inv(self.M)
        K = self.directions.shape[1]
        LM, q, A = self._lcp(active, Minv)
        try:
            res = solve_lcp(LM, q)
        except LCPError as exc:
            # Lemke can ray-terminate when a wheel in the margin separates while sliding (its
            # slack must grow while its impulse stays zero). Solve again with only the wheels
            # a frictionless step loads, then verify the answer on the full problem.
            res = self._reduced(active, Minv, LM, q, exc)
        k = len(active)
        lam_a, beta = res.z[:k], res.z[k:k + k * K]
        nu_next = self.nu_free + Minv @ (A.T @ np.concatenate([lam_a, beta]))
        lam[active] = lam_a
        fric[active] = np.einsum("ik,ikt->it", beta.reshape(k, K), self.directions[active])
        slack = res.z[k + k * K:]
        mode[active] = np.where(lam_a <= 0, 0, np.where(slack > 1e-9 * max(1.0, slack.max(initial=0)), 2, 1))
        return ContactSolution(lam, fric, nu_next, mode, res, res.residual)

    def _lcp(self, active: np.ndarray, Minv: np.ndarray):
        """Return the LCP matrix and vector over the wheels ``active``, and the rows acting on nu+."""
        h, p = self.h, self.params
        k, K = len(active), self.directions.shape[1]
        Jn = self.J_n[active]  # (k, dof)
        # D: one generalized column per friction direction of each active wheel.
        D = np.einsum("ikt,itd->ikd", self.directions[active], self.J_t[active]).reshape(k * K, -1)
        E = np.kron(np.eye(k), np.ones((K, 1)))  # (kK, k)
        gap = self.gaps[active]
        if p.mode == "rigid":
            phi0 = p.stabilization * gap / h
            compliance = np.zeros(k)
        else:
            n_all = len(self.gaps)
            stiff = p.per_wheel("stiffness", n_all)[active]
            damp = p.per_wheel("damping", n_all)[active]
            denom = stiff * h + damp
            # Separated wheels only must not cross the surface within the step; pressed ones
            # follow the implicit spring-damper.
            phi0 = np.where(gap > 0, gap / h, stiff * gap / denom)
            compliance = 1.0 / (h * denom)
        A = np.vstack([Jn, D])  # rows acting on nu+
        size = k + k * K + k
        LM = np.zeros((size, size))
        LM[: k + k * K, : k + k * K] = A @ Minv @ A.T
        LM[:k, :k] += np.diag(compliance)
        LM[k:k + k * K, k + k * K:] = E
        LM[k + k * K:, :k] = np.eye(k)
        LM[k + k * K:, k:k + k * K] = -E.T
        q = np.concatenate([Jn @ self.nu_free + phi0, D @ self.nu_free, np.zeros(k)])
        return LM, q, A

    def _reduced(self, active, Minv, LM, q, original: LCPError) -> LCPResult:
        k, K = len(active), self.directions.shape[1]
        normal = solve_lcp(LM[:k, :k], q[:k])
        loaded = np.flatnonzero(normal.z > 0)
        z = np.zeros(len(q))
        if len(loaded):
            sub_lm, sub_q, _ = self._lcp(active[loaded], Minv)
            sub = solve_lcp(sub_lm, sub_q)
            m = len(loaded)
            z[loaded] = sub.z[:m]
            for j, i in enumerate(loaded):
                z[k + i * K:k + (i + 1) * K] = sub.z[m + j * K:m + (j + 1) * K]
                z[k + k * K + i] = sub.z[m + m * K + j]
        # Unloaded wheels: no impulse; their slack is the largest opposing slip rate.
        w = LM @ z + q
        for i in np.setdiff1d(np.arange(k), loaded):
            rows = slice(k + i * K, k + (i + 1) * K)
            z[k + k * K + i] = max(0.0, -float(np.min(w[rows])))
        w = LM @ z + q
        res = LCPResult(z, w, normal.iterations, complementarity_residual(z, w), "reduced to loaded wheels")
        scale = max(1.0, float(np.max(np.abs(q))), float(np.max(np.abs(LM))) * float(np.max(z, initial=0.0)))
        if res.residual > 1e-9 * scale or np.any(w < -1e-9 * scale):
            raise LCPError(f"{original}\nreduced problem: residual {res.residual:.3g}, min w {w.min():.3g}",
                           LM, q) from original
        return res


__all__ += ["LCPError"]
