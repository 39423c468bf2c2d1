"""Replay a log through the model: multi-step-ahead prediction over short windows, and closed loop.

Open-loop replay of a contact system drifts within a second, so the workflow compares the model
with the measurement the way prediction-error methods do: from the *measured* state at the start
of each short window, the model is driven by the *logged* command for a fraction of a second and
its prediction of every measured channel (pose, velocities, wheel pressure readings, FT sensor)
is compared with the log. :class:`WindowPredictor` does this for many windows and many parameter
vectors at once: all (window, parameter vector) pairs are one batch of the compiled plant
(:class:`~symslide.sim.compiled_plant.BatchedPlant`), stepped at the plant rate.

How each candidate effect enters (every one a parameter of the simulator's own blocks or of the
derived model, nothing re-derived here):

* actuator delay and lag, force-production scale and bias: the low-level chain applied to the
  logged command (delay, first-order lag, saturation as in :mod:`symslide.sim.lowlevel`; a
  fractional delay is interpolated between plant steps so that it can be fitted smoothly);
* contact stiffness, damping, friction level and anisotropy, and the wheel distance (knob
  ``wheel_delta``: true minus configured r_d, m): per-instance contact parameters and wheel
  geometry of the batched plant;
* pressure-sensor gain, bias and delay: the sensor model applied to the predicted normal forces;
* CoM offset, mass and inertia error: each instance of the batched plant carries its own
  vehicle (the vehicle is an input of the compiled model terms,
  :meth:`~symslide.sim.compiled_plant.BatchedPlant.set_vehicles`), so a vehicle different from
  the configured one is exact, in free flight and in contact.
* surface tilt: the world is rotated so that the tilted surface becomes the baked one, and the
  gravity difference is applied as a wrench through G of the derived model (``rigid_body_*``).
* surface offset (a surface estimated from the log, along its normal): the world is translated
  so that the true surface becomes the baked one (after the tilt's rotation).

:func:`closed_loop` re-simulates the whole log with the configured controller driven by the
logged references, through the simulator's own blocks (:func:`symslide.loop.python.build_loop`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .. import model
from ..io.log import Log
from .base import DiscrepancyError, ModelConfig, channel_names

__all__ = ["KNOBS", "Knobs", "WindowPredictor", "Prediction", "closed_loop", "measured_channels",
           "log_state"]


def _knob_names(n_wheels: int) -> list[str]:
    names = ["com_x", "com_y", "com_z", "mass_delta", "inertia_xx", "inertia_yy", "inertia_zz",
             "lag_tau", "delay", "fscale_x", "fscale_y", "fscale_z", "fbias_x", "fbias_y", "fbias_z",
             "stiffness", "damping", "mu", "mu_ratio", "tilt_x", "tilt_y", "pdelay", "wheel_delta",
             "surface_offset"]
    names += [f"pgain_{i + 1}" for i in range(n_wheels)] + [f"pbias_{i + 1}" for i in range(n_wheels)]
    return names


KNOBS = _knob_names  #: knob names for a wheel count (the predictor's parameter vector)


@dataclass
class Knobs:
    """The predictor's parameter vector: names and the nominal values of a configuration."""

    names: list
    nominal: np.ndarray

    @classmethod
    def of(cls, config: ModelConfig) -> "Knobs":
        """Return the knob names and nominal values of ``config``."""
        sc = config.scenario()
        n = sc.geometry.n_wheels
        names = _knob_names(n)
        v = dict.fromkeys(names, 0.0)
        c = np.asarray(sc.vehicle.com_offset, float)
        v.update(com_x=c[0], com_y=c[1], com_z=c[2])
        for name in ("pgain_%d" % (i + 1) for i in range(n)):
            v[name] = 1.0
        s = sc.sensors
        for i in range(n):
            v[f"pgain_{i + 1}"] = float(np.broadcast_to(s.get("pressure_gain", 1.0), (n,))[i])
            v[f"pbias_{i + 1}"] = float(np.broadcast_to(s.get("pressure_bias", 0.0), (n,))[i])
        v["pdelay"] = s.get("pressure_delay_steps", 0) * sc.dt
        a = sc.actuator
        v["lag_tau"] = float(np.max(np.atleast_1d(a.get("time_constant", 0.0))))
        v["delay"] = a.get("delay_steps", 0) * sc.dt
        stiff = sc.contact.per_wheel("stiffness", n)
        damp = sc.contact.per_wheel("damping", n)
        mu_r = sc.contact.per_wheel("mu_roll", n)
        mu_l = sc.contact.per_wheel("mu_lateral", n)
        v.update(stiffness=float(stiff.mean()), damping=float(damp.mean()), mu=float(mu_r.mean()),
                 mu_ratio=float(mu_l.mean() / max(mu_r.mean(), 1e-12)))
        for ax in "xyz":
            v[f"fscale_{ax}"] = 1.0
        extra = config.extra
        for ax in "xyz":
            v[f"fscale_{ax}"] = float(extra.get("force_scale", {}).get(ax, 1.0))
            v[f"fbias_{ax}"] = float(extra.get("force_bias", {}).get(ax, 0.0))
        if "actuator_delay" in extra:
            v["delay"] = float(extra["actuator_delay"]["delay"])
        if "pressure_delay" in extra:
            v["pdelay"] = float(extra["pressure_delay"]["delay"])
        t = extra.get("surface_tilt", {})
        v["tilt_x"], v["tilt_y"] = float(t.get("about_x", 0.0)), float(t.get("about_y", 0.0))
        return cls(names, np.array([v[k] for k in names], dtype=float))

    def index(self, name: str) -> int:
        """Return the position of knob ``name`` in the vector."""
        return self.names.index(name)


