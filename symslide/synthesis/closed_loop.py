"""The sampled-data closed loop from the derived per-mode equations, its equilibrium and linearization.

``derivations/closed_loop.py`` writes the continuous-time right-hand side of plant, compliant
contact, actuator lag, pressure filter and momentum observer per contact mode
(``closed_loop_N_modeM``); the controller is the derived ``normal_force_controller_N``. This
module composes them into the map of one controller period (zero-order hold, the actuator delay
inside the period, the pressure delay as a sample taken before the period ends; RK4 on the plant
step), finds the full-contact equilibrium of a static push, and differentiates the map there
(casadi AD on the derived expressions; nothing written by hand). The attitude enters the
linearization through the chart q = q* (x) normalize(1, dtheta/2), so the quaternion's unit-norm
direction does not appear as a spurious eigenvalue at 1.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, Literal, overload

import casadi as ca
import numpy as np

from .. import model
from ..control.gains import Gains
from ..errors import RunError
from ..geometry import EndEffector
from ..sim.plant import Vehicle
from ..sim.scenario import Scenario

__all__ = ["THETA", "LoopParameters", "SampledLoop", "Linearization", "LinearizationError"]


class LinearizationError(RunError):
    """The equilibrium could not be found; the message carries the problem data."""


THETA = ("stiffness", "damping", "mu_roll", "mu_lateral", "mass", "J_xx", "J_yy", "J_zz", "J_xy", "J_xz", "J_yz",
         "com_x", "com_y", "com_z", "actuator_lag", "pressure_filter", "pressure_gain", "pressure_bias",
         "observer_gain", "push_force")
"""The parameters a sampled model varies over (one row per model): SI units, per wheel where it applies."""


@dataclass
class LoopParameters:
    """One sampled model of the closed loop: structure (geometry, believed model, gains, rates, delays) and theta.

    The structure is what the generated map is built for; ``theta`` (``THETA``) is what can vary
    from model to model without rebuilding it.
    """

    geometry: EndEffector
    vehicle: Vehicle = field(default_factory=Vehicle)  # the true vehicle
    believed: Vehicle = field(default_factory=Vehicle)  # the controller's model
    gains: Gains = field(default_factory=Gains)
    stiffness: float = 1e3  # N/m per wheel
    damping: float = 40.0  # N s/m per wheel
    mu: tuple = (0.05, 0.05)  # rolling, lateral
    slip_eps: float = 0.01  # m/s, friction regularization of the linear model
    actuator_lag: float = 0.02  # s
    actuator_delay_steps: int = 0  # plant steps
    pressure_filter: float = 0.0  # s (0: raw readings)
    pressure_delay_steps: int = 0  # plant steps
    pressure_gain: float = 1.0
    pressure_bias: float = 0.0
    observer_gain: float = 30.0  # 1/s
    push_force: float = 7.5  # N
    surface_normal: tuple = (0.0, 0.0, -1.0)  # outward, W
    rate_hz: float = 100.0
    plant_dt: float = 1e-3

    @classmethod
    def from_scenario(cls, sc: Scenario, **overrides) -> "LoopParameters":
        """Return the loop's parameters of a scenario (contact values averaged over the wheels)."""
        c, a, s = sc.contact, sc.actuator, sc.sensors
        n = sc.geometry.n_wheels
        kw: dict[str, Any]
        kw = dict(geometry=sc.geometry, vehicle=sc.vehicle, believed=sc.vehicle, gains=sc.gains,
                  stiffness=float(c.per_wheel("stiffness", n).mean()), damping=float(c.per_wheel("damping", n).mean()),
                  mu=(float(c.per_wheel("mu_roll", n).mean()), float(c.per_wheel("mu_lateral", n).mean())),
                  actuator_lag=float(a.get("time_constant", 0.0)), actuator_delay_steps=int(a.get("delay_steps", 0)),
                  pressure_filter=float(s.get("pressure_time_constant", 0.0)),
                  pressure_delay_steps=int(s.get("pressure_delay_steps", 0)),
                  pressure_gain=float(np.mean(s.get("pressure_gain", 1.0))),
                  pressure_bias=float(np.mean(s.get("pressure_bias", 0.0))),
                  observer_gain=float(s.get("observer_gain", 30.0)), push_force=float(sc.reference.push_force),
                  surface_normal=tuple(sc.surface.unit_normal), rate_hz=sc.controller_rate_hz, plant_dt=sc.dt)
        kw.update(overrides)
        return cls(**kw)

    @property
    def substeps(self) -> int:
        """The plant steps per controller period (a whole number, or ValueError)."""
        n = int(round(1.0 / (self.rate_hz * self.plant_dt)))
        if n < 1 or abs(n * self.plant_dt * self.rate_hz - 1.0) > 1e-9:
            raise ValueError(f"controller.rate_hz: the period 1/{self.rate_hz} s is not a whole number of "
                             f"plant steps dt = {self.plant_dt} s")
        return n

    def theta(self) -> np.ndarray:
        """Return the parameter vector theta of the generated map, in :data:`THETA` order."""
        v = self.vehicle
        return np.array([self.stiffness, self.damping, *self.mu, v.mass, *v.inertia_entries, *v.com_offset,
                         max(self.actuator_lag, 1e-4), self.pressure_filter if self.pressure_filter > 0 else 1.0,
                         self.pressure_gain, self.pressure_bias, self.observer_gain, self.push_force], dtype=float)

    def structure(self) -> tuple:
        """Return what the generated map depends on besides theta (models with equal structure share one map)."""
        return (self.geometry, self.believed, self.gains, self.slip_eps, self.actuator_delay_steps,
                self.pressure_filter > 0, self.pressure_delay_steps, tuple(self.surface_normal), self.rate_hz,
                self.plant_dt)


