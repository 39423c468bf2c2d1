"""The vehicle plant: derived rigid-body dynamics and wheel contacts, stepped by complementarity.

A plant is a block with one input (the actuation wrench about O_B, in B, gravity compensation
included by whoever commands it) and one state; sensors and controllers are separate blocks.
Both plants use only the derived model (``symslide.model``): no equation is written here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .. import model
from ..errors import RunError
from ..geometry import EndEffector
from ..vocabulary import Vehicle, quaternion_from_rotation, shepperd_quaternion
from .contact import MODES, ContactParams, ContactProblem, Surface
from .lcp import LCPError

if TYPE_CHECKING:
    import casadi as ca

# Vehicle and quaternion_from_rotation live in symslide.vocabulary; re-exported here.
__all__ = ["Vehicle", "StepInfo", "SpatialPlant", "PlanarPlant", "SimulationError", "rotation",
           "quaternion_from_rotation"]


def rotation(quat) -> np.ndarray:
    """Rotation B -> W of a unit quaternion (w, x, y, z), from the derived kinematics."""
    return np.asarray(model.function("kinematics_spatial")(np.asarray(quat, float), np.zeros(6))[2])


class SimulationError(RunError):
    """A step failed; the message names the step, the state and the solver's problem data.

    It is a :class:`~symslide.errors.RunError`, so also a RuntimeError.
    """


@dataclass
class StepInfo:
    """Diagnostics of one plant step."""

    normal_forces: np.ndarray  # (N,) N, impulse / h
    friction_forces: np.ndarray  # (N, T) N, along the wheel tangents
    gaps: np.ndarray  # (N,) m, at the start of the step
    mode: np.ndarray  # (N,) index into MODES
    residual: float  # complementarity residual of the step's LCP
    lcp_iterations: int
    contact_points: np.ndarray  # (N, 3) in B (planar: y = 0)
    contact_forces: np.ndarray  # (N, 3) force of the surface on each wheel, in B

    @property
    def contact_wrench(self) -> np.ndarray:
        """(6,) total contact wrench at O_B, in B: the paper's w_e."""
        f = self.contact_forces.sum(axis=0)
        m = np.cross(self.contact_points, self.contact_forces).sum(axis=0)
        return np.concatenate([f, m])

    def wrench_at(self, point) -> np.ndarray:
        """(6,) contact wrench about ``point`` (in B), e.g. an FT sensor's mounting point."""
        r = self.contact_points - np.asarray(point, dtype=float)
        return np.concatenate([self.contact_forces.sum(axis=0), np.cross(r, self.contact_forces).sum(axis=0)])

    @property
    def mode_names(self) -> list[str]:
        """Each wheel's contact mode by name (``separated``, ``sticking``, ``sliding``)."""
        return [MODES[i] for i in self.mode]