def log_state(log: Log, k: np.ndarray, planar: bool) -> np.ndarray:
    """Plant states (len(k), n_x) of the log's samples ``k`` (measured pose and twist)."""
    R = log.rotation()[k]
    p, q, v, w = log.position()[k], log.quaternion()[k], log.velocity()[k], log.omega()[k]
    v_b = np.einsum("tji,tj->ti", R, v)
    if planar:
        theta = -2.0 * np.arctan2(q[:, 2], q[:, 0])  # the controller's planar_angle, vectorized
        return np.column_stack([p[:, 0], p[:, 2], theta, v_b[:, 0], v_b[:, 2], -w[:, 1]])
    return np.column_stack([p, q, v_b, w])


def _spatial(X: np.ndarray, planar: bool):
    """(p_W, R, v_W, omega_B) of plant states X (..., n_x)."""
    kin = model.numpy_module("spatial").kinematics_spatial
    shape = X.shape[:-1]
    Xf = X.reshape(-1, X.shape[-1])
    if planar:
        th = Xf[:, 2]
        q = np.column_stack([np.cos(th / 2), np.zeros_like(th), -np.sin(th / 2), np.zeros_like(th)])
        p = np.column_stack([Xf[:, 0], np.zeros_like(th), Xf[:, 1]])
        vb = np.column_stack([Xf[:, 3], np.zeros_like(th), Xf[:, 4]])
        w = np.column_stack([np.zeros_like(th), -Xf[:, 5], np.zeros_like(th)])
    else:
        p, q, vb, w = Xf[:, :3], Xf[:, 3:7], Xf[:, 7:10], Xf[:, 10:13]
    R = np.asarray(kin(q, np.zeros((len(q), 6)))[2])
    v = np.einsum("tij,tj->ti", R, vb)
    return (p.reshape(shape + (3,)), R.reshape(shape + (3, 3)), v.reshape(shape + (3,)),
            w.reshape(shape + (3,)))


def _rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    flat = R.reshape(-1, 3, 3)
    return Rotation.from_matrix(flat).as_rotvec().reshape(R.shape[:-2] + (3,))


def measured_channels(log: Log, planar: bool) -> dict[str, np.ndarray]:
    """Return the log's measured values of every residual channel the predictor produces.

    Attitude channels are zero: the attitude residual is taken relative to the measurement.
    """
    n = log.n_wheels
    out = {}
    p, v, w = log.position(), log.velocity(), log.omega()
    for i, a in enumerate("xyz"):
        out[f"pos_{a}"], out[f"vel_{a}"], out[f"omega_{a}"] = p[:, i], v[:, i], w[:, i]
        out[f"att_{a}"] = np.zeros(len(p))
    if log.has(*[f"fn_{i + 1}" for i in range(n)]):
        for i in range(n):
            out[f"fn_{i + 1}"] = log[f"fn_{i + 1}"]
    if log.has("ft_fx", "ft_fy", "ft_fz", "ft_tx", "ft_ty", "ft_tz"):
        for c in ("ft_fx", "ft_fy", "ft_fz", "ft_tx", "ft_ty", "ft_tz"):
            out[c] = log[c]
    names = channel_names(planar, n, any(k.startswith("fn_") for k in out), "ft_fx" in out)
    return {k: np.asarray(out[k], float) for k in names}


@dataclass
class Prediction:
    """Residuals of a batch.

    ``residuals[channel]`` and ``predicted[channel]`` are (n_vectors, n_windows, n_scored),
    ``samples`` the scored sample indices (n_windows, n_scored).
    """

    residuals: dict
    samples: np.ndarray
    predicted: dict