def _quat_mul(a, b):
    aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
    return ca.vertcat(aw * bw - ca.dot(av, bv), aw * bv + bw * av + ca.cross(av, bv))


def _chart(q0, dtheta):
    """q0 (x) normalize(1, dtheta / 2): a smooth chart of the unit quaternions around q0."""
    dq = ca.vertcat(1, dtheta / 2)
    return _quat_mul(q0, dq / ca.norm_2(dq))


def _chart_inverse(q0, q):
    conj = ca.vertcat(q0[0], -q0[1:])
    dq = _quat_mul(conj, q)
    return 2 * dq[1:] / dq[0]


_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0, 129060195264000.0,
           10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0)


def expm_batch(M: np.ndarray) -> np.ndarray:
    """Matrix exponentials of a stack (S, n, n): Pade 13 with scaling and squaring (Higham 2005), per matrix."""
    M = np.asarray(M, float)
    b = _PADE13
    norm = np.abs(M).sum(axis=1).max(axis=1)
    s = np.maximum(0, np.ceil(np.log2(np.maximum(norm, 1e-300) / 5.371920351148152))).astype(int)
    A = M / (2.0 ** s)[:, None, None]
    eye = np.broadcast_to(np.eye(M.shape[1]), M.shape)
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * eye)
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * eye
    R = np.linalg.solve(V - U, V + U)
    for j in range(int(s.max()) if s.size else 0):
        more = s > j
        R[more] = R[more] @ R[more]
    return R


