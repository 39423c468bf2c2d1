"""A MuJoCo peer of :class:`symslide.sim.plant.SpatialPlant`, for cross-checking controllers.

:class:`MujocoPlant` takes the same constructor arguments, the same state
``x = (p_W (3), quat B->W (w, x, y, z), v (3, in B), omega (3, in B))`` and the same
``step(x, wrench, k) -> (x_next, StepInfo)`` as ``SpatialPlant``, so any controller can be run in
either plant and the two compared. ``mujoco`` is an optional dependency (``pip install
symslide[peer]``); importing this module without it raises ImportError with that hint.

The model (built as MJCF in code, :func:`build_mjcf`)
-------------------------------------------------------
* One free body ``vehicle`` whose *body frame is O_B* (the nominal CoM) and whose inertial frame
  sits at the true CoM ``vehicle.com_offset`` with ``fullinertia`` = the vehicle inertia about
  the CoM in B axes. The free joint is not aligned to the inertial frame (``align="false"``), so
  ``qpos`` is the pose of O_B.
* N sphere geoms of the wheel radius at the wheel centres; a plane geom for the surface with its
  z axis along the surface's outward normal. Contacts come only from explicit ``<pair>``
  elements, one per wheel (every geom has contype = conaffinity = 0), so each contact is mapped
  to its wheel by geom id.
* Gravity (0, 0, -g), ``timestep = dt``, the semi-implicit ``Euler`` integrator, elliptic
  friction cones, the Newton solver.

State conversion (MuJoCo free joint, checked against ``mj_objectVelocity``): ``qpos`` = (position
of the body-frame origin in W, quaternion B -> W (w, x, y, z)); ``qvel`` = (linear velocity of the
body-frame origin *in W*, angular velocity *in the body frame*). Hence ``qpos = x[:7]``,
``qvel = (R v_B, omega_B)`` and back ``v_B = R(q)^T qvel[:3]``.

The actuation wrench (f, tau) about O_B in B goes to ``xfrc_applied``, which acts at the body's
CoM (``xipos``) in world axes: ``f_W = R f`` and ``tau_W = R (tau + (p_OB - p_com) x f)
= R (tau - r_c x f)``.

Contact: how MuJoCo's soft constraint is matched to ContactParams
------------------------------------------------------------------
For an active, unclamped contact row MuJoCo solves ``(A + R) f = a_ref - a_u``, equivalently
``R f = a_ref - a_c`` exactly (``a_c = A f + a_u`` is the constrained acceleration), with

* ``R = (1 - d) / d * Ahat`` (``d`` the impedance from ``solimp``, ``Ahat`` MuJoCo's approximate
  diagonal of ``J M^-1 J^T``, here ``body_invweight0`` = 1/m for the normal and tangent rows of
  the free body; read back as ``efc_diagA``),
* ``a_ref = -B v - K d r`` with the direct ``solref = (-s, -c)``: ``K = s / d_w^2``,
  ``B = c / d_w`` (``d_w = solimp[1]``); the impedance thus scales the spring part of the
  reference acceleration (and, through ``R``, how much of it is realised).

With a constant impedance ``solimp = (d, d, ...)`` this gives, per row,
``f = -[s r + c v + d a_c] / ((1 - d) Ahat)``: a spring ``s / ((1-d) Ahat)``, a damper
``c / ((1-d) Ahat)`` and an added mass ``d / ((1-d) Ahat)`` on the contact (r, v: distance and
normal velocity at the start of the step). MuJoCo's direct "stiffness" is thus mass-normalised,
and a large impedance such as 0.99 would multiply the static stiffness by 1/(1-d) = 100 and add 99
constraint-space masses to the contact (its modes ten times slower) unless compensated. With the
Euler step ``a_c = (v+ - v) / h`` the row reads ``f (1-d) Ahat = -s r - (c - d/h) v - (d/h) v+``,
so the "compliant" mapping (per wheel, k and c_n from ContactParams)

    s = k (1 - d) Ahat,   c = (k h + c_n) (1 - d) Ahat,   d / (1 - d) = lambda h Ahat (k h + c_n)

gives exactly ``f = -k r - (k h + c_n) [(1 - lambda) v + lambda v+]``. With ``implicitness``
lambda = 1 that is SpatialPlant's compliant law ``f = -k gap' - c_n gap_rate'`` (``gap' = gap + h
v+``, see ``symslide.sim.contact``); step by step the two plants then agree to ~1e-11 N while the
wheels stick. But MuJoCo's soft elliptic cone couples a *sliding* contact's normal force to its
friction "demand" (the friction rows' reference ``-v_t / h``): the normal force gains about
``mu lambda (k h + c_n) |v_slip|`` that the spring no longer carries (measured 0.57 N at 0.23 m/s
slip for k = 1e4 N/m; in the paper's 3-wheel scenario, sliding at up to 1.3 m/s, it unloads the
wheel springs entirely and the vehicle tips over in MuJoCo but not in SpatialPlant). The default
lambda = DEFAULT_IMPLICITNESS = 0.03 shrinks that bias 30-fold (0.02 N) at the price of an
explicit damper (97 % on the start-of-step velocity), an O(h (k h + c_n) a) discretisation
difference from SpatialPlant (2.7 % of the peak in a push transient). The impedance is at least
2 mjMINIMP. :meth:`MujocoPlant.contact_parameters` reports the coefficients and
``tests/test_mujoco_peer.py`` checks them against ``efc_force``, ``efc_R``, ``efc_KBIP`` and
``efc_diagA``, and against SpatialPlant.

"rigid" mode: MuJoCo contacts are always soft, so rigid mode uses MuJoCo's stiffest admissible
setting, stated here: ``solref = (2 dt, 1)`` (time constant two steps, the refsafe minimum;
critical damping), constant impedance ``solimp = (0.99, 0.99, 0.001, 0.5, 2)``, friction rows
with the same solref and impratio 1. The static penetration is ``(1 - d) a_u (2 dt)^2``, below
1e-7 m for the loads here. (A "deadbeat" direct reference ``a_ref = -v/h - r/h^2`` mirroring the
LCP's stabilisation was tried and rejected: MuJoCo detects a contact only once the wheel has
penetrated, so the projection turns the arrival velocity into an equal exit velocity and the
vehicle chatters; the LCP instead stops separated wheels at gap = 0.)

Friction: condim 3, elliptic cone, isotropic ``mu`` = max(mu_roll, mu_lateral) per wheel by
default (``friction="mean"`` for the mean). MuJoCo builds the tangent axes of a sphere-plane
contact from the normal alone (they do not follow the wheels, whatever the plane's orientation),
so ContactParams' anisotropy is not reproduced. Friction rows have zero residual and a
damping-only reference. In compliant mode ``solreffriction = (-1, -d/h)`` (``B = 1/h``; the -1
is ignored) and ``impratio`` (MuJoCo divides ``efc_diagA``, hence R, of friction rows by it) is
set so that friction rows are as hard as a d = 0.99 row: ``f_t = -(dt Ahat (1-d_r)/d_r)^-1 v_t+``
= -4e5 N s/m x slip velocity inside the cone, i.e. sticking contacts creep at ~2.5e-6 m/s per N
of tangential load, and sliding contacts transmit ``mu f_n``. Inside the cone the soft rows pick
a unique (regularised) distribution of the statically indeterminate sticking friction; the LCP
may pick another one, with internal forces in the tip plane, which change neither the motion
nor the normal forces (they carry no moment about axes in that plane).

Other differences from SpatialPlant, by construction: MuJoCo has no ``activation_margin``: a wheel
approaching the surface is not stopped at gap = 0 by an inelastic impact before the spring
engages (forces arise only at negative distance; a large pair ``gap`` keeps separated wheels in
``mjData.contact`` as inactive contacts, for the gaps); the friction cone is elliptic, not the
inscribed polygon; ``lcp_iterations`` and ``residual`` are the Newton solver's iterations and
final gradient norm (0 when the warm start is already optimal).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

try:
    import mujoco
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("symslide.sim.mujoco_peer needs MuJoCo: pip install 'symslide[peer]' "
                      "(or pip install mujoco)") from exc

from ..geometry import EndEffector
from .contact import ContactParams, Surface
from .plant import SimulationError, SpatialPlant, StepInfo, Vehicle

__all__ = ["MujocoPlant", "MujocoStepInfo", "build_mjcf", "RIGID_IMPEDANCE", "DEFAULT_IMPLICITNESS",
           "CORPUS_BOARD", "corpus_scenario"]

RIGID_IMPEDANCE = 0.99
DEFAULT_IMPLICITNESS = 0.03  # fraction of the contact damping on the end-of-step velocity
_MINIMP, _MAXIMP = 1e-4, 0.9999  # MuJoCo's mjMINIMP, mjMAXIMP
_MIN_COMPLIANT_IMPEDANCE = 2 * _MINIMP
_SLIDING_RATIO = 1 - 1e-3  # |f_t| >= this * mu f_n counts as sliding
_DETECTION_BUFFER = 1e6  # m: pair gap, so that separated wheels stay in mjData.contact (inactive)


#: The board of :func:`corpus_scenario` (left out of its logs' metadata: nuisance).
CORPUS_BOARD = {"mode": "compliant", "stiffness": 1500.0, "damping": 30.0, "mu_roll": 0.06, "mu_lateral": 0.06}


def corpus_scenario(seed: int = 1, **sections: dict) -> dict:
    """Return the raw scenario of the discrepancy workflow's MuJoCo corpus, ``sections`` changed.

    Three wheels push on a level ceiling (10 N) with the impedance baseline and slide along x
    (10 s, 1 kHz plant, 100 Hz controller), board :data:`CORPUS_BOARD`, 10 % pressure noise, an
    ideal low level; each corpus case hides one effect through ``sections`` (``actuator``:
    ``time_constant``; ``surface``: ``height`` and ``tilt_deg``; ...). Run it with
    ``simulate(scenario_from_dict(raw), plant="mujoco")`` (``symslide.loop.python``).
    """
    raw: dict = {
        "scenario": {"name": "mujoco-corpus", "model": "spatial", "duration": 10.0, "dt": 1e-3, "seed": int(seed)},
        "geometry": {"preset": "3-wheel"},
        "contact": dict(CORPUS_BOARD),
        "actuator": {"time_constant": 0.0, "torque_limit": 5.0},
        "sensors": {"pressure_noise": 0.1},
        "reference": {"standoff": 0.05, "press_depth": 0.15, "approach_time": 2.0, "push_start": 2.0,
                      "push_force": 10.0, "slide_start": 4.0, "slide_axes": ["x"], "a_max": 0.5, "period": 4.0,
                      "cycles": 1},
        "controller": {"name": "impedance", "rate_hz": 100.0},
    }
    for key, values in sections.items():
        raw.setdefault(key, {}).update(values)
    return raw


@dataclass
class MujocoStepInfo(StepInfo):
    """StepInfo of the MuJoCo peer, plus MuJoCo's own view of the contacts.

    ``gaps`` are MuJoCo's signed sphere-plane distances; ``contact_points`` the rim points
    nearest the plane (as in SpatialPlant), ``mujoco_contact_pos`` (N, 3, in B) MuJoCo's contact
    positions (midway through the penetration, or the gap).
    """

    mujoco_contact_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(values))


def build_mjcf(geometry: EndEffector, vehicle: Vehicle, surface: Surface, dt: float,
               friction: np.ndarray | None = None, impratio: float = 1.0) -> str:
    """Return the MJCF text of the scenario.

    Contact solver parameters are placeholders here;
    :class:`MujocoPlant` writes the matched ones into the compiled model.
    """
    n = geometry.n_wheels
    mu = np.ones(n) if friction is None else np.asarray(friction, dtype=float)
    centres = geometry.wheel_centres
    wheels = "\n".join(
        f'      <geom name="wheel{i}" type="sphere" size="{_fmt(geometry.wheel_radius)}" '
        f'pos="{_fmt(centres[i])}" contype="0" conaffinity="0" mass="0"/>' for i in range(n))
    pairs = "\n".join(
        f'    <pair name="contact{i}" geom1="wheel{i}" geom2="surface" condim="3" '
        f'friction="{_fmt([mu[i], mu[i]])} 0 0 0" gap="{_fmt(_DETECTION_BUFFER)}"/>' for i in range(n))
    J = vehicle.inertia_entries
    return f"""<mujoco model="symslide_peer">
  <compiler angle="radian" alignfree="false"/>
  <option timestep="{_fmt(dt)}" gravity="0 0 {_fmt(-vehicle.gravity)}" integrator="Euler"
          cone="elliptic" solver="Newton" impratio="{_fmt(impratio)}" iterations="100" tolerance="1e-12"/>
  <worldbody>
    <geom name="surface" type="plane" size="0 0 1" pos="{_fmt(surface.point)}"
          zaxis="{_fmt(surface.unit_normal)}" contype="0" conaffinity="0"/>
    <body name="vehicle">
      <freejoint name="free" align="false"/>
      <inertial pos="{_fmt(vehicle.com_offset)}" mass="{_fmt(vehicle.mass)}" fullinertia="{_fmt(J)}"/>
{wheels}
    </body>
  </worldbody>
  <contact>
{pairs}
  </contact>