@dataclass
class _Run:
    """One batched run of the windows: B = V x W instances (knob vector, window).

    ``applied`` is the wrench at every plant step (B, S, n_dof); ``R_tilt`` the surface tilt per
    instance (None: no instance tilted); ``shift`` the translation (B, 3) applied after the tilt
    for a surface offset (None: none); ``vehicle`` the (mass, principal inertias, CoM) per
    instance (the batch's vehicles; their gravity wrench enters the tilt correction);
    ``held_rows`` the log rows whose plant steps hold one wrench (one C call; None: step by step).
    """

    applied: np.ndarray
    batch: Any
    X0: np.ndarray
    R_tilt: np.ndarray | None
    surface_point: np.ndarray
    vehicle: tuple[np.ndarray, np.ndarray, np.ndarray]
    held_rows: np.ndarray | None
    n_vectors: int
    shift: np.ndarray | None = None  #: (B, 3) world shift that maps the true surface onto the baked one


class WindowPredictor:
    """Multi-step-ahead prediction of a log's channels from its measured states.

    Parameters
    ----------
    log : Log
    config : ModelConfig
        The model; its scenario's vehicle, surface and time step are baked into the compiled
        plant, everything else is a knob (:class:`Knobs`; the wheel distance relative to the
        scenario's, a per-instance geometry of the batched plant).
    starts : array of int
        Window start samples.
    horizon : int
        Samples predicted per window (window length horizon / rate).
    skip : int
        First samples of each window not scored (the pressure delay needs a history).
    warm : int
        Samples of logged command run through the actuator model before each window, so that
        its lag starts in the state the logged history leaves it in.
    threads : int, optional
        Threads of the batched plant.
    """

    #: Step a log sample's plant steps in one C call where the wrench is held over it (same
    #: result as one call per step; False: one call per plant step, for checking that).
    hold_runs = True

    def __init__(self, log: Log, config: ModelConfig, starts, horizon: int = 25, skip: int = 3,
                 warm: int = 20, threads: int | None = None):
        from ..sim.compiled_plant import BatchedPlant  # noqa: F401 - fail early without a compiler
        from ..sim.plant import PlanarPlant, SpatialPlant

        self.log, self.config = log, config
        self.sc = sc = config.scenario()
        self.planar = config.planar
        self.knobs = Knobs.of(config)
        self.n = sc.geometry.n_wheels
        if log.n_wheels != self.n:
            raise DiscrepancyError(f"{log.where}: {log.n_wheels} wheels in the log, {self.n} in the model "
                                   f"configuration {config.source}")
        rate = float(log.meta["sample_rate_hz"])
        self.n_sub = int(round(1.0 / (rate * sc.dt)))
        if abs(self.n_sub * sc.dt * rate - 1.0) > 1e-6:
            raise DiscrepancyError(f"{config.source}: scenario.dt: {sc.dt} s does not divide the log's "
                                   f"sample period 1/{rate} s")
        if s := sc.sensors.get("pressure_time_constant", 0.0):
            raise DiscrepancyError(f"{config.source}: sensors.pressure_time_constant = {s}: the window "
                                   "predictor models the pressure delay, not a filter; set it to 0")
        if sc.uncertainty.get("source", "none") not in ("none", "constant"):
            raise DiscrepancyError(f"{config.source}: uncertainty.source = {sc.uncertainty['source']!r}: the "
                                   "window predictor replays the logged command and supports 'none' or "
                                   "'constant' only")
        self.horizon, self.skip, self.warm = int(horizon), int(skip), int(warm)
        self.starts = np.asarray(starts, dtype=int)
        T = log.n_samples
        if len(self.starts) == 0:
            raise DiscrepancyError(f"{log.where}: no prediction windows (the log has {T} samples)")
        if self.starts.min() < self.warm or self.starts.max() + self.horizon >= T:
            raise DiscrepancyError(f"{log.where}: windows need samples {self.starts.min() - self.warm} .. "
                                   f"{self.starts.max() + self.horizon}; the log has {T}")
        cls = PlanarPlant if self.planar else SpatialPlant
        self.template = cls(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
        self.threads = threads
        self.measured = measured_channels(log, self.planar)
        self.channels = list(self.measured)
        self.cmd = np.column_stack([log.cmd_force(), log.cmd_torque()])
        self.X0 = log_state(log, self.starts, self.planar)
        self.R_meas, self.p_meas = log.rotation(), log.position()
        self._batches: dict = {}  # recent batched plants by their contact / geometry arrays
        self.evaluations = 0

    # --- the low-level chain -----------------------------------------------------------
    def _applied(self, K: np.ndarray) -> np.ndarray:
        """(V, W, S, 6) wrench applied at each plant step of each window for each knob vector."""
        kn, dt, ns = self.knobs, self.sc.dt, self.n_sub
        V, W = len(K), len(self.starts)
        S_w, S = self.warm * ns, (self.warm + self.horizon) * ns
        idx = self.starts[:, None] - self.warm + np.arange(S)[None, :] // ns  # (W, S) log sample
        U = self.cmd[idx]  # (W, S, 6) ZOH of the logged command at the plant rate
        delay = np.maximum(K[:, kn.index("delay")], 0.0)
        tau = np.maximum(K[:, kn.index("lag_tau")], 0.0)
        shift = delay / dt  # plant steps
        i0 = np.floor(shift).astype(int)
        frac = shift - i0
        out = np.empty((V, W, S - S_w, 6))
        a = np.where(tau > 0, np.exp(-dt / np.where(tau > 0, tau, 1.0)), 0.0)
        steps = np.arange(S)
        for v in range(V):
            j0 = np.clip(steps - i0[v], 0, S - 1)
            j1 = np.clip(steps - i0[v] - 1, 0, S - 1)
            Ud = (1 - frac[v]) * U[:, j0] + frac[v] * U[:, j1]
            if a[v] > 0:
                y = Ud[:, 0].copy()
                Y = np.empty_like(Ud)
                for s in range(S):
                    y = a[v] * y + (1 - a[v]) * Ud[:, s]
                    Y[:, s] = y
                Ud = Y
            out[v] = Ud[:, S_w:]
        act = self.sc.actuator
        f_lim, t_lim = act.get("force_limit", np.inf), act.get("torque_limit", np.inf)
        lim = np.array([f_lim] * 3 + [t_lim] * 3, dtype=float)
        out = np.clip(out, -lim, lim)
        scale = np.stack([K[:, kn.index(f"fscale_{a}")] for a in "xyz"], axis=1)  # (V, 3)
        bias = np.stack([K[:, kn.index(f"fbias_{a}")] for a in "xyz"], axis=1)
        out[..., :3] = out[..., :3] * scale[:, None, None, :] + bias[:, None, None, :]
        if self.sc.uncertainty.get("source") == "constant":
            out = out - np.asarray(self.sc.uncertainty.get("bias", np.zeros(6)), float)
        return out

    # --- vehicle and surface differences through the derived model --------------------------
    def _rigid_body(self, X: np.ndarray, m, J, rc):
        """Return (M, C nu, G) of the derived model at the rows of X.

        From its generated numpy module, vectorized over the rows of X, for vehicles m (B,),
        J (B, 3) principal inertias, rc (B, 3) CoM offsets; the products of inertia are the
        baked vehicle's.
        """
        v = self.sc.vehicle
        B = len(X)
        m = np.broadcast_to(np.asarray(m, float), (B,))[:, None]
        J = np.broadcast_to(np.asarray(J, float), (B, 3))
        rc = np.broadcast_to(np.asarray(rc, float), (B, 3))
        g = np.array([v.gravity], float)
        if self.planar:
            rb = model.numpy_module("planar").rigid_body_planar
            return rb(X[:, 3:], X[:, 2:3], m, J[:, 1:2], rc[:, [0, 2]], g)
        rb = model.numpy_module("spatial").rigid_body_spatial
        J6 = np.concatenate([J, np.broadcast_to(np.asarray(v.inertia_entries[3:], float), (B, 3))], axis=1)
        return rb(X[:, 7:], X[:, 3:7], m, J6, rc, g)

    def _gravity_wrench(self, X: np.ndarray, m, J, rc) -> np.ndarray:
        """Return G of the derived model at states X (B, n_x) for the vehicles (m, J, rc) of the rows."""
        return self._rigid_body(X, m, J, rc)[2]

    def _vehicles(self, m: np.ndarray, J: np.ndarray, rc: np.ndarray) -> np.ndarray:
        """Return the Vehicle of each knob vector's (mass, principal inertias, CoM), an object array (V,)."""
        v = self.sc.vehicle
        J0 = np.asarray(v.inertia, float)
        out = np.empty(len(m), dtype=object)
        for i in range(len(m)):
            Ji = J0.copy()
            Ji[np.diag_indices(3)] = J[i]
            out[i] = replace(v, mass=float(m[i]), inertia=tuple(map(tuple, Ji)),
                             com_offset=tuple(float(c) for c in rc[i]))
        return out

    def _vehicle_args(self, K: np.ndarray):
        kn, v = self.knobs, self.sc.vehicle
        J0 = v.inertia_entries
        # floored at a thousandth of the nominal: a Gauss-Newton step may overshoot below zero
        m = np.maximum(v.mass + K[:, kn.index("mass_delta")], 1e-3 * v.mass)
        Jd = np.stack([J0[i] * np.maximum(1 + K[:, kn.index(f"inertia_{a}")], 1e-3)
                       for i, a in enumerate(("xx", "yy", "zz"))], 1)
        rc = np.stack([K[:, kn.index(f"com_{a}")] for a in "xyz"], 1)
        return m, Jd, rc

    def _tilt_rotation(self, K: np.ndarray) -> np.ndarray:
        """(V, 3, 3) rotation R_t of the true surface normal from the believed one, in W."""
        kn = self.knobs
        rx, ry = K[:, kn.index("tilt_x")], K[:, kn.index("tilt_y")]
        Rx = np.zeros((len(K), 3, 3))
        Rx[:, 0, 0] = 1
        Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = np.cos(rx), -np.sin(rx), np.sin(rx), np.cos(rx)
        Ry = np.zeros((len(K), 3, 3))
        Ry[:, 1, 1] = 1
        Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 2, 0], Ry[:, 2, 2] = np.cos(ry), np.sin(ry), -np.sin(ry), np.cos(ry)
        return Ry @ Rx

    # --- prediction ----------------------------------------------------------------------------
    def predict(self, K) -> Prediction:
        """Predict every window for every knob vector ``K`` (V, n_knobs); residuals per channel."""
        K = np.atleast_2d(np.asarray(K, dtype=float))
        run = self._run_inputs(K)
        Xs, fn_hist, ft = self._step_windows(run)
        self.evaluations += len(K)
        if run.shift is not None:
            Xs = self._translate_states(Xs, -run.shift[:, None, :])
        if run.R_tilt is not None:
            B, H = Xs.shape[:2]
            Xs = self._rotate_states(Xs.reshape(B * H, -1), np.repeat(run.R_tilt, H, axis=0),
                                     run.surface_point).reshape(B, H, -1)
        return self._readings(K, Xs, fn_hist, ft)

    def _run_inputs(self, K: np.ndarray) -> _Run:
        """Set up the batched run of every (knob vector, window) pair: wrench, plant, start states."""
        kn = self.knobs
        V, W, H, ns = len(K), len(self.starts), self.horizon, self.n_sub
        B = V * W
        applied = self._applied(K).reshape(B, H * ns, 6)
        if self.planar:
            applied = np.stack([applied[..., 0], applied[..., 2], -applied[..., 4]], axis=-1)

        def per_instance(a: Any) -> np.ndarray:  # (V, ...) -> (B, ...): each vector's value for its windows
            return np.repeat(np.asarray(a, float), W, axis=0)

        mu = np.maximum(K[:, kn.index("mu")], 0.0)
        mu_l = mu * np.maximum(K[:, kn.index("mu_ratio")], 0.0)
        geometry = {}
        r_delta = K[:, kn.index("wheel_delta")]
        if np.any(r_delta != 0):
            # Wheel-distance error: each instance's geometry is the scenario's with r_d + delta
            # (the batched plant's per-instance wheel geometry; the contact points follow it).
            r_d = float(self.sc.geometry.wheel_distance)
            geometry["wheel_distance"] = per_instance(np.maximum(r_d + r_delta, 0.05 * r_d))
        contact = dict(stiffness=per_instance(np.maximum(K[:, kn.index("stiffness")], 1.0)),
                       damping=per_instance(np.maximum(K[:, kn.index("damping")], 0.0)),
                       mu_roll=per_instance(mu), mu_lateral=per_instance(mu_l), **geometry)
        vm, vJ, vr = self._vehicle_args(K)
        batch = self._batch(B, contact, np.repeat(self._vehicles(vm, vJ, vr), W).tolist())
        X = np.tile(self.X0, (V, 1))
        # Surface tilt: work in the world rotated by R_t^T about the surface point (the true
        # surface becomes the baked one); gravity is corrected through the derived G below.
        Rt = self._tilt_rotation(K)
        tilted = bool(np.any(np.abs(K[:, [kn.index("tilt_x"), kn.index("tilt_y")]]) > 0))
        s_pt = np.asarray(self.sc.surface.point, float)
        if tilted:
            if self.planar and np.any(K[:, kn.index("tilt_x")] != 0):
                raise DiscrepancyError("surface_tilt.about_x: the planar model tilts about y only")
            X = self._rotate_states(X, np.repeat(Rt.transpose(0, 2, 1), W, axis=0), s_pt)
        # Surface offset (an estimated surface's position along its normal): the world shifted by
        # -offset n so that the true surface becomes the baked one (after the tilt's rotation).
        offset = K[:, kn.index("surface_offset")]
        shift = None
        if np.any(offset != 0):
            shift = per_instance(-offset[:, None] * np.asarray(self.sc.surface.unit_normal, float)[None, :])
            X = self._translate_states(X, shift)
        # Where the wrench is held over a log sample for every instance and nothing depends on
        # the state within it (no tilt wrench) and no reading needs the plant steps inside the
        # sample (no pressure delay), the sample's plant steps are one C call.
        held_rows = None
        if self.hold_runs and not tilted and not np.any(K[:, kn.index("pdelay")] > 0):
            blocks = applied.reshape(B, H, ns, -1)
            held_rows = np.all(blocks == blocks[:, :, :1], axis=(0, 2, 3))  # (H,)
        return _Run(applied=applied, batch=batch, X0=X,
                    R_tilt=np.repeat(Rt, W, axis=0) if tilted else None, surface_point=s_pt, shift=shift,
                    vehicle=(per_instance(vm), per_instance(vJ), per_instance(vr)),
                    held_rows=held_rows, n_vectors=V)

    def _step_windows(self, run: _Run) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step the batched plant over the windows.

        Returns the states at the log rows (B, H, n_x), the normal forces at every plant step
        (B, H n_sub, n) and the FT wrench at the log rows (B, H, 6).
        """
        from ..sim.plant import SimulationError

        H, ns = self.horizon, self.n_sub
        B = run.applied.shape[0]
        X = run.X0
        fn_hist = np.zeros((B, H * ns, self.n))
        Xs = np.zeros((B, H, X.shape[1]))
        ft = np.zeros((B, H, 6))
        ft_point = np.asarray(self.sc.geometry.ft_point, float)
        s = 0
        while s < H * ns:
            n_run = ns if run.held_rows is not None and s % ns == 0 and run.held_rows[s // ns] else 1
            Wt = self._step_wrench(run, X, s)
            try:
                X, info = run.batch.run(X, Wt, n_run, s)
            except SimulationError as exc:
                raise DiscrepancyError(f"window predictor: the plant failed at window-step {s} "
                                       f"(batch of {run.n_vectors} parameter vectors x {len(self.starts)} windows "
                                       f"starting at samples {self.starts.tolist()}): {exc}") from exc
            s += n_run
            fn_hist[:, s - 1] = info.normal_forces  # (steps inside a run: not read)
            if s % ns == 0:
                j = s // ns - 1
                Xs[:, j] = X
                f = info.contact_forces
                r = info.contact_points - ft_point
                ft[:, j, :3] = f.sum(axis=1)
                ft[:, j, 3:] = np.cross(r, f).sum(axis=1)
        return Xs, fn_hist, ft

    def _step_wrench(self, run: _Run, X: np.ndarray, s: int) -> np.ndarray:
        """Return the wrench on the baked plant at plant step ``s`` (the tilt's gravity difference added)."""
        Wt = run.applied[:, s]
        if run.R_tilt is None:
            return Wt
        Xt = self._rotate_states(X, run.R_tilt, run.surface_point)  # the true world's state
        return Wt + self._gravity_wrench(X, *run.vehicle) - self._gravity_wrench(Xt, *run.vehicle)

    def _readings(self, K: np.ndarray, Xs: np.ndarray, fn_hist: np.ndarray, ft: np.ndarray) -> Prediction:
        """Return the predicted channels of the scored log rows and their residuals."""
        from scipy.spatial.transform import Rotation

        V, W, H = len(K), len(self.starts), self.horizon
        p, R, v, w = _spatial(Xs, self.planar)
        samples = self.starts[:, None] + np.arange(1, H + 1)[None, :]  # (W, H) log rows predicted
        sc = slice(self.skip, H)
        rows = samples[:, sc]
        res, pred = {}, {}

        def put(name: str, value: np.ndarray) -> None:  # value (B, H)
            if name not in self.measured:
                return
            value = value.reshape(V, W, H)[:, :, sc]
            pred[name] = value
            res[name] = value - self.measured[name][rows][None]

        for i, a in enumerate("xyz"):
            put(f"pos_{a}", p[..., i])
            put(f"vel_{a}", v[..., i])
            put(f"omega_{a}", w[..., i])
        Rm = self.R_meas[rows]  # (W, h, 3, 3)
        Rp = R.reshape(V, W, H, 3, 3)[:, :, sc]
        dR = np.einsum("wkji,vwkjl->vwkil", Rm, Rp)
        rv = Rotation.from_matrix(dR.reshape(-1, 3, 3)).as_rotvec().reshape(dR.shape[:-2] + (3,))
        for i, a in enumerate("xyz"):
            if f"att_{a}" in self.measured:
                pred[f"att_{a}"] = res[f"att_{a}"] = rv[..., i]
        if "fn_1" in self.measured:
            for i, value in enumerate(self._pressure_readings(K, fn_hist, sc)):
                name = f"fn_{i + 1}"
                pred[name] = value
                res[name] = value - self.measured[name][rows][None]
        if "ft_fx" in self.measured:
            for i, c in enumerate(("ft_fx", "ft_fy", "ft_fz", "ft_tx", "ft_ty", "ft_tz")):
                if c in self.measured:
                    put(c, ft[..., i])
        return Prediction({k: res[k] for k in self.channels}, rows, pred)

    def _pressure_readings(self, K: np.ndarray, fn_hist: np.ndarray, scored: slice) -> list[np.ndarray]:
        """Return each wheel's pressure reading (V, W, h) at the scored rows.

        Reading = gain f_n(t - delay) + bias, >= 0; the reading logged at a row is the one of
        the last plant step before it.
        """
        kn = self.knobs
        V, W, H, ns = len(K), len(self.starts), self.horizon, self.n_sub
        d = np.maximum(K[:, kn.index("pdelay")], 0.0) / self.sc.dt  # (V,)
        base = (np.arange(1, H + 1) * ns - 1)[scored]  # plant step of each scored row
        out = []
        for i in range(self.n):
            g = K[:, kn.index(f"pgain_{i + 1}")]
            b = K[:, kn.index(f"pbias_{i + 1}")]
            hist = fn_hist[..., i].reshape(V, W, H * ns)
            q = base[None, :] - d[:, None]  # (V, h) fractional steps
            q0 = np.clip(np.floor(q).astype(int), 0, H * ns - 1)
            q1 = np.clip(q0 + 1, 0, H * ns - 1)
            fr = np.clip(q - q0, 0.0, 1.0)
            vv = np.arange(V)[:, None, None]
            val = (1 - fr[:, None, :]) * hist[vv, np.arange(W)[None, :, None], q0[:, None, :]] + \
                fr[:, None, :] * hist[vv, np.arange(W)[None, :, None], q1[:, None, :]]
            out.append(np.maximum(g[:, None, None] * val + b[:, None, None], 0.0))
        return out

    def _batch(self, B: int, contact: dict, vehicles: list):
        """Return the batched plant with these per-instance contact and geometry arrays and vehicles.

        It is built once and reused (its remembered bases reset, which makes it a fresh batch) while the arrays repeat,
        as they do across the Gauss-Newton batches of an effect fitted alone (building the B
        instances' contact parameters costs about as much as stepping them); the vehicles are
        set on it each time (one environment vector per knob vector).
        """
        from ..sim.compiled_plant import BatchedPlant

        key = (B,) + tuple((k, np.asarray(v, float).tobytes()) for k, v in sorted(contact.items()))
        batch = self._batches.pop(key, None)
        if batch is None:
            batch = BatchedPlant.from_arrays(self.template, size=B, threads=self.threads, **contact)
        else:
            batch.reset_warm_start()
        batch.set_vehicles(vehicles)
        self._batches[key] = batch  # most recent last
        while len(self._batches) > 4:
            self._batches.pop(next(iter(self._batches)))
        return batch

    def _translate_states(self, X: np.ndarray, shift: np.ndarray) -> np.ndarray:
        """States (..., n_x) with the world translated by ``shift`` (..., 3); attitude and twists stay."""
        X = np.array(X, dtype=float)
        if self.planar:
            X[..., 0] += shift[..., 0]
            X[..., 1] += shift[..., 2]
        else:
            X[..., :3] += shift
        return X

    def _rotate_states(self, X: np.ndarray, R: np.ndarray, point: np.ndarray) -> np.ndarray:
        """States with the world rotated by R (B, 3, 3) about ``point``; body-frame twists stay."""
        from scipy.spatial.transform import Rotation

        X = np.array(X, dtype=float)
        if self.planar:
            # Rotation about y_W by angle a (x' = cos a x + sin a z): theta (about -y) gains -a.
            a = np.arctan2(R[:, 0, 2], R[:, 0, 0])
            px, pz = X[:, 0] - point[0], X[:, 1] - point[2]
            X[:, 0] = point[0] + np.cos(a) * px + np.sin(a) * pz
            X[:, 1] = point[2] - np.sin(a) * px + np.cos(a) * pz
            X[:, 2] = X[:, 2] - a
            return X
        X[:, :3] = point + np.einsum("bij,bj->bi", R, X[:, :3] - point)
        q = X[:, 3:7]
        rq = Rotation.from_matrix(R).as_quat()  # x, y, z, w
        qb = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, 0]]))
        out = (Rotation.from_quat(rq) * qb).as_quat()
        X[:, 3:7] = np.column_stack([out[:, 3], out[:, :3]])
        return X