@dataclass
class Linearization:
    """x+ = A x + B_d d + B_v v about the equilibrium, in the chart coordinates.

    ``A_k`` is dA/dk_n at the same equilibrium: the controller's torque is affine in k_n, so
    A(k) = A + (k - k0) A_k exactly for the loop linearized at that point.
    """

    A: np.ndarray
    A_k: np.ndarray
    B_d: np.ndarray  # disturbance wrench (6), held over the period
    B_v: np.ndarray  # pressure-reading noise (N) at the sample
    B_v_k: np.ndarray  # dB_v/dk_n (the noise reaches the command through k_n e_n)
    C_f: np.ndarray  # true normal forces (N) as a function of the state
    C_tau: np.ndarray  # commanded torque (3) as a function of the state
    C_tau_k: np.ndarray  # dC_tau/dk_n
    C_e: np.ndarray  # normal-force errors e_n (one per plane) as measured, as a function of the state
    f_n: np.ndarray  # equilibrium normal forces
    tau: np.ndarray  # equilibrium commanded torque
    k_n: float
    b_k: np.ndarray  # d(next state)/dk_n at the operating point: the torque's k_n-part k_n (dU/dk) m*
    xi: np.ndarray  # the equilibrium in chart coordinates
    state_names: list[str]

    def at(self, k_n: float) -> np.ndarray:
        """Return the state matrix at gain ``k_n`` (first order in the change of gain)."""
        return self.A + (k_n - self.k_n) * self.A_k

    def spectral_radius(self, k_n: float | None = None) -> float:
        """Return the spectral radius of :meth:`at` (default: at the linearization's gain)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.at(self.k_n if k_n is None else k_n)))))


class SampledLoop:
    """The closed loop over one controller period, built from the derived per-mode functions.

    Parameters
    ----------
    params : LoopParameters
        Fixes the structure; its theta is the default model.
    mode : int, optional
        Contact mode held during the period (bit mask of pressed wheels); default full contact.
    """

    def __init__(self, params: LoopParameters, mode: int | None = None):
        self.params = p = params
        self.n = n = p.geometry.n_wheels
        if n < 3:
            raise ValueError(f"geometry.n_wheels: the sampled spatial loop needs >= 3 wheels, got {n}")
        p.substeps  # validates the rates
        self.mode = (1 << n) - 1 if mode is None else int(mode)
        self.rhs = model.function(f"closed_loop_{n}_mode{self.mode}")
        self.controller = model.function(f"normal_force_controller_{n}")
        self.sizes = dict(x=13, w_a=6, p_f=n, w_hat=1, integral=1, u_prev=6, p_held=n)
        self.nz = sum(self.sizes.values())
        self._build()

    def _split(self, z):
        out, i = {}, 0
        for key, size in self.sizes.items():
            out[key] = z[i:i + size]
            i += size
        return out

    def _rhs_params(self, th):
        p, g, n = self.params, self.params.geometry, self.n
        ones = ca.DM.ones(n)
        t = dict(zip(THETA, ca.vertsplit(th)))
        return dict(m=t["mass"], J=th[5:11], r_c=th[11:14], g=p.vehicle.gravity, centres=g.wheel_centres.ravel(),
                    rho=g.wheel_radius, rolling=g.rolling_directions.ravel(), surface_point=np.zeros(3),
                    surface_normal=np.asarray(p.surface_normal, float), k=t["stiffness"] * ones,
                    c=t["damping"] * ones, mu=ca.vertcat(t["mu_roll"], t["mu_lateral"]), slip_eps=p.slip_eps,
                    T_a=t["actuator_lag"], T_f=t["pressure_filter"], gamma=t["pressure_gain"] * ones,
                    bias=t["pressure_bias"] * ones, K_o=t["observer_gain"])

    # --- the symbolic pieces -----------------------------------------------------------------
    def _symbols(self):
        n = self.n
        sym = dict(z=ca.MX.sym("z", self.nz), d=ca.MX.sym("d", 6), k_n=ca.MX.sym("k_n"), v=ca.MX.sym("v", n),
                   theta=ca.MX.sym("theta", len(THETA)), ref=ca.MX.sym("ref", 7))
        return sym

    def _rates(self, x, w_a, p_f, w_hat, u, d, th):
        return self.rhs(x=x, w_a=w_a, p_f=p_f, w_hat=w_hat, u=u, d=d, **self._rhs_params(th))

    def _control(self, x, reading, w_hat, integral, k_n, noise, ref, th):
        p, gains, b = self.params, self.params.gains, self.params.believed
        R = model.function("kinematics_spatial")(x[3:7], ca.DM.zeros(6))[2]
        return self.controller(
            fn=reading + noise, p=x[:3], quat=x[3:7], v=ca.mtimes(R, x[7:10]), omega=x[10:13], est_fz=w_hat,
            ref_p=ref[:3], ref_v=ca.DM.zeros(3), ref_a=ca.DM.zeros(3), ref_quat=ref[3:7],
            ref_fz=th[THETA.index("push_force")], integral=integral, k_p=gains.k_p, k_d=gains.k_d, k_R=gains.k_R,
            k_w=gains.k_w, k_force=[gains.k_f, gains.k_I], tau_max=gains.torque_limit(), delta_F=gains.delta_F,
            dt=1.0 / p.rate_hz, m=b.mass, J=b.inertia_entries, g=b.gravity, k_n=ca.repmat(k_n, self.n, 1),
            points=p.geometry.contact_points.ravel(), **self._extension(k_n))

    def _extension(self, k_n) -> dict:
        """Return the extended law's inputs (issue 16) for the held mode: its flags are the previous ones."""
        g, n = self.params.gains, self.n
        if g.k_In != 0.0:
            raise ValueError("controller.k_In: the sampled loop does not carry the e_n integral state yet; "
                             "linearize with k_In = 0")
        dk_rec = 0.0 if g.k_n_recovery is None else ca.DM(g.recovery_per_plane(n)) - ca.repmat(k_n, n, 1)
        flags = [float(self.mode >> i & 1) for i in range(n)]
        return dict(integral_n=np.zeros(n), contact_prev=flags, dk_n_rec=dk_rec, k_rate=g.k_rate, k_In=g.k_In,
                    mu_hat=g.mu_hat, slide_eps=g.slide_speed_eps, hysteresis=g.hysteresis)

    def _reading(self, parts, pressure):
        p = self.params
        if p.pressure_delay_steps > 0:
            return parts["p_held"]
        return parts["p_f"] if p.pressure_filter > 0 else pressure

    def _build(self):
        """Equilibrium conditions (Newton, in the chart) and the terms of the exact sampled linearization."""
        n, p = self.n, self.params
        S = self._symbols()
        z, d, k_n, noise, th, ref = (S[k] for k in ("z", "d", "k_n", "v", "theta", "ref"))
        parts = self._split(z)
        x, w_a, p_f, w_hat = parts["x"], parts["w_a"], parts["p_f"], parts["w_hat"]
        filtered, delayed = p.pressure_filter > 0, p.pressure_delay_steps > 0
        now = self._rates(x, w_a, p_f, w_hat, parts["u_prev"], ca.DM.zeros(6), th)  # readings do not depend on d
        ctrl = self._control(x, self._reading(parts, now["pressure"]), w_hat, parts["integral"], k_n, noise, ref, th)
        u = ctrl["wrench"]
        # Equilibrium of the static push: every rate zero at the held command u = controller(z).
        cont = self._rates(x, w_a, p_f, w_hat, u, d, th)
        eqs = [cont["x_dot"], cont["w_a_dot"], cont["w_hat_dot"], ctrl["integral_next"] - parts["integral"],
               u - parts["u_prev"], (cont["pressure"] - p_f) if filtered else p_f,
               ((p_f if filtered else cont["pressure"]) - parts["p_held"]) if delayed else parts["p_held"]]
        eqs, fn_eq, u_eq = (ca.substitute(e, noise, ca.DM.zeros(n)) for e in (ca.vertcat(*eqs), cont["f_n"], u))
        self.equations = ca.Function("equilibrium_conditions", [z, d, k_n, ref, th], [eqs, fn_eq, u_eq],
                                     ["z", "d", "k_n", "ref", "theta"], ["residual", "f_n", "u"])
        q0, xi = ca.MX.sym("q0", 4), ca.MX.sym("xi", self.nz - 1)
        zc = self._chart_state(q0, xi)
        res = self.equations(z=zc, d=d, k_n=k_n, ref=ref, theta=th)["residual"]
        self.newton = ca.Function("newton", [xi, q0, d, k_n, ref, th], [res, ca.jacobian(res, xi), zc]).expand()
        # Continuous-time plant + low level + sensors, linearized in the chart: s = (xi_x 12, w_a, p_f, w_hat).
        cparts = self._split(zc)
        u_in = ca.MX.sym("u", 6)
        r = self._rates(cparts["x"], cparts["w_a"], cparts["p_f"], cparts["w_hat"], u_in, d, th)
        ns = 19 + n  # s = xi[:ns]; the integral is xi[ns]
        d_s = lambda e: ca.jacobian(e, xi)[:, :ns]  # noqa: E731
        d_I = lambda e: ca.jacobian(e, xi)[:, ns]  # noqa: E731
        x_sym = ca.MX.sym("x", 13)
        to_chart = ca.Function("to_chart", [x_sym, q0], [ca.jacobian(self._to_chart(q0, x_sym), x_sym)])
        chart_rate = ca.mtimes(to_chart(cparts["x"], q0), r["x_dot"])
        s_dot = ca.vertcat(chart_rate, r["w_a_dot"], r["p_f_dot"] if filtered else ca.MX.zeros(n), r["w_hat_dot"])
        plant = [d_s(s_dot), ca.jacobian(s_dot, u_in), ca.jacobian(s_dot, d), d_s(r["pressure"]), d_s(r["f_n"])]
        self.plant_terms = ca.Function("plant_terms", [xi, q0, u_in, d, th], plant,
                                       ["xi", "q0", "u", "d", "theta"], ["A_c", "B_u", "B_d", "C_p", "C_f"]).expand()
        # The controller at a sample, linearized: u = U_s s + U_I I + U_m m + ..., U_m affine in k_n.
        meas = ca.MX.sym("m", n)
        cmd = self._control(cparts["x"], meas, cparts["w_hat"], cparts["integral"], k_n, ca.DM.zeros(n), ref, th)
        U_m = ca.jacobian(cmd["wrench"], meas)
        terms = [d_s(cmd["wrench"]), d_I(cmd["wrench"]), U_m, ca.jacobian(U_m, k_n), d_s(cmd["integral_next"]),
                 d_I(cmd["integral_next"]), ca.jacobian(cmd["integral_next"], meas),
                 ca.jacobian(cmd["e_n"], meas), cmd["wrench"], cmd["e_n"], cmd["mode"]]
        self.controller_terms = ca.Function(
            "controller_terms", [xi, q0, meas, k_n, ref, th], terms,
            ["xi", "q0", "m", "k_n", "ref", "theta"],
            ["U_s", "U_I", "U_m", "dU_m_dk", "E_s", "E_I", "E_m", "C_e", "u", "e_n", "mode"]).expand()

    def _chart_state(self, q0, xi):
        return ca.vertcat(xi[:3], _chart(q0, xi[3:6]), xi[6:])

    def _to_chart(self, q0, x):
        return ca.vertcat(x[:3], _chart_inverse(q0, x[3:7]), x[7:])

    @functools.cached_property
    def rk4_step(self) -> ca.Function:
        """Return the nonlinear map of one period (RK4 at the plant step, command held, delays inside).

        A cross-check of the exact linearization at moderate stiffness (RK4 needs
        h |lambda| < 2.8 on the contact modes).
        """
        p, n = self.params, self.n
        S = self._symbols()
        z, d, k_n, noise, th, ref = (S[k] for k in ("z", "d", "k_n", "v", "theta", "ref"))
        parts = self._split(z)
        filtered, delayed = p.pressure_filter > 0, p.pressure_delay_steps > 0
        now = self._rates(parts["x"], parts["w_a"], parts["p_f"], parts["w_hat"], parts["u_prev"],
                          ca.DM.zeros(6), th)
        ctrl = self._control(parts["x"], self._reading(parts, now["pressure"]), parts["w_hat"], parts["integral"],
                             k_n, noise, ref, th)
        u_new, h, cuts = ctrl["wrench"], p.plant_dt, [0, 13, 19, 19 + n, 20 + n]

        def f(y, u):
            r = self._rates(*ca.vertsplit(y, cuts), u, d, th)
            return ca.vertcat(r["x_dot"], r["w_a_dot"], r["p_f_dot"] if filtered else ca.MX.zeros(n),
                              r["w_hat_dot"]), r["pressure"]

        y = ca.vertcat(parts["x"], parts["w_a"], parts["p_f"], parts["w_hat"])
        p_held, steps = ca.MX.zeros(n), p.substeps
        for j in range(steps):
            u = parts["u_prev"] if j < p.actuator_delay_steps else u_new
            if delayed and j == steps - p.pressure_delay_steps:  # the delay line holds the (filtered) reading
                p_held = y[19:19 + n] if filtered else f(y, u)[1]
            k1 = f(y, u)[0]
            k2 = f(y + h / 2 * k1, u)[0]
            k3 = f(y + h / 2 * k2, u)[0]
            k4 = f(y + h * k3, u)[0]
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            y = ca.vertcat(y[:3], y[3:7] / ca.norm_2(y[3:7]), y[7:])
        if not filtered:
            y = ca.vertcat(y[:19], ca.MX.zeros(n), y[19 + n:])
        z_next = ca.vertcat(y, ctrl["integral_next"], u_new, p_held)
        return ca.Function("sampled_loop", [z, d, k_n, noise, ref, th], [z_next, u_new, now["f_n"], ctrl["e_n"]],
                           ["z", "d", "k_n", "v", "ref", "theta"], ["z_next", "u", "f_n", "e_n"])

    def state_names(self) -> list[str]:
        """Return the names of the sampled loop's state entries, in order."""
        names = ["p_x", "p_y", "p_z", "dth_x", "dth_y", "dth_z", "v_x", "v_y", "v_z", "w_x", "w_y", "w_z"]
        names += [f"w_a{i}" for i in range(6)] + [f"p_f{i + 1}" for i in range(self.n)] + ["w_hat", "integral"]
        names += [f"u_prev{i}" for i in range(6)] + [f"p_held{i + 1}" for i in range(self.n)]
        return names

    # --- equilibrium -------------------------------------------------------------------------
    @functools.cached_property
    def _rest(self) -> tuple[np.ndarray, np.ndarray]:
        """Resting state with the tip plane on the surface (through the origin), and its attitude."""
        from ..sim.contact import Surface
        from ..sim.plant import SpatialPlant

        p = self.params
        plant = SpatialPlant(p.geometry, p.vehicle, Surface(point=(0.0, 0.0, 0.0), normal=p.surface_normal))
        x = plant.resting_state(standoff=0.0)
        return x, x[3:7].copy()

    def reference(self) -> np.ndarray:
        """Return the position and attitude reference: the resting pose on the surface."""
        x, q0 = self._rest
        return np.concatenate([x[:3], q0])

    def equilibria(self, thetas, d=None, k_n=0.5, tol: float = 1e-9, max_iter: int = 40, strict: bool = True):
        """Full-contact equilibria of the static push for a batch of models (rows of ``thetas``).

        Newton in the chart, all models at once. Returns (xi*, f_n*) with shapes (S, nz - 1), (S, N).
        A model without a full-contact equilibrium raises LinearizationError, or with
        ``strict=False`` gets NaN normal forces.
        """
        thetas = np.atleast_2d(np.asarray(thetas, float))
        S = len(thetas)
        d = np.zeros((S, 6)) if d is None else np.broadcast_to(np.asarray(d, float), (S, 6))
        k = np.broadcast_to(np.asarray(k_n, float), (S,))
        x_rest, q0 = self._rest
        normal = np.asarray(self.params.surface_normal, float)
        push = thetas[:, THETA.index("push_force")]
        pen = push / (self.n * thetas[:, 0])
        xi = np.zeros((S, self.nz - 1))
        xi[:, :3] = x_rest[:3] - normal * pen[:, None]
        ref = self.reference()
        F = self.newton.map(S)
        m = self.nz - 1

        def evaluate(xi):
            r, J, _ = F(xi.T, q0, d.T, k, ref, thetas.T)
            r = np.asarray(r).T
            return r, np.asarray(J).reshape(r.shape[1], m, S, order="F").transpose(2, 0, 1)

        # Start from the readings of an even share of the push and the command the controller gives there.
        gain, bias = (thetas[:, THETA.index(k)] for k in ("pressure_gain", "pressure_bias"))
        share = (gain * push / self.n + bias)[:, None]
        nsz = 19 + self.n
        xi[:, nsz - 1 - self.n:nsz - 1] = share
        xi[:, nsz + 7:] = share
        for _ in range(2):
            _, _, zg = F(xi.T, q0, d.T, k, ref, thetas.T)
            u = np.asarray(self.equations.map(S)(zg, d.T, k, ref, thetas.T)[2]).T
            xi[:, 12:18] = u
            xi[:, 20 + self.n:26 + self.n] = u
        r, J = evaluate(xi)
        limit = tol * np.maximum(1.0, push)
        for it in range(max_iter):
            # Each residual in the units of its unknowns (rows of stiff contact are ~k larger).
            worst = np.max(np.abs(r) / np.maximum(1.0, np.linalg.norm(J, axis=2)), axis=1)
            active = worst >= limit
            if not active.any():
                break
            norm = np.linalg.norm(r, axis=1)
            step = np.zeros_like(xi)
            act = np.flatnonzero(active)
            step[act] = -(np.linalg.pinv(J[act], rcond=1e-13) @ r[act][..., None])[..., 0]  # least squares, batched
            alpha = active.astype(float)
            for _ in range(12):  # backtracking: the mode logic is only smooth near full contact
                r_try, J_try = evaluate(xi + alpha[:, None] * step)
                ok = (np.linalg.norm(r_try, axis=1) < norm) | ~active
                if ok.all():
                    break
                alpha = np.where(ok, alpha, alpha / 4)
            xi = xi + alpha[:, None] * step
            r, J = r_try, J_try
        else:
            if strict:
                i = int(np.argmax(worst))
                raise LinearizationError(
                    f"equilibrium: Newton did not converge in {max_iter} iterations for model {i} "
                    f"(|residual| = {worst[i]:.3e}); theta = {dict(zip(THETA, thetas[i].round(6).tolist()))}, "
                    f"d = {d[i].tolist()}, k_n = {k[i]}")
        worst = np.max(np.abs(r) / np.maximum(1.0, np.linalg.norm(J, axis=2)), axis=1)
        converged = worst < limit
        zs = F(xi.T, q0, d.T, k, ref, thetas.T)[2]
        fn = np.asarray(self.equations.map(S)(zs, d.T, k, ref, thetas.T)[1]).T
        lost = np.flatnonzero((fn.min(axis=1) < self.params.gains.delta_F) | ~converged)
        if lost.size and strict:
            i = int(lost[0])
            raise LinearizationError(
                f"equilibrium: model {i} settles without full contact (normal forces {fn[i].round(4).tolist()} N, "
                f"delta_F = {self.params.gains.delta_F} N); theta = {dict(zip(THETA, thetas[i].round(6).tolist()))}, "
                f"d = {d[i].tolist()}, k_n = {k[i]}")
        fn[lost] = np.nan
        return xi, fn

    # --- linearization -----------------------------------------------------------------------
    @overload
    def linearize(self, thetas: Any = None, d: Any = None, k_n: float = 0.5,
                  strict: Literal[True] = True) -> list[Linearization]: ...

    @overload
    def linearize(self, thetas: Any = None, d: Any = None, k_n: float = 0.5, *,
                  strict: bool) -> list[Linearization | None]: ...

    def linearize(self, thetas: Any = None, d: Any = None, k_n: float = 0.5,
                  strict: bool = True) -> list[Linearization] | list[Linearization | None]:
        """Return the sampled loop linearized about each model's full-contact equilibrium (with static d).

        Exact zero-order-hold discretization of the continuous-time Jacobians (matrix exponentials
        over the delay and the rest of the period), so stiff contact needs no small step. With
        ``strict`` an equilibrium that is not found raises; otherwise its model's entry is None.
        """
        thetas = np.atleast_2d(self.params.theta() if thetas is None else np.asarray(thetas, float))
        S = len(thetas)
        d = np.zeros((S, 6)) if d is None else np.broadcast_to(np.asarray(d, float), (S, 6))
        xi, fn = self.equilibria(thetas, d, k_n, strict=strict)
        _, q0 = self._rest
        ref = self.reference()
        zs = np.asarray(self.newton.map(S)(xi.T, q0, d.T, k_n, ref, thetas.T)[2])
        parts = self._split(np.arange(self.nz))
        u_star = zs[parts["u_prev"]]
        meas = self._measured(zs, parts, fn, thetas)
        P = [np.asarray(a) for a in self.plant_terms.map(S)(xi.T, q0, u_star, d.T, thetas.T)]
        C = [np.asarray(a) for a in self.controller_terms.map(S)(xi.T, q0, meas, k_n, ref, thetas.T)]
        self._flows = self._segment_flows(P, S)
        return [None if np.isnan(fn[i]).any() else self._discretize(i, P, C, xi[i], fn[i], k_n, meas[:, i])
                for i in range(S)]

    def _measured(self, zs, parts, fn, thetas):
        """Return the pressure readings the controller sees at each equilibrium, (N, S)."""
        p = self.params
        if p.pressure_delay_steps > 0:
            return zs[parts["p_held"]]
        if p.pressure_filter > 0:
            return zs[parts["p_f"]]
        gain, bias = (thetas[:, THETA.index(k)] for k in ("pressure_gain", "pressure_bias"))
        return (gain[:, None] * fn + bias[:, None]).T

    def _segments(self) -> dict:
        """Lengths of the pieces of one period: the actuator delay, the rest, and up to the pressure sample."""
        p = self.params
        T, h = 1.0 / p.rate_hz, p.plant_dt
        ta = min(p.actuator_delay_steps * h, T)
        tp = T - p.pressure_delay_steps * h
        seg = {"delay": ta, "rest": T - ta}
        if p.pressure_delay_steps > 0:
            seg["sample"] = tp if tp <= ta else tp - ta
        return seg

    def _segment_flows(self, P, S) -> dict:
        """(Phi, Gamma_u, Gamma_d) of every segment for every model, by batched exact ZOH."""
        ns = 19 + self.n
        blocks = np.zeros((S, ns + 12, ns + 12))
        for i in range(S):
            col = lambda M, w: M[:, i * w:(i + 1) * w]  # noqa: E731
            blocks[i, :ns, :ns], blocks[i, :ns, ns:ns + 6], blocks[i, :ns, ns + 6:] = (
                col(P[0], ns), col(P[1], 6), col(P[2], 6))
        out = {}
        for name, tau in self._segments().items():
            E = expm_batch(blocks * tau)
            out[name] = (E[:, :ns, :ns], E[:, :ns, ns:ns + 6], E[:, :ns, ns + 6:])
        return out

    def _discretize(self, i, P, C, xi, fn, k_n, meas) -> Linearization:
        p, n = self.params, self.n
        ns = 19 + n
        col = lambda M, w: M[:, i * w:(i + 1) * w]  # noqa: E731
        A_c, B_u, B_d, C_p, C_f = (col(M, w) for M, w in zip(P, (ns, 6, 6, ns, ns)))
        U_s, U_I, U_m, dU, E_s, E_I, E_m, C_e = (col(M, w) for M, w in zip(C[:8], (ns, 1, n, 1, ns, 1, n, n)))
        dU = dU.reshape(6, n, order="F")
        T, h = 1.0 / p.rate_hz, p.plant_dt
        ta = min(p.actuator_delay_steps * h, T)
        tp = T - p.pressure_delay_steps * h

        flows = {name: tuple(F[i] for F in f) for name, f in self._flows.items()}

        # Augmented state xi_k = (s, I, u_prev, p_held); the command u_k = U_s s + U_I I + U_m m_k.
        m = ns + 1 + 6 + n
        sl = dict(s=slice(0, ns), I=slice(ns, ns + 1), u=slice(ns + 1, ns + 7), h=slice(ns + 7, m))
        reading = C_p.copy()  # the (filtered) reading as a function of s, before any delay
        if p.pressure_filter > 0:
            reading[:] = 0.0
            reading[:, ns - 1 - n:ns - 1] = np.eye(n)
        Mx = np.zeros((n, m))  # what the controller reads at sample k, as a function of xi_k
        if p.pressure_delay_steps > 0:
            Mx[:, sl["h"]] = np.eye(n)
        else:
            Mx[:, sl["s"]] = reading
        Ux = np.zeros((6, m))
        Ux[:, sl["s"]], Ux[:, sl["I"]] = U_s, U_I
        Ux_k = dU @ Mx  # d(Ux)/dk_n: the torque k_n e_n is the only place k_n enters
        Ux += U_m @ Mx
        Phi1, Gu1, Gd1 = flows["delay"]
        Phi2, Gu2, Gd2 = flows["rest"]

        def propagate(Ux):
            A = np.zeros((m, m))
            s_mid = np.zeros((ns, m))  # s at the end of the delay segment, over xi_k
            s_mid[:, sl["s"]], s_mid[:, sl["u"]] = Phi1, Gu1
            A[sl["s"]] = Phi2 @ s_mid + Gu2 @ Ux
            A[sl["I"], sl["s"]], A[sl["I"], sl["I"]] = E_s, E_I
            A[sl["I"]] += E_m @ Mx
            A[sl["u"]] = Ux
            if p.pressure_filter <= 0:  # unused filter states: zero instead of eigenvalues at 1
                A[ns - 1 - n:ns - 1] = 0.0
            if p.pressure_delay_steps > 0:  # the reading sampled at tp, inside one of the two segments
                Pt, Gt, _ = flows["sample"]
                if tp <= ta:
                    s_t = np.zeros((ns, m))
                    s_t[:, sl["s"]], s_t[:, sl["u"]] = Pt, Gt
                else:
                    s_t = Pt @ s_mid + Gt @ Ux
                A[sl["h"]] = reading @ s_t
            return A

        A = propagate(Ux)
        A_k = propagate(Ux + Ux_k) - A  # exactly affine in k_n at this operating point
        du = dU @ meas  # how the command moves with k_n at the operating point
        b_k = np.zeros(m)
        b_k[sl["s"]], b_k[sl["u"]] = Gu2 @ du, du
        if p.pressure_delay_steps > 0 and tp > ta:
            b_k[sl["h"]] = reading @ flows["sample"][1] @ du
        B_dist = np.zeros((m, 6))
        B_dist[sl["s"]] = Phi2 @ Gd1 + Gd2
        def noise_input(U_m):
            B = np.zeros((m, n))
            B[sl["s"]], B[sl["u"]], B[sl["I"]] = Gu2 @ U_m, U_m, E_m
            return B

        B_v = noise_input(U_m)
        B_v_k = noise_input(U_m + dU) - B_v
        Cf = np.zeros((n, m))
        Cf[:, sl["s"]] = C_f
        Ce = C_e @ Mx
        Ctau = Ux[3:6]
        u_star = col(C[8], 1).ravel()
        names = self.state_names()
        names = names[:ns] + ["integral"] + [f"u_prev{j}" for j in range(6)] + [f"p_held{j + 1}" for j in range(n)]
        return Linearization(A=A, A_k=A_k, b_k=b_k, B_d=B_dist, B_v=B_v, B_v_k=B_v_k, C_f=Cf, C_tau=Ctau,
                             C_tau_k=Ux_k[3:6], C_e=Ce, f_n=fn,
                             tau=u_star[3:6], k_n=float(k_n), xi=xi, state_names=names)