</mujoco>
"""


class _MujocoPeer:
    """What the spatial and the planar MuJoCo peers share.

    Model lookups, contact matching,
    the checked step and the StepInfo extraction.

    A subclass sets the attributes below, builds ``model`` and ``data`` and defines ``_load``
    (MuJoCo's state and applied forces for a symslide state and wrench, returning R B -> W).
    """

    n_dof: int  # 6 spatial, 3 planar
    geometry: EndEffector
    contact: ContactParams
    dt: float
    implicitness: float
    mu: np.ndarray
    model: mujoco.MjModel
    data: mujoco.MjData
    _centres: np.ndarray  # wheel centres in B
    _rolling: np.ndarray  # per wheel the rolling direction (tangent seed) in B
    _n: np.ndarray  # outward surface normal in W

    def _load(self, x, wrench) -> np.ndarray:
        """Load the state ``x`` and the actuation ``wrench`` into MuJoCo's data; return R B -> W."""
        raise NotImplementedError

    def _index_model(self) -> None:
        """Look up the vehicle body and the wheel geoms in the model."""
        m = self.model
        self._body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "vehicle")
        self._wheel_lookup = np.full(m.ngeom, -1, dtype=np.int64)  # geom id -> wheel index
        for i in range(self.geometry.n_wheels):
            self._wheel_lookup[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"wheel{i}")] = i
        self._f6 = np.zeros(6)

    # --- contact matching -------------------------------------------------------------
    def _set_contact_parameters(self) -> None:
        m, h, n = self.model, self.dt, self.geometry.n_wheels
        # Ahat of a contact row between the free body and the (static) world: the translational
        # invweight0 of both bodies (the world's is zero); 1/m for the free body.
        self.diag_approx = float(m.body_invweight0[self._body, 0] + m.body_invweight0[0, 0])
        if self.contact.mode == "compliant":
            k = self.contact.per_wheel("stiffness", n)
            c = self.contact.per_wheel("damping", n)
            beta = self.implicitness * h * self.diag_approx * (k * h + c)
            imp = np.maximum(beta / (1 + beta), _MIN_COMPLIANT_IMPEDANCE)
            solref = np.column_stack([-k, -(k * h + c)]) * ((1 - imp) * self.diag_approx)[:, None]
            solreffriction = np.column_stack([-np.ones(n), -imp / h])  # B = 1/h
        else:
            # MuJoCo's stiffest contact that refsafe admits: time constant 2 dt, critical damping
            # (positive solref format), impedance RIGID_IMPEDANCE; friction rows the same.
            imp = np.full(n, RIGID_IMPEDANCE)
            solref = np.tile([2 * h, 1.0], (n, 1))
            solreffriction = np.zeros((n, 2))  # "use solref"
        bad = np.flatnonzero((imp < _MINIMP) | (imp > _MAXIMP))
        if bad.size:
            raise ValueError(f"contact: the matched MuJoCo impedance {imp[bad]} of wheel(s) {bad + 1} "
                             f"is outside MuJoCo's [{_MINIMP}, {_MAXIMP}]; change stiffness, damping or dt")
        # Friction rows at least as hard as a RIGID_IMPEDANCE row: R_t = R_n / impratio.
        odds = (1 - imp) / imp
        m.opt.impratio = max(1.0, float(odds.max()) / ((1 - RIGID_IMPEDANCE) / RIGID_IMPEDANCE))
        for i in range(n):
            m.pair_solref[i] = solref[i]
            m.pair_solimp[i] = (imp[i], imp[i], 0.001, 0.5, 2.0)
            m.pair_solreffriction[i] = solreffriction[i]
        self._imp = imp

    def contact_parameters(self) -> dict:
        """Return the MuJoCo contact parameters written for each wheel and what they amount to.

        In compliant mode, ``stiffness`` and ``damping_end``/``damping_start`` are the
        coefficients of the normal force per wheel, ``f = -stiffness r - damping_start v -
        damping_end v+`` (r, v the gap and its rate at the start of the step, v+ at its end),
        from ``R f = a_ref - a_c``: k, lambda (k dt + c) and (1 - lambda) (k dt + c) for
        ContactParams' k and c and the ``implicitness`` lambda.
        """
        n, A, h = self.geometry.n_wheels, self.diag_approx, self.dt
        imp = self._imp
        solref = np.array(self.model.pair_solref[:n])
        out = {
            "mode": self.contact.mode,
            "impedance": imp.copy(),
            "solref": solref,
            "solimp": np.array(self.model.pair_solimp[:n]),
            "solreffriction": np.array(self.model.pair_solreffriction[:n]),
            "impratio": float(self.model.opt.impratio),
            "friction": self.mu.copy(),
            "diag_approx": A,
        }
        if self.contact.mode == "compliant":
            out["stiffness"] = -solref[:, 0] / ((1 - imp) * A)
            out["damping_end"] = imp / (h * (1 - imp) * A)
            out["damping_start"] = (-solref[:, 1] - imp / h) / ((1 - imp) * A)
            out["implicitness"] = out["damping_end"] / (out["damping_end"] + out["damping_start"])
        return out

    def _checked(self, x, wrench, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Return the state ``x`` and the ``wrench`` of step ``k`` as float arrays, checked.

        Raises
        ------
        SimulationError
            When the state is not finite or not of the peer's shape (13 spatial, 6 planar), or
            the wrench is not finite (planar: not three entries).
        """
        x, wrench = np.asarray(x, dtype=float), np.asarray(wrench, dtype=float)
        planar = self.n_dof == 3
        shape = (6,) if planar else (13,)
        if x.shape != shape or not np.all(np.isfinite(x)):
            raise SimulationError(f"step {k}: expected a finite {'planar ' * planar}state of shape {shape}, got {x!r}")
        if (planar and wrench.shape != (3,)) or not np.all(np.isfinite(wrench)):
            raise SimulationError(f"step {k}: non-finite {'or non-planar ' * planar}actuation wrench {wrench!r}")
        return x, wrench

    def _advance(self, x: np.ndarray, wrench: np.ndarray, k: int) -> np.ndarray:
        """Take one MuJoCo step from ``x`` under ``wrench``; return R B -> W at the start state.

        Raises
        ------
        SimulationError
            When MuJoCo reports a bad acceleration or a non-finite position.
        """
        d = self.data
        R = self._load(x, wrench)
        mujoco.mj_step(self.model, d)
        bad = d.warning[mujoco.mjtWarning.mjWARN_BADQACC]
        if bad.number or not np.all(np.isfinite(d.qpos)):
            bad.number = 0
            raise SimulationError(f"step {k} (t = {k * self.dt:.6g} s): MuJoCo diverged at state {x!r} "
                                  f"with wrench {wrench!r}")
        return R

    def _info(self, x, R) -> MujocoStepInfo:
        """Return the StepInfo of MuJoCo's contacts of the step.

        StepInfo from MuJoCo's contacts of the step (every wheel has one: the pairs' detection
        buffer keeps separated wheels in ``mjData.contact`` as inactive contacts).
        """
        m, d, n = self.model, self.data, self.geometry.n_wheels
        gaps = np.full(n, np.inf)
        pos = np.full((n, 3), np.nan)
        forces_w = np.zeros((n, 3))
        active = np.zeros(n, dtype=bool)
        ncon = d.ncon
        if ncon:
            con = d.contact
            geom = con.geom[:ncon]
            # The normal points from geom[0] to geom[1]: the force on the wheel is + if it is geom[1].
            w1 = self._wheel_lookup[geom[:, 1]]
            w0 = self._wheel_lookup[geom[:, 0]]
            wheel = np.where(w1 >= 0, w1, w0)
            sign = np.where(w1 >= 0, 1.0, -1.0)
            ok = wheel >= 0
            gaps[wheel[ok]] = con.dist[:ncon][ok]
            pos[wheel[ok]] = (con.pos[:ncon][ok] - x[:3]) @ R
            frames = con.frame[:ncon]
            f6 = self._f6
            for i in np.flatnonzero(ok & (con.efc_address[:ncon] >= 0)):
                mujoco.mj_contactForce(m, d, int(i), f6)
                if f6[0] > 0:
                    forces_w[wheel[i]] = sign[i] * (frames[i].reshape(3, 3).T @ f6[:3])
                    active[wheel[i]] = True
        forces = forces_w @ R  # rows R^T f_w: in B
        nx, ny, nz = normal = self._n @ R  # outward surface normal, in B
        points = self._centres - self.geometry.wheel_radius * normal  # rim points nearest the plane
        # Tangents as SpatialPlant's: the rolling direction projected on the plane, and n x t1.
        t1 = self._rolling - np.outer(self._rolling @ normal, normal)
        t1 /= np.sqrt((t1 * t1).sum(axis=1))[:, None]
        t2 = np.empty_like(t1)
        t2[:, 0] = ny * t1[:, 2] - nz * t1[:, 1]
        t2[:, 1] = nz * t1[:, 0] - nx * t1[:, 2]
        t2[:, 2] = nx * t1[:, 1] - ny * t1[:, 0]
        fn = forces @ normal
        ft = np.empty((n, 2))
        ft[:, 0] = (forces * t1).sum(axis=1)
        ft[:, 1] = (forces * t2).sum(axis=1)
        sliding = np.hypot(ft[:, 0], ft[:, 1]) >= _SLIDING_RATIO * self.mu * fn
        mode = np.where(active, np.where(sliding, 2, 1), 0)
        niter = int(d.solver_niter[0]) if d.nefc else 0
        residual = float(d.solver[niter - 1].gradient) if niter else 0.0
        return MujocoStepInfo(fn, ft, gaps, mode, residual, niter, points, forces, pos)


class MujocoPlant(_MujocoPeer):
    """6-DoF vehicle with N wheels simulated by MuJoCo; the interface of SpatialPlant.

    State x = (p_W (3), quat B->W (w, x, y, z), v (3, B), omega (3, B)); ``step`` takes the
    actuation wrench (f, tau) about O_B in B, gravity compensation included by the caller.

    Parameters
    ----------
    geometry, vehicle, surface, contact, dt
        As for SpatialPlant.
    friction : {"max", "mean"}
        How the isotropic MuJoCo coefficient is formed from mu_roll and mu_lateral per wheel.
    implicitness : float in (0, 1]
        Compliant mode: the share of the contact damping k dt + c applied to the end-of-step
        normal velocity (1: SpatialPlant's implicit law exactly, but a sliding wheel's normal
        force is then biased by ~ mu (k dt + c) |v_slip|; see the module docstring).

    ``contact.friction_directions``, ``activation_margin`` and (rigid mode) ``stabilization``
    have no MuJoCo counterpart and are ignored. ``step`` sets MuJoCo's state from ``x`` each
    time, so it is a function of (x, wrench) up to the solver's warm start; ``model``, ``data``
    and ``xml`` are MuJoCo's objects and the MJCF text, for inspection.
    """

    n_dof = 6

    def __init__(self, geometry: EndEffector, vehicle: Vehicle = Vehicle(), surface: Surface = Surface(),
                 contact: ContactParams = ContactParams(), dt: float = 1e-3, *, friction: str = "max",
                 implicitness: float = DEFAULT_IMPLICITNESS):
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        if friction not in ("max", "mean"):
            raise ValueError(f"friction: expected 'max' or 'mean', got {friction!r}")
        if not 0 < implicitness <= 1:
            raise ValueError(f"implicitness: in (0, 1], got {implicitness!r}")
        self.implicitness = float(implicitness)
        self.geometry, self.vehicle, self.surface, self.contact, self.dt = geometry, vehicle, surface, contact, dt
        n = geometry.n_wheels
        # The reference plant: the same resting states and validation as SpatialPlant.
        self._reference = SpatialPlant(geometry, vehicle, surface, contact, dt)
        mu_r, mu_l = contact.per_wheel("mu_roll", n), contact.per_wheel("mu_lateral", n)
        self.mu = np.maximum(mu_r, mu_l) if friction == "max" else 0.5 * (mu_r + mu_l)
        self._centres = geometry.wheel_centres
        self._rolling = geometry.rolling_directions
        self._n = surface.unit_normal
        self.xml = build_mjcf(geometry, vehicle, surface, dt, self.mu)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self._index_model()
        self._r_c = np.asarray(vehicle.com_offset, dtype=float)
        self._set_contact_parameters()

    # --- state conversion -------------------------------------------------------------
    @staticmethod
    def _rot(quat) -> np.ndarray:
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=float))
        return R.reshape(3, 3)

    def rotation(self, x) -> np.ndarray:
        """Rotation B -> W of the state's attitude (MuJoCo's ``mju_quat2Mat``; unit quaternion)."""
        return self._rot(np.asarray(x, dtype=float)[3:7])

    def to_mujoco(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(qpos (7), qvel (6)) of the symslide state x."""
        x = np.asarray(x, dtype=float)
        return x[:7].copy(), np.concatenate([self._rot(x[3:7]) @ x[7:10], x[10:13]])

    def from_mujoco(self, qpos, qvel) -> np.ndarray:
        """Return the symslide state of MuJoCo's (qpos, qvel)."""
        qpos, qvel = np.asarray(qpos, dtype=float), np.asarray(qvel, dtype=float)
        return np.concatenate([qpos[:7], self._rot(qpos[3:7]).T @ qvel[:3], qvel[3:6]])

    def resting_state(self, tilt: tuple[float, float] = (0.0, 0.0), standoff: float = 0.0) -> np.ndarray:
        """Return a resting state, as SpatialPlant.resting_state (delegated to it).

        As SpatialPlant.resting_state (it is delegated to it): the tip plane facing the surface
        at ``standoff`` (m), tilted by (about x_B, about y_B) in rad, at rest.
        """
        return self._reference.resting_state(tilt=tilt, standoff=standoff)

    def _load(self, x, wrench) -> np.ndarray:
        d = self.data
        R = self._rot(x[3:7])
        d.qpos[:] = x[:7]
        d.qvel[:3] = R @ x[7:10]
        d.qvel[3:] = x[10:13]
        f, tau = wrench[:3], wrench[3:]
        d.xfrc_applied[self._body, :3] = R @ f
        c = self._r_c
        d.xfrc_applied[self._body, 3:] = R @ (tau - (c[1] * f[2] - c[2] * f[1], c[2] * f[0] - c[0] * f[2],
                                                        c[0] * f[1] - c[1] * f[0]))
        return R

    def acceleration(self, x, wrench) -> np.ndarray:
        """Return MuJoCo's twist rate of O_B in B at state x under ``wrench``.

        MuJoCo's twist rate nu' = (v', omega') of O_B in B at state x under ``wrench``
        (contacts included), from ``mj_forward``: v' = R^T a_W - omega x v.
        """
        x, wrench = np.asarray(x, dtype=float), np.asarray(wrench, dtype=float)
        R = self._load(x, wrench)
        mujoco.mj_forward(self.model, self.data)
        qacc = self.data.qacc
        return np.concatenate([R.T @ qacc[:3] - np.cross(x[10:13], x[7:10]), qacc[3:6]])

    # --- stepping ---------------------------------------------------------------------
    def step(self, x: np.ndarray, wrench: np.ndarray, k: int = 0) -> tuple[np.ndarray, MujocoStepInfo]:
        """Advance the state ``x`` by one time step under the actuation ``wrench`` (in B).

        ``k`` is the step index, quoted in error messages. The contact forces reported are those
        MuJoCo applied during the step (computed at the start state, as SpatialPlant's).
        """
        x, wrench = self._checked(x, wrench, k)
        R = self._advance(x, wrench, k)
        d = self.data
        x_next = np.concatenate([d.qpos, self._rot(d.qpos[3:7]).T @ d.qvel[:3], d.qvel[3:6]])
        return x_next, self._info(x, R)