def closed_loop(log: Log, config: ModelConfig, t_end: float | None = None, backend: str = "compiled"):
    """Re-simulate the log in closed loop, through the simulator's blocks.

    The configured controller is driven by the logged references, from the logged initial state.

    The force-production scale and bias of ``config.extra`` act on the wrench the low level
    produces (the simulator has no block for them). ``backend``: ``compiled`` (the compiled
    closed loop, :class:`symslide.loop.Replay`) or ``python`` (the Python blocks, the
    reference). Returns the simulated log (the log format) and the error (None: completed).
    """
    if backend not in ("compiled", "python"):
        raise ValueError(f"backend: expected 'compiled' or 'python', got {backend!r}")
    from ..control import Measurements
    from ..loop.python import build_loop, make_log, record_sample
    from ..sim.plant import SimulationError
    from ..vocabulary import from_planar, to_planar

    sc = config.scenario()
    loop = build_loop(sc, plant="compiled")
    planar = config.planar
    rate = float(log.meta["sample_rate_hz"])
    every = int(round(1.0 / (rate * sc.dt)))
    t = log.t
    n_rows = len(t) if t_end is None else int(np.searchsorted(t, t_end))
    ex = config.extra
    scale = np.array([ex.get("force_scale", {}).get(a, 1.0) for a in "xyz"] + [1.0] * 3)
    bias = np.array([ex.get("force_bias", {}).get(a, 0.0) for a in "xyz"] + [0.0] * 3)
    refs = {k: np.column_stack([log[f"ref_{a}"] for a in names]) if log.has(*[f"ref_{a}" for a in names]) else None
            for k, names in (("p", "xyz"), ("v", ("vx", "vy", "vz")), ("a", ("ax", "ay", "az")))}
    if refs["p"] is None:
        raise DiscrepancyError(f"{log.where}: closed-loop replay needs the ref_x, ref_y, ref_z columns")
    ref_fz = log["ref_fz"] if "ref_fz" in log else np.zeros(len(t))
    q_ref = _reference_attitude(log)
    if backend == "compiled":
        from ..loop import CompiledLoop, Replay

        zeros = np.zeros((len(t), 3))
        table = np.column_stack([refs["p"], zeros if refs["v"] is None else refs["v"],
                                 zeros if refs["a"] is None else refs["a"], ref_fz])[:n_rows]
        replay = Replay(table, q_ref, log_state(log, np.array([0]), planar)[0], t0=float(t[0]),
                        wrench_scale=scale, wrench_bias=bias)
        res = CompiledLoop([sc], duration=n_rows * every * sc.dt, replays=[replay]).run()[0]
        return res.log, res.error
    loop.controller.reset()
    loop.lowlevel.reset()
    loop.pressure.reset()
    x = log_state(log, np.array([0]), planar)[0]
    loop.observer.reset(x)
    rows: dict = {}
    cmd6, est6, reading, info = np.zeros(6), np.zeros(6), np.zeros(sc.geometry.n_wheels), None
    error = None

    @dataclass
    class _Ref:  # what loop.python.record_sample reads of a reference sample
        position: np.ndarray
        velocity: np.ndarray
        acceleration: np.ndarray
        push_force: float

    for k in range(n_rows * every):
        tk = k * sc.dt
        if k % every == 0:
            j = k // every
            p, q, v, w = loop.spatial_state(x)
            ref = _Ref(position=refs["p"][j], velocity=refs["v"][j] if refs["v"] is not None else np.zeros(3),
                       acceleration=refs["a"][j] if refs["a"] is not None else np.zeros(3),
                       push_force=float(ref_fz[j]))
            meas = Measurements(t=tk, position=p, quaternion=q, velocity=v, omega=w, est_wrench=est6,
                                pressure=reading, ref_position=ref.position, ref_velocity=ref.velocity,
                                ref_acceleration=ref.acceleration, ref_quaternion=q_ref,
                                ref_force=ref.push_force)
            out = loop.controller(meas)
            cmd6 = np.asarray(out.wrench, dtype=float)
            record_sample(rows, loop, t[0] + tk, x, cmd6, est6, reading, ref, out, info, sc.geometry.n_wheels)
        applied6 = loop.lowlevel.step(cmd6, tk) * scale + bias
        cmd_plant = to_planar(cmd6) if planar else cmd6
        try:
            x_next, info = loop.plant.step(x, to_planar(applied6) if planar else applied6, k)
        except SimulationError as exc:
            error = str(exc)
            break
        est = loop.observer.step(x, cmd_plant)
        est6 = from_planar(est) if planar else np.asarray(est, dtype=float)
        reading = loop.pressure.measure(info)
        x = x_next
        if not np.all(np.isfinite(x)):
            error = f"step {k}: the state became non-finite"
            break
    sim = make_log(rows, sc, loop.controller.name, loop.controller.rate_hz)
    return sim, error


def _reference_attitude(log: Log) -> np.ndarray:
    """Return the attitude reference: facing the surface.

    The surface normal comes from the metadata, or the mean attitude of the log's in-contact
    samples is taken when the log has no surface.
    """
    from ..vocabulary import quaternion_from_rotation

    q = log.quaternion()
    if "surface" in log.meta:
        n = np.asarray(log.meta["surface"]["normal"], float)
        z_b = -n / np.linalg.norm(n)
        ref = np.array([1.0, 0, 0]) if abs(z_b[0]) < 0.9 else np.array([0, 1.0, 0])
        x_b = ref - z_b * (ref @ z_b)
        x_b /= np.linalg.norm(x_b)
        return quaternion_from_rotation(np.column_stack([x_b, np.cross(z_b, x_b), z_b]))
    m = q.mean(axis=0)
    return m / np.linalg.norm(m)
