"""The paper's controllers as blocks: normal-force control and the impedance baseline.

Each calls the derived casadi Function of ``derivations/control.py``; this module only maps
measurements to its inputs and its outputs back (the shell: state, sanitizing, conventions).
"""

from __future__ import annotations

import numpy as np

from .. import model
from ..errors import InputError
from ..geometry import EndEffector
from ..vocabulary import Vehicle, planar_angle, planar_quaternion
from .base import Controller, ControlOutput, Measurements
from .gains import Gains

# planar_angle and planar_quaternion (the planar conventions) live in symslide.vocabulary;
# re-exported here.
__all__ = ["NormalForceController", "ImpedanceController", "CONTROLLERS", "make_controller",
           "planar_angle", "planar_quaternion"]


class _Derived(Controller):
    """A controller evaluated through its derived casadi Function (the subclass names it)."""

    def __init__(self, geometry: EndEffector, vehicle: Vehicle = Vehicle(), gains: Gains = Gains(),
                 rate_hz: float = 100.0):
        if not rate_hz > 0:
            raise ValueError(f"controller.rate_hz: must be > 0, got {rate_hz!r}")
        self.geometry, self.vehicle, self.gains, self.rate_hz = geometry, vehicle, gains, rate_hz
        self.planar = geometry.is_planar
        name = self._function_name()
        if name not in model.available_functions():
            served = sorted(int(f.rsplit("_", 1)[1]) for f in model.available_functions()
                            if f.startswith("normal_force_controller_") and f.rsplit("_", 1)[1].isdigit())
            raise InputError(f"controller {self.name}: derived for the planar model and for "
                             f"{', '.join(map(str, served))} wheels; this geometry has {geometry.n_wheels} wheels "
                             "(the impedance controller serves any count)")
        self.fn = model.function(name)
        self.reset()

    def reset(self) -> None:
        """Zero the integrals (force, and e_n per plane) and the previous contact flags."""
        super().reset()
        n = self.geometry.n_wheels
        self.integral_n = np.zeros(1 if self.planar else n)  # one per plane
        self.contact_prev = np.zeros(n)

    def _function_name(self) -> str:
        """Return the name of the derived Function this controller evaluates."""
        raise NotImplementedError

    def _common(self, m: Measurements) -> dict:
        g, v = self.gains, self.vehicle
        return dict(est_fz=m.est_wrench[2], ref_fz=m.ref_force, integral=self.integral,
                    delta_F=g.delta_F, dt=1.0 / self.rate_hz, m=v.mass, g=v.gravity)

    def _planar_args(self, m: Measurements) -> dict:
        g = self.gains
        args = self._common(m)
        args.update(
            pose=[m.position[0], m.position[2], planar_angle(m.quaternion)],
            velocity=[m.velocity[0], m.velocity[2], -m.omega[1]],
            ref_pose=[m.ref_position[0], m.ref_position[2], planar_angle(m.ref_quaternion)],
            ref_v=[m.ref_velocity[0], m.ref_velocity[2]], ref_a=[m.ref_acceleration[0], m.ref_acceleration[2]],
            gains=[g.k_p[0], g.k_p[2], g.k_d[0], g.k_d[2], g.k_R[1], g.k_w[1], g.k_f, g.k_I],
            tau_max=g.torque_limit()[1], J=np.asarray(self.vehicle.inertia, float)[1, 1])
        return args

    def _spatial_args(self, m: Measurements) -> dict:
        g = self.gains
        args = self._common(m)
        args.update(p=m.position, quat=m.quaternion, v=m.velocity, omega=m.omega, ref_p=m.ref_position,
                    ref_v=m.ref_velocity, ref_a=m.ref_acceleration, ref_quat=m.ref_quaternion,
                    k_p=g.k_p, k_d=g.k_d, k_R=g.k_R, k_w=g.k_w, k_force=[g.k_f, g.k_I],
                    tau_max=g.torque_limit(), J=self.vehicle.inertia_entries)
        return args

    def _finish(self, out: dict, fault: bool) -> ControlOutput:
        self.integral = float(out["integral_next"])
        if "integral_n_next" in out:
            self.integral_n = np.asarray(out["integral_n_next"], dtype=float).ravel()
            self.contact_prev = np.asarray(out["contact_next"], dtype=float).ravel()
        w = np.asarray(out["wrench"], dtype=float).ravel()
        if self.planar:
            w = np.array([w[0], 0.0, w[1], 0.0, -w[2], 0.0])
            beta = int(round(float(out["beta"])))
            mode = {-2: 0, 0: 2}.get(beta, 1)
            info: dict[str, object] = {"beta": beta}
        else:
            mode = int(round(float(out["mode"])))
            info = {}
        if "e_n" in out:
            info["e_n"] = np.asarray(out["e_n"], dtype=float).ravel()
        mask = int(round(float(out["mask"]))) if "mask" in out else self._planar_mask(info)
        return ControlOutput(wrench=w, mode=mode, contact_mask=mask, fault=fault, info=info)

    def _planar_mask(self, info) -> int:
        return {-2: 0, -1: 1, 1: 2, 0: 3}.get(info.get("beta", -2), 0)