def _exp_quat(omega_h: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(omega_h)
    if angle < 1e-12:
        return np.array([1.0, *(0.5 * omega_h)])
    axis = omega_h / angle
    return np.array([np.cos(angle / 2), *(np.sin(angle / 2) * axis)])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


class _Packed:
    """One casadi Function returning many named blocks as a single flat vector.

    Converting one casadi result to numpy is far cheaper than converting many, so the plant
    evaluates all of a step's model terms in one call and slices the blocks out.
    """

    def __init__(self, name: str, inputs: list, blocks: list[tuple[str, ca.SX]]):
        import casadi as ca

        self.layout = []
        start = 0
        for key, expr in blocks:
            shape = (expr.size1(), expr.size2())
            self.layout.append((key, start, shape))
            start += shape[0] * shape[1]
        # Common subexpressions merged: the midpoint bias inlines the rigid body seven times, and
        # its vehicle-only parts (an input) are the same each time (identical operations: the same
        # numbers, about a sixth fewer instructions).
        self.fn = ca.Function(name, inputs, [ca.vertcat(*[ca.vec(e) for _, e in blocks])], {"cse": True})

    def __call__(self, *args) -> dict[str, np.ndarray]:
        flat = np.asarray(self.fn(*args)).ravel()
        return {key: flat[a:a + r * c].reshape((r, c), order="F") for key, a, (r, c) in self.layout}


def _midpoint_bias(coriolis, M, G, nu, dt, Minv=None, iterations: int = 6):
    """Effective bias b such that nu + dt M^-1 (w - b) applies C(nu) nu at the implicit midpoint.

    The Coriolis term does no work (nu^T C(nu) nu = 0), so evaluating it at the midpoint
    (nu + nu_c) / 2 of its own update nu_c = nu - dt M^-1 C nu leaves the kinetic energy exactly
    unchanged; explicit evaluation would add O(dt^2) energy every step in fast spins. The
    midpoint equation is solved by fixed-point iteration unrolled into the expression graph
    (contraction ~ dt |omega|); gravity stays explicit. ``Minv`` (M^-1, an input when the
    vehicle is) replaces the solve with M.
    """
    import casadi as ca

    inv = (lambda r: ca.solve(M, r)) if Minv is None else (lambda r: ca.mtimes(Minv, r))
    nu_c = nu - dt * inv(coriolis(nu))
    for _ in range(iterations):
        nu_c = nu - dt * inv(coriolis((nu + nu_c) / 2))
    return G + ca.mtimes(M, nu - nu_c) / dt


def _wheel_radius(radius, n: int) -> np.ndarray:
    rho = np.asarray(radius, dtype=float)
    if rho.ndim > 1 or rho.size not in (1, n):
        raise ValueError(f"wheel radius: expected a number or {n} values, got shape {rho.shape}")
    rho = np.broadcast_to(rho.reshape(-1), (n,)) if rho.size == n else np.full(n, float(rho.reshape(-1)[0]))
    if not np.all(np.isfinite(rho) & (rho > 0)):
        raise ValueError(f"wheel radius: must be finite and > 0, got {rho.tolist()}")
    return rho


class _Plant:
    """Common to both plants.

    The wheel geometry enters the model terms at run time: the packed Function takes the state
    and the *wheel vector* (:meth:`wheel_vector`: per wheel its centre in B, rim radius and, for
    the spatial plant, rolling direction, exactly the derived ``wheel_contact_*`` inputs), so
    one Function (and one compiled library) serves every geometry with the same number of
    wheels. ``self.wheels`` is the vector of ``self.geometry``.
    """

    n_dof: int
    #: Entries of the wheel vector per wheel.
    n_wheel_params: int

    def __init__(self, geometry: EndEffector, vehicle: Vehicle = Vehicle(), surface: Surface = Surface(),
                 contact: ContactParams = ContactParams(), dt: float = 1e-3):
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        self.geometry, self.vehicle, self.surface, self.contact, self.dt = geometry, vehicle, surface, contact, dt
        contact.per_wheel("stiffness", geometry.n_wheels)  # validates per-wheel lengths now

    @classmethod
    def geometry_wheels(cls, geometry: EndEffector) -> np.ndarray:
        """Return the wheel vector of an end-effector geometry."""
        raise NotImplementedError

    @classmethod
    def wheel_vector(cls, points, radius, rolling=None) -> np.ndarray:
        """Return the packed Function's wheel input for contact points, rim radii and rolling directions.

        ``points`` (N, 3) are the contact points in B (where each wheel touches the tip plane, as
        ``EndEffector.contact_points``; its centre is ``radius`` behind it along z_B, as
        ``EndEffector.wheel_centres``), ``radius`` the rim radii (scalar or (N,), m) and
        ``rolling`` (N, 3) the rolling directions in B (any length; spatial only).
        """
        raise NotImplementedError

    def _terms(self, x) -> tuple:
        """Return the model terms at ``x``: M, bias, gaps, J_n, J_t and the contact frames."""
        raise NotImplementedError

    def _integrate(self, x, nu_next) -> np.ndarray:
        """Return the state after one step that ends with the velocity ``nu_next``."""
        raise NotImplementedError

    def step(self, x: np.ndarray, wrench: np.ndarray, k: int = 0) -> tuple[np.ndarray, StepInfo]:
        """Advance the state ``x`` by one time step under the actuation ``wrench`` (in B).

        ``k`` is the step index, quoted in error messages.
        """
        x = np.asarray(x, dtype=float)
        wrench = np.asarray(wrench, dtype=float)
        if not np.all(np.isfinite(wrench)):
            raise SimulationError(f"step {k}: non-finite actuation wrench {wrench!r}")
        M, bias, gaps, J_n, J_t, frames = self._terms(x)
        nu = x[-self.n_dof:]
        nu_free = nu + self.dt * np.linalg.solve(M, wrench - bias)
        problem = ContactProblem(M, nu_free, gaps, J_n, J_t, self.dt, self.contact)
        try:
            sol = problem.solve()
        except LCPError as exc:
            raise SimulationError(f"step {k} (t = {k * self.dt:.6g} s): contact LCP failed at state "
                                  f"{x!r} with wrench {wrench!r}: {exc}") from exc
        x_next = self._integrate(x, sol.nu_next)
        fn, ft = sol.lambda_n / self.dt, sol.friction / self.dt
        points, normals, tangents = frames
        forces = fn[:, None] * normals + np.einsum("it,itj->ij", ft, tangents)
        info = StepInfo(fn, ft, gaps, sol.mode, sol.residual, sol.lcp.iterations if sol.lcp else 0,
                        points, forces)
        return x_next, info


class SpatialPlant(_Plant):
    """6-DoF vehicle with N wheels. State x = (p_W (3), quat B->W (w, x, y, z), v (3, B), omega (3, B))."""

    n_dof = 6

    def __init__(self, *args, **kwargs):
        import casadi as ca

        super().__init__(*args, **kwargs)
        self.wheels = self.geometry_wheels(self.geometry)
        self.env = self.env_vector(self.vehicle, self.surface, self.dt)
        self._kin = model.function("kinematics_spatial")
        rb, wheel = model.function("rigid_body_spatial"), model.function("wheel_contact_spatial")
        n = self.geometry.n_wheels
        x = ca.SX.sym("x", 13)
        wheels = ca.SX.sym("wheels", n * self.n_wheel_params)  # per wheel: centre (3), rho, rolling (3)
        env = ca.SX.sym("env", self.n_env)  # vehicle, surface, dt, M^-1 (env_vector)
        params = (env[0], env[1:7], env[7:10], env[10])
        s, nrm, dt, Minv = env[11:14], env[14:17], env[17], ca.reshape(env[18:54], 6, 6).T
        M, _, G = rb(x[7:], x[3:7], *params)
        bias = _midpoint_bias(lambda nu: rb(nu, x[3:7], *params)[1], M, G, x[7:], dt, Minv)
        w = [wheels[7 * i:7 * (i + 1)] for i in range(n)]
        per_wheel = [wheel(x[:3], x[3:7], w[i][:3], w[i][3], w[i][4:], s, nrm) for i in range(n)]
        blocks = [("M", M), ("bias", bias)]
        for k, key in enumerate(["gap", "normal", "point", "t1", "t2", "J_n", "J_t"]):
            blocks += [(f"{key}{i}", per_wheel[i][k]) for i in range(n)]
        self._packed = _Packed("plant_terms_spatial", [x, wheels, env], blocks)

    n_env = 54

    @classmethod
    def env_vector(cls, vehicle: Vehicle, surface: Surface, dt: float) -> np.ndarray:
        """Return the packed Function's environment input of a vehicle, surface and time step.

        Its entries: mass, inertia entries (6), CoM offset (3), gravity, surface point (3) and unit
        normal (3), dt, and M^-1 (36, row-major; M is constant in B, so its inverse is computed once
        here).
        """
        v = vehicle
        params = (v.mass, v.inertia_entries, np.asarray(v.com_offset, dtype=float), v.gravity)
        M = np.asarray(model.function("rigid_body_spatial")(np.zeros(6), np.array([1.0, 0, 0, 0]), *params)[0])
        return np.concatenate([[v.mass], v.inertia_entries, np.asarray(v.com_offset, dtype=float), [v.gravity],
                               np.asarray(surface.point, dtype=float), surface.unit_normal, [dt],
                               np.linalg.inv(M).ravel()])

    n_wheel_params = 7

    @classmethod
    def geometry_wheels(cls, geometry: EndEffector) -> np.ndarray:
        """Return the wheel vector of an end-effector geometry (contact points, rim radii, rolling directions)."""
        return cls.wheel_vector(geometry.contact_points, geometry.wheel_radius, geometry.rolling_directions)

    @classmethod
    def wheel_vector(cls, points, radius, rolling=None) -> np.ndarray:
        """Return the wheel vector: per wheel its centre in B, rim radius and rolling direction.

        Raises
        ------
        ValueError
            When the rolling directions have no component in the tip plane.
        """
        points, rolling = np.asarray(points, dtype=float), np.asarray(rolling, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or rolling.shape != points.shape:
            raise ValueError(f"wheel points and rolling directions: expected two (N, 3) arrays, got "
                             f"{points.shape} and {rolling.shape}")
        n = len(points)
        rho = _wheel_radius(radius, n)
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(rolling))):
            raise ValueError("wheel points and rolling directions: must be finite")
        if np.any(np.linalg.norm(rolling[:, :2], axis=1) <= 1e-9 * np.linalg.norm(rolling, axis=1)) \
                or np.any(np.linalg.norm(rolling, axis=1) == 0):
            raise ValueError(f"rolling directions: each needs a component in the tip plane (x_B, y_B), "
                             f"got {rolling.tolist()}")
        centres = points.copy()
        centres[:, 2] -= radius  # as EndEffector.wheel_centres
        return np.column_stack([centres, rho, rolling]).ravel()

    def _terms(self, x):
        b = self._packed(x, self.wheels, self.env)
        n = self.geometry.n_wheels
        stack = lambda key: np.stack([b[f"{key}{i}"] for i in range(n)])  # noqa: E731
        gaps = stack("gap").reshape(n)
        J_n = stack("J_n").reshape(n, 6)
        J_t = stack("J_t")
        frames = (stack("point").reshape(n, 3), stack("normal").reshape(n, 3),
                  np.concatenate([stack("t1"), stack("t2")], axis=2).transpose(0, 2, 1))
        return b["M"], b["bias"].ravel(), gaps, J_n, J_t, frames

    def _integrate(self, x, nu_next):
        # Semi-implicit Euler: positions move with the new velocity; the attitude by the exact
        # exponential of the new angular velocity over the step.
        p_dot, _, _ = self._kin(x[3:7], nu_next)
        p = x[:3] + self.dt * np.asarray(p_dot).ravel()
        q = _quat_mul(x[3:7], _exp_quat(self.dt * nu_next[3:]))
        return np.concatenate([p, q / np.linalg.norm(q), nu_next])

    def rotation(self, x) -> np.ndarray:
        """Rotation B -> W of the state's attitude."""
        return np.asarray(self._kin(x[3:7], np.zeros(6))[2])

    def resting_state(self, tilt: tuple[float, float] = (0.0, 0.0), standoff: float = 0.0) -> np.ndarray:
        """Return a resting state with the tip plane facing the surface, tilted.

        A state with the tip plane facing the surface at ``standoff`` (m), tilted by
        (about x_B, about y_B) in rad, at rest.
        """
        n = self.surface.unit_normal
        z_b = -n  # interaction axis toward the surface
        # Attitude: z_B along -n, then the tilt about the body axes.
        ref = np.array([1.0, 0, 0]) if abs(z_b[0]) < 0.9 else np.array([0, 1.0, 0])
        x_b = ref - z_b * (ref @ z_b)
        x_b /= np.linalg.norm(x_b)
        R0 = np.column_stack([x_b, np.cross(z_b, x_b), z_b])
        q = shepperd_quaternion(R0)
        q = _quat_mul(q, _exp_quat(np.array([tilt[0], 0, 0])))
        q = _quat_mul(q, _exp_quat(np.array([0, tilt[1], 0])))
        x = np.concatenate([np.zeros(3), q, np.zeros(6)])
        gaps = self._terms(x)[2]
        x[:3] = -n * (gaps.min() - standoff)  # move along -n... toward the surface
        return x


