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

import casadi as ca
import numpy as np

from .. import model
from ..control.gains import Gains
from ..geometry import EndEffector
from ..sim.plant import Vehicle
from ..sim.scenario import Scenario

__all__ = ["THETA", "LoopParameters", "SampledLoop", "Linearization", "LinearizationError"]


class LinearizationError(RuntimeError):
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
        c, a, s = sc.contact, sc.actuator, sc.sensors
        n = sc.geometry.n_wheels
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
        n = int(round(1.0 / (self.rate_hz * self.plant_dt)))
        if n < 1 or abs(n * self.plant_dt * self.rate_hz - 1.0) > 1e-9:
            raise ValueError(f"controller.rate_hz: the period 1/{self.rate_hz} s is not a whole number of "
                             f"plant steps dt = {self.plant_dt} s")
        return n

    def theta(self) -> np.ndarray:
        v = self.vehicle
        return np.array([self.stiffness, self.damping, *self.mu, v.mass, *v.inertia_entries, *v.com_offset,
                         max(self.actuator_lag, 1e-4), self.pressure_filter if self.pressure_filter > 0 else 1.0,
                         self.pressure_gain, self.pressure_bias, self.observer_gain, self.push_force], dtype=float)

    def structure(self) -> tuple:
        """What the generated map depends on besides theta (models with equal structure share one map)."""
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
    C_f: np.ndarray  # true normal forces (N) as a function of the state
    C_tau: np.ndarray  # commanded torque (3) as a function of the state
    C_e: np.ndarray  # normal-force errors e_n (one per plane) as measured, as a function of the state
    f_n: np.ndarray  # equilibrium normal forces
    tau: np.ndarray  # equilibrium commanded torque
    k_n: float
    xi: np.ndarray  # the equilibrium in chart coordinates
    state_names: list[str]

    def at(self, k_n: float) -> np.ndarray:
        return self.A + (k_n - self.k_n) * self.A_k

    def spectral_radius(self, k_n: float | None = None) -> float:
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

    # --- the map -----------------------------------------------------------------------------
    def _build(self):
        p, n = self.params, self.n
        z, d, k_n = ca.MX.sym("z", self.nz), ca.MX.sym("d", 6), ca.MX.sym("k_n")
        noise, th = ca.MX.sym("v", n), ca.MX.sym("theta", len(THETA))
        ref = ca.MX.sym("ref", 7)  # ref_p, ref_quat (static push: zero reference velocity)
        push = th[THETA.index("push_force")]
        parts = self._split(z)
        rp = self._rhs_params(th)
        gains, b = p.gains, p.believed
        filtered, delayed = p.pressure_filter > 0, p.pressure_delay_steps > 0
        kin = model.function("kinematics_spatial")

        def rates(x, w_a, p_f, w_hat, u, d=d):
            return self.rhs(x=x, w_a=w_a, p_f=p_f, w_hat=w_hat, u=u, d=d, **rp)

        def control(x, reading, w_hat, integral):
            R = kin(x[3:7], ca.DM.zeros(6))[2]
            return self.controller(
                fn=reading + noise, p=x[:3], quat=x[3:7], v=ca.mtimes(R, x[7:10]), omega=x[10:13], est_fz=w_hat,
                ref_p=ref[:3], ref_v=ca.DM.zeros(3), ref_a=ca.DM.zeros(3), ref_quat=ref[3:7], ref_fz=push,
                integral=integral, k_p=gains.k_p, k_d=gains.k_d, k_R=gains.k_R, k_w=gains.k_w,
                k_force=[gains.k_f, gains.k_I], tau_max=gains.torque_limit(), delta_F=gains.delta_F,
                dt=1.0 / p.rate_hz, m=b.mass, J=b.inertia_entries, g=b.gravity, k_n=ca.repmat(k_n, n, 1),
                points=p.geometry.contact_points.ravel())

        x, w_a, p_f, w_hat = parts["x"], parts["w_a"], parts["p_f"], parts["w_hat"]
        now = rates(x, w_a, p_f, w_hat, parts["u_prev"], ca.DM.zeros(6))  # readings do not depend on d
        reading = parts["p_held"] if delayed else (p_f if filtered else now["pressure"])
        ctrl = control(x, reading, w_hat, parts["integral"])
        u_new = ctrl["wrench"]
        h, sizes = p.plant_dt, [0, 13, 19, 19 + n, 20 + n]

        def f(y, u):
            r = rates(*ca.vertsplit(y, sizes), u)
            return ca.vertcat(r["x_dot"], r["w_a_dot"], r["p_f_dot"] if filtered else ca.MX.zeros(n),
                              r["w_hat_dot"]), r["pressure"]

        u_hold = ca.MX.sym("u_hold", 6)
        y = ca.vertcat(x, w_a, p_f, w_hat)
        p_held = ca.MX.zeros(n)
        steps = p.substeps
        for j in range(steps):
            u = parts["u_prev"] if j < p.actuator_delay_steps else u_hold
            if delayed and j == steps - p.pressure_delay_steps:
                p_held = f(y, u)[1]
            k1 = f(y, u)[0]
            k2 = f(y + h / 2 * k1, u)[0]
            k3 = f(y + h / 2 * k2, u)[0]
            k4 = f(y + h * k3, u)[0]
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            y = ca.vertcat(y[:3], y[3:7] / ca.norm_2(y[3:7]), y[7:])
        if not filtered:  # unused states decay at once instead of showing as eigenvalues at 1
            y = ca.vertcat(y[:19], ca.MX.zeros(n), y[19 + n:])
        # One period with the command u held: everything but the controller.
        self.propagate = ca.Function("propagate", [z, u_hold, d, th], [y, p_held],
                                     ["z", "u", "d", "theta"], ["y_next", "p_held"])
        self.command = ca.Function("command", [z, k_n, noise, ref, th],
                                   [u_new, ctrl["integral_next"], ctrl["e_n"], ctrl["mode"], now["f_n"]],
                                   ["z", "k_n", "v", "ref", "theta"], ["u", "integral_next", "e_n", "mode", "f_n"])
        head, held = self.propagate(z, u_new, d, th)
        z_next = ca.vertcat(head, ctrl["integral_next"], u_new, held)
        self.step = ca.Function("sampled_loop", [z, d, k_n, noise, ref, th],
                                [z_next, u_new, now["f_n"], ctrl["e_n"], ctrl["mode"]],
                                ["z", "d", "k_n", "v", "ref", "theta"], ["z_next", "u", "f_n", "e_n", "mode"])
        # Equilibrium of the static push: every rate zero at the held command u = controller(z).
        cont = rates(x, w_a, p_f, w_hat, u_new)
        eqs = [cont["x_dot"], cont["w_a_dot"], cont["w_hat_dot"], ctrl["integral_next"] - parts["integral"],
               u_new - parts["u_prev"], (cont["pressure"] - p_f) if filtered else p_f,
               (cont["pressure"] - parts["p_held"]) if delayed else parts["p_held"]]
        eqs, fn_eq, u_eq = (ca.substitute(e, noise, ca.DM.zeros(n)) for e in (ca.vertcat(*eqs), cont["f_n"], u_new))
        self.equations = ca.Function("equilibrium_conditions", [z, d, k_n, ref, th], [eqs, fn_eq, u_eq],
                                     ["z", "d", "k_n", "ref", "theta"], ["residual", "f_n", "u"])
        # The same in the chart: Newton terms and the linearization.
        q0, xi = ca.MX.sym("q0", 4), ca.MX.sym("xi", self.nz - 1)
        zc = ca.vertcat(xi[:3], _chart(q0, xi[3:6]), xi[6:])
        res = self.equations(z=zc, d=d, k_n=k_n, ref=ref, theta=th)["residual"]
        self.newton = ca.Function("newton", [xi, q0, d, k_n, ref, th], [res, ca.jacobian(res, xi), zc]).expand()
        # Linearization, chain rule at the operating point (xi*, u*): A(k) = G_xi + G_u U_xi(k), with
        # U_xi affine in k_n (the torque is k_n e_n + ...), so A(k) = A(k0) + (k - k0) G_u dU_xi/dk.
        u_in = ca.MX.sym("u", 6)
        head, held = self.propagate(zc, u_in, d, th)
        cmd = self.command(z=zc, k_n=k_n, v=noise, ref=ref, theta=th)
        G = ca.vertcat(head[:3], _chart_inverse(q0, head[3:7]), head[7:], cmd["integral_next"], u_in, held)
        U_xi = ca.jacobian(cmd["u"], xi)
        fn = self.equations(z=zc, d=d, k_n=k_n, ref=ref, theta=th)["f_n"]
        self.jacobians = ca.Function(
            "linearization", [xi, q0, d, k_n, noise, ref, th, u_in],
            [ca.jacobian(G, xi), ca.jacobian(G, u_in), ca.jacobian(G, d), U_xi, ca.jacobian(U_xi, k_n),
             ca.jacobian(cmd["u"], noise), ca.jacobian(fn, xi), ca.jacobian(cmd["e_n"], xi), cmd["u"], fn],
            ["xi", "q0", "d", "k_n", "v", "ref", "theta", "u"],
            ["G_xi", "G_u", "G_d", "U_xi", "dU_dk", "U_v", "C_f", "C_e", "u_star", "f_n"]).expand()

    def state_names(self) -> list[str]:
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
        x, q0 = self._rest
        return np.concatenate([x[:3], q0])

    def equilibria(self, thetas, d=None, k_n=0.5, tol: float = 1e-9, max_iter: int = 40):
        """Full-contact equilibria of the static push for a batch of models (rows of ``thetas``).

        Newton in the chart, all models at once. Returns (xi*, f_n*) with shapes (S, nz - 1), (S, N).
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

        # Start from the command the controller gives at the resting guess, held and estimated.
        for _ in range(2):
            _, _, zg = F(xi.T, q0, d.T, k, ref, thetas.T)
            u = np.asarray(self.equations.map(S)(zg, d.T, k, ref, thetas.T)[2]).T
            xi[:, 12:18] = u
            xi[:, 20 + self.n:26 + self.n] = u
        r, J = evaluate(xi)
        limit = tol * np.maximum(1.0, push)
        for it in range(max_iter):
            worst = np.max(np.abs(r), axis=1)
            active = worst >= limit
            if not active.any():
                break
            norm = np.linalg.norm(r, axis=1)
            step = np.zeros_like(xi)
            for i in np.flatnonzero(active):
                step[i] = np.linalg.lstsq(J[i], -r[i], rcond=None)[0]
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
            i = int(np.argmax(worst))
            raise LinearizationError(
                f"equilibrium: Newton did not converge in {max_iter} iterations for model {i} "
                f"(|residual| = {worst[i]:.3e}); theta = {dict(zip(THETA, thetas[i].round(6).tolist()))}, "
                f"d = {d[i].tolist()}, k_n = {k[i]}")
        fn = np.stack([np.asarray(self.equations(
            z=np.asarray(self.newton(xi[i], q0, d[i], k[i], ref, thetas[i])[2]).ravel(), d=d[i], k_n=k[i], ref=ref,
            theta=thetas[i])["f_n"]).ravel() for i in range(S)])
        return xi, fn

    # --- linearization -----------------------------------------------------------------------
    def linearize(self, thetas=None, d=None, k_n: float = 0.5) -> list[Linearization]:
        """The sampled loop linearized about each model's full-contact equilibrium (with static d)."""
        thetas = np.atleast_2d(self.params.theta() if thetas is None else np.asarray(thetas, float))
        S, m = len(thetas), self.nz - 1
        d = np.zeros((S, 6)) if d is None else np.broadcast_to(np.asarray(d, float), (S, 6))
        xi, _ = self.equilibria(thetas, d, k_n)
        _, q0 = self._rest
        ref, zero = self.reference(), np.zeros(self.n)
        cmd = self.command.map(S)
        zs = np.asarray(self.newton.map(S)(xi.T, q0, d.T, k_n, ref, thetas.T)[2])
        u_star = np.asarray(cmd(zs, k_n, zero, ref, thetas.T)[0])
        out = self.jacobians.map(S)(xi.T, q0, d.T, k_n, zero, ref, thetas.T, u_star)
        G_xi, G_u, G_d, U_xi, dU, U_v, C_f, C_e, u, fn = (np.asarray(a) for a in out)
        n, lin = self.n, []
        for i in range(S):
            col = lambda M, w: M[:, i * w:(i + 1) * w]  # noqa: E731
            Gu = col(G_u, 6)
            lin.append(Linearization(
                A=col(G_xi, m) + Gu @ col(U_xi, m), A_k=Gu @ col(dU, 1).reshape(6, m, order="F"),
                B_d=col(G_d, 6), B_v=Gu @ col(U_v, n), C_f=col(C_f, m), C_tau=col(U_xi, m)[3:6],
                C_e=col(C_e, m), f_n=fn[:, i], tau=u[3:6, i], k_n=float(k_n), xi=xi[i],
                state_names=self.state_names()))
        return lin