class NormalForceController(_Derived):
    """The paper's normal-force control: pressure-based torque, hybrid motion/force law, modes."""

    name = "normal-force"

    def _function_name(self) -> str:
        if self.planar:
            return "normal_force_controller_planar"
        return f"normal_force_controller_{self.geometry.n_wheels}"

    def _law(self, m: Measurements, fault: bool) -> ControlOutput:
        g = self.gains
        planes = 1 if self.planar else self.geometry.n_wheels
        args = self._planar_args(m) if self.planar else self._spatial_args(m)
        k_n = g.per_plane(planes)
        # The recovery gain enters as its difference from k_n: zero, an omitted input, is the paper's law.
        args.update(fn=m.pressure, k_n=k_n, points=self.geometry.contact_points.ravel(),
                    integral_n=self.integral_n, contact_prev=self.contact_prev,
                    dk_n_rec=g.recovery_per_plane(planes) - k_n, k_rate=g.k_rate, k_In=g.k_In, mu_hat=g.mu_hat,
                    slide_eps=g.slide_speed_eps, hysteresis=g.hysteresis)
        return self._finish(self.fn(**args), fault)


class ImpedanceController(_Derived):
    """Baseline: pose impedance with an axial force PI loop while a push is commanded (no pressure sensors)."""

    name = "impedance"

    def _function_name(self) -> str:
        return "impedance_controller_planar" if self.planar else "impedance_controller_spatial"

    def _law(self, m: Measurements, fault: bool) -> ControlOutput:
        args = self._planar_args(m) if self.planar else self._spatial_args(m)
        out = self.fn(**args)
        result = self._finish(out, fault)
        if self.planar:
            result.contact_mask = 0
        return result


CONTROLLERS = {"normal-force": NormalForceController, "impedance": ImpedanceController}


def make_controller(name: str, geometry: EndEffector, vehicle: Vehicle = Vehicle(), gains: Gains = Gains(),
                    rate_hz: float = 100.0) -> Controller:
    """Return the controller block ``name`` (a key of :data:`CONTROLLERS`).

    The generated C controller (``generated-c``) is not built here: it lives in
    :mod:`symslide.codegen`, a layer this one does not import; the closed loop resolves it
    (:func:`symslide.loop.make_controller`).
    """
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        if name == "generated-c":
            raise ValueError("controller.name: 'generated-c' (the generated C controller) is built by "
                             "symslide.loop.make_controller, above symslide.codegen; symslide.control "
                             f"builds {sorted(CONTROLLERS)}") from None
        raise ValueError(f"controller.name: unknown controller {name!r}; known: {sorted(CONTROLLERS)} "
                         "(and 'generated-c', through symslide.loop.make_controller)") from None
    return cls(geometry, vehicle, gains, rate_hz)