class PlanarPlant(_Plant):
    """The paper's planar two-wheel system.

    State x = (x, z, theta, v_x, v_z, omega), theta and
    omega about -y; the surface is a line in the world (x, z) plane.
    """

    n_dof = 3

    def __init__(self, *args, **kwargs):
        import casadi as ca

        super().__init__(*args, **kwargs)
        if self.geometry.n_wheels != 2:
            raise ValueError(f"geometry: the planar plant needs 2 wheels, got {self.geometry.n_wheels}")
        s, n = np.asarray(self.surface.point), self.surface.unit_normal
        if abs(n[1]) > 1e-12 or abs(s[1]) > 1e-12:
            raise ValueError("surface: the planar plant needs a surface normal and point in the x-z plane")
        self.wheels = self.geometry_wheels(self.geometry)
        self.env = self.env_vector(self.vehicle, self.surface, self.dt)
        self._kin = model.function("kinematics_planar")
        rb, wheel = model.function("rigid_body_planar"), model.function("wheel_contact_planar")
        x = ca.SX.sym("x", 6)
        wheels = ca.SX.sym("wheels", 2 * self.n_wheel_params)  # per wheel: centre (x, z), rho
        env = ca.SX.sym("env", self.n_env)  # vehicle, surface, dt, M^-1 (env_vector)
        params = (env[0], env[1], env[2:4], env[4])
        s, n, dt, Minv = env[5:7], env[7:9], env[9], ca.reshape(env[10:19], 3, 3).T
        M, _, G = rb(x[3:], x[2], *params)
        bias = _midpoint_bias(lambda nu: rb(nu, x[2], *params)[1], M, G, x[3:], dt, Minv)
        per_wheel = [wheel(x[:3], wheels[3 * i:3 * i + 2], wheels[3 * i + 2], s, n) for i in range(2)]
        blocks = [("M", M), ("bias", bias)]
        for k, key in enumerate(["gap", "normal", "point", "tangent", "J_n", "J_t"]):
            blocks += [(f"{key}{i}", per_wheel[i][k]) for i in range(2)]
        self._packed = _Packed("plant_terms_planar", [x, wheels, env], blocks)

    n_env = 19

    @classmethod
    def env_vector(cls, vehicle: Vehicle, surface: Surface, dt: float) -> np.ndarray:
        """Return the packed Function's environment input of a vehicle, surface and time step.

        Its entries: mass, J_yy, CoM offset (x, z), gravity, surface point (x, z) and unit normal
        (x, z), dt, and M^-1 (9, row-major).
        """
        v = vehicle
        J, c = np.asarray(v.inertia, dtype=float), np.asarray(v.com_offset, dtype=float)
        params = (v.mass, J[1, 1], c[[0, 2]], v.gravity)
        M = np.asarray(model.function("rigid_body_planar")(np.zeros(3), 0.0, *params)[0])
        s, n = np.asarray(surface.point, dtype=float), surface.unit_normal
        return np.concatenate([[v.mass, J[1, 1], c[0], c[2], v.gravity, s[0], s[2], n[0], n[2], dt],
                               np.linalg.inv(M).ravel()])

    n_wheel_params = 3

    @classmethod
    def geometry_wheels(cls, geometry: EndEffector) -> np.ndarray:
        """Return the wheel vector of a planar end-effector geometry (contact points, rim radii)."""
        return cls.wheel_vector(geometry.contact_points, geometry.wheel_radius)

    @classmethod
    def wheel_vector(cls, points, radius, rolling=None) -> np.ndarray:
        """Return the planar wheel vector for contact points and rim radii.

        Planar: the x and z components of the points (their y must be 0: the plane of
        motion); no rolling directions (the planar wheels roll in the plane).
        """
        points = np.asarray(points, dtype=float)
        if points.shape != (2, 3):
            raise ValueError(f"wheel points: the planar plant needs shape (2, 3), got {points.shape}")
        if np.any(np.abs(points[:, 1]) > 1e-9):
            raise ValueError(f"wheel points: the planar plant's wheels lie in the x-z plane (y = 0), got "
                             f"y = {points[:, 1].tolist()}")
        if rolling is not None:
            raise ValueError("rolling directions: the planar plant has none (its wheels roll in the x-z plane)")
        if not np.all(np.isfinite(points)):
            raise ValueError("wheel points: must be finite")
        rho = _wheel_radius(radius, 2)
        centres = points.copy()
        centres[:, 2] -= radius  # as EndEffector.wheel_centres
        return np.column_stack([centres[:, [0, 2]], rho]).ravel()

    def _terms(self, x):
        b = self._packed(x, self.wheels, self.env)
        gaps = np.array([b["gap0"][0, 0], b["gap1"][0, 0]])
        J_n = np.vstack([b["J_n0"].ravel(), b["J_n1"].ravel()])
        J_t = np.stack([b["J_t0"].reshape(1, 3), b["J_t1"].reshape(1, 3)])
        # Embed the plane's (x, z) components in B's 3D axes for the common interface.
        points, normals, tangents = np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 1, 3))
        for i in range(2):
            points[i, [0, 2]] = b[f"point{i}"].ravel()
            normals[i, [0, 2]] = b[f"normal{i}"].ravel()
            tangents[i, 0, [0, 2]] = b[f"tangent{i}"].ravel()
        return b["M"], b["bias"].ravel(), gaps, J_n, J_t, (points, normals, tangents)

    def _integrate(self, x, nu_next):
        pose_dot = np.asarray(self._kin(x[2], nu_next)).ravel()
        return np.concatenate([x[:3] + self.dt * pose_dot, nu_next])

    def resting_state(self, theta: float = 0.0, standoff: float = 0.0) -> np.ndarray:
        """Facing the surface (assumed normal -z, above) at body angle ``theta``, at rest."""
        x = np.array([0.0, 0.0, theta, 0, 0, 0])
        gaps = self._terms(x)[2]
        n = self.surface.unit_normal[[0, 2]]
        x[[0, 1]] = -n * (gaps.min() - standoff)
        return x
