"""A MuJoCo peer of :class:`symslide.sim.plant.PlanarPlant`, for cross-checking planar controllers.

:class:`MujocoPlanarPlant` takes the same constructor arguments, the same state
``x = (x, z, theta, v_x, v_z, omega)`` (theta, omega and the torque about -y_B; (v_x, v_z) in B)
and the same ``step(x, wrench, k) -> (x_next, StepInfo)`` with the planar wrench
``(f_x, f_z, tau)`` in B about O_B as ``PlanarPlant``; ``resting_state(theta, standoff)`` is
delegated to a PlanarPlant. It is the planar sibling of :class:`symslide.sim.mujoco_peer.MujocoPlant`
and reuses its pieces: the MJCF (:func:`symslide.sim.mujoco_peer.build_mjcf`, with the free joint
swapped for three planar joints), the solref/solimp/impratio mapping that makes MuJoCo's contact
force equal symslide's implicit spring-damper (``MujocoPlant._set_contact_parameters`` and
``contact_parameters``; see the mujoco_peer module docstring for the derivation, which holds for
any ``efc_diagA``), and the StepInfo extraction (``MujocoPlant._info``).

The model
---------
* The vehicle body's frame is O_B, its inertial frame at the true CoM as in the spatial peer. It
  has three joints, applied in this order: ``x`` (slide along x_W), ``z`` (slide along z_W) and
  ``theta`` (hinge about ``-y_W`` through O_B). Slides first, so their axes stay the world's; the
  hinge about -y makes MuJoCo's attitude ``rot_y(-theta)``, the planar model's, so the joint
  coordinates *are* the planar pose: ``qpos = (x, z, theta)``, and ``qvel = (x', z', omega)``:
  the world velocity of O_B (the hinge passes through O_B, so rotation does not move it) and
  omega itself (about -y_W = -y_B). Hence ``(v_x, v_z) = R(theta)^T (x', z')`` in the plane with
  ``R = [[cos, -sin], [sin, cos]]`` (the (x, z) block of ``rot_y(-theta)``).
* Only the (x, z) components of the CoM offset and J_yy of the inertia act in the plane, as in
  PlanarPlant (a hinge's inertia is ``a^T J a + m |a x r_c|^2``; products of inertia and c_y only
  load the missing degrees of freedom, which the joints absorb).
* Wheels are *spheres* of the wheel radius at the wheel centres (x_B = -+r_d, y = 0), the surface
  the plane geom through the surface point with its z axis along the outward normal (in x-z).
  Why spheres: with the motion confined to y = 0 and the plane's normal in the x-z plane, the
  sphere-plane distance is exactly the planar circle-line gap of ``wheel_contact_planar``, its
  contact point (the rim point nearest the plane) lies in y = 0, and there is exactly one contact
  per wheel, so the per-wheel ContactParams map one-to-one onto one MuJoCo contact row (the
  mapping of the spatial peer, unchanged). A cylinder or capsule along y would model the same
  line contact no better (the joints already forbid the roll that distinguishes them) but
  MuJoCo's capsule-plane and cylinder-plane collisions return two to four contacts per wheel (end
  caps, rim points) when the axis lies parallel to the plane, splitting each wheel's load and
  stiffness over a varying number of rows.
* Friction: condim 3, elliptic cone, isotropic ``mu = mu_roll`` per wheel: the planar model's only
  friction direction is along the line (its friction polygon has the two edges +-mu_roll t), and
  the lateral (y) friction row has a zero Jacobian here (no y motion, and omega about y moves no
  point along y), so it carries no force and mu_lateral plays no part, as in PlanarPlant.

The actuation wrench goes to ``qfrc_applied`` directly: the generalized force of the slides is
the force's world x and z components ``R (f_x, f_z)``, and that of the hinge (axis -y through
O_B) is the moment about -y_B about O_B, i.e. ``tau`` itself; no CoM shift is needed (MujocoPlant's
``xfrc_applied`` acts at the CoM and needs one). ``xfrc_applied`` stays zero.

Contacts, the matched compliant law, rigid mode and the remaining differences from the symslide
plant are those of the spatial peer (see :mod:`symslide.sim.mujoco_peer`): with MuJoCo's
``efc_diagA`` of a contact row, here ``body_invweight0`` of the three-joint body (about 2/(3 m):
MuJoCo averages the translational diagonal of ``J M^-1 J^T``, whose y entry is zero in the
plane) instead of 1/m, the same solref/solimp formulas give the same force law. StepInfo is
PlanarPlant's layout: friction forces (2, 1) along the planar tangent (x_B projected on the line,
as ``wheel_contact_planar``'s), contact points and forces in B embedded in 3D with y = 0 (the
lateral friction component, zero up to round-off, is dropped).
"""

from __future__ import annotations

import numpy as np

from ..geometry import EndEffector
from . import mujoco_peer as _peer  # raises ImportError with the install hint without MuJoCo
from .contact import ContactParams, Surface
from .mujoco_peer import DEFAULT_IMPLICITNESS, MujocoStepInfo
from .plant import PlanarPlant, Vehicle

mujoco = _peer.mujoco

__all__ = ["MujocoPlanarPlant", "build_planar_mjcf"]

_FREE_JOINT = '<freejoint name="free" align="false"/>'
_PLANAR_JOINTS = ('<joint name="x" type="slide" axis="1 0 0"/>\n'
                  '      <joint name="z" type="slide" axis="0 0 1"/>\n'
                  '      <joint name="theta" type="hinge" axis="0 -1 0"/>')


def build_planar_mjcf(geometry: EndEffector, vehicle: Vehicle, surface: Surface, dt: float,
                      friction: np.ndarray | None = None, impratio: float = 1.0) -> str:
    """Return the MJCF text of a planar scenario.

    The spatial peer's model with the free joint replaced by
    slide x, slide z and a hinge about -y (in that order). Contact solver parameters are
    placeholders; :class:`MujocoPlanarPlant` writes the matched ones into the compiled model.
    """
    xml = _peer.build_mjcf(geometry, vehicle, surface, dt, friction, impratio)
    if xml.count(_FREE_JOINT) != 1:
        raise RuntimeError("symslide.sim.mujoco_peer.build_mjcf no longer emits the free joint "
                           f"{_FREE_JOINT!r} that the planar peer replaces; update build_planar_mjcf")
    return xml.replace(_FREE_JOINT, _PLANAR_JOINTS).replace('model="symslide_peer"', 'model="symslide_planar_peer"')


class MujocoPlanarPlant(_peer._MujocoPeer):
    """The planar two-wheel vehicle simulated by MuJoCo; the interface of PlanarPlant.

    State x = (x, z, theta, v_x, v_z, omega): the position of O_B in the world (x, z) plane, the
    body angle about -y, the velocity of O_B in B and the angular rate about -y_B. ``step`` takes
    the planar actuation wrench (f_x, f_z, tau about -y_B) about O_B in B, gravity compensation
    included by the caller.

    Parameters
    ----------
    geometry, vehicle, surface, contact, dt
        As for PlanarPlant (two wheels; the surface normal and point in the x-z plane).
    implicitness : float in (0, 1]
        As for MujocoPlant: compliant mode's share of the contact damping on the end-of-step
        normal velocity.

    ``model``, ``data`` and ``xml`` are MuJoCo's objects and the MJCF text, for inspection;
    ``contact_parameters()`` reports the matched MuJoCo contact parameters as MujocoPlant's does.
    """

    n_dof = 3

    def __init__(self, geometry: EndEffector, vehicle: Vehicle = Vehicle(), surface: Surface = Surface(),
                 contact: ContactParams = ContactParams(), dt: float = 1e-3, *,
                 implicitness: float = DEFAULT_IMPLICITNESS):
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        if not 0 < implicitness <= 1:
            raise ValueError(f"implicitness: in (0, 1], got {implicitness!r}")
        # The reference plant validates the two wheels and the in-plane surface, and provides
        # the resting states.
        self._reference = PlanarPlant(geometry, vehicle, surface, contact, dt)
        self.implicitness = float(implicitness)
        self.geometry, self.vehicle, self.surface, self.contact, self.dt = geometry, vehicle, surface, contact, dt
        n = geometry.n_wheels
        self.mu = contact.per_wheel("mu_roll", n)  # the planar model's only friction direction
        # Attributes _MujocoPeer._info reads: wheel centres and tangent seeds (x_B: the planar
        # tangent is x_B projected on the line) in the plane y = 0, the outward normal.
        self._centres = geometry.wheel_centres.copy()
        self._centres[:, 1] = 0.0
        self._rolling = np.tile([1.0, 0.0, 0.0], (n, 1))
        self._n = surface.unit_normal.copy()
        self._n[1] = 0.0
        self.xml = build_planar_mjcf(geometry, vehicle, surface, dt, self.mu)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name) for name in ("x", "z", "theta")]
        in_order = list(m.jnt_qposadr[joints]) == list(m.jnt_dofadr[joints]) == [0, 1, 2]
        if m.nq != 3 or m.nv != 3 or not in_order:
            raise RuntimeError(f"unexpected planar MuJoCo model: nq = {m.nq}, nv = {m.nv}")
        # The contact matching is the spatial peer's: it reads efc_diagA's approximation
        # (body_invweight0) of this model, writes pair solref/solimp/solreffriction and impratio.
        self._index_model()
        self._set_contact_parameters()

    # --- state conversion -------------------------------------------------------------
    @staticmethod
    def _plane_rotation(theta: float) -> tuple[float, float]:
        return float(np.cos(theta)), float(np.sin(theta))

    def rotation(self, x) -> np.ndarray:
        """Rotation B -> W (3x3) of the state's body angle: rot_y(-theta), MuJoCo's ``xmat``."""
        c, s = self._plane_rotation(np.asarray(x, dtype=float)[2])
        return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])

    def to_mujoco(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(qpos (3), qvel (3)) of the symslide planar state x."""
        x = np.asarray(x, dtype=float)
        c, s = self._plane_rotation(x[2])
        return x[:3].copy(), np.array([c * x[3] - s * x[4], s * x[3] + c * x[4], x[5]])

    def from_mujoco(self, qpos, qvel) -> np.ndarray:
        """Return the symslide planar state of MuJoCo's (qpos, qvel)."""
        qpos, qvel = np.asarray(qpos, dtype=float), np.asarray(qvel, dtype=float)
        c, s = self._plane_rotation(qpos[2])
        return np.array([qpos[0], qpos[1], qpos[2], c * qvel[0] + s * qvel[1], -s * qvel[0] + c * qvel[1], qvel[2]])

    def resting_state(self, theta: float = 0.0, standoff: float = 0.0) -> np.ndarray:
        """Return a resting state, as PlanarPlant.resting_state (delegated to it).

        As PlanarPlant.resting_state (delegated to it): facing the surface at body angle
        ``theta`` and ``standoff`` (m), at rest.
        """
        return self._reference.resting_state(theta=theta, standoff=standoff)

    def _load(self, x, wrench) -> np.ndarray:
        d = self.data
        qpos, qvel = self.to_mujoco(x)
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        c, s = self._plane_rotation(x[2])
        f_x, f_z, tau = wrench
        # Generalized forces: world (x, z) components of the force, and the moment about the
        # hinge axis -y through O_B, which is tau.
        d.qfrc_applied[:] = (c * f_x - s * f_z, s * f_x + c * f_z, tau)
        return self.rotation(x)

    def acceleration(self, x, wrench) -> np.ndarray:
        """Return MuJoCo's planar twist rate (v_x', v_z', omega') in B at state x under ``wrench``.

        MuJoCo's planar twist rate (v_x', v_z', omega') in B at state x under ``wrench``
        (contacts included), from ``mj_forward``: v_B' = R^T a_W - omega_B x v_B, with
        omega_B = (0, -omega, 0).
        """
        x, wrench = np.asarray(x, dtype=float), np.asarray(wrench, dtype=float)
        self._load(x, wrench)
        mujoco.mj_forward(self.model, self.data)
        a = self.data.qacc
        c, s = self._plane_rotation(x[2])
        v_x, v_z, omega = x[3:]
        return np.array([c * a[0] + s * a[1] + omega * v_z, -s * a[0] + c * a[1] - omega * v_x, a[2]])

    # --- stepping ---------------------------------------------------------------------
    def step(self, x: np.ndarray, wrench: np.ndarray, k: int = 0) -> tuple[np.ndarray, MujocoStepInfo]:
        """Advance the planar state ``x`` by one time step under the planar ``wrench`` (in B).

        ``k`` is the step index, quoted in error messages. The contact forces reported are those
        MuJoCo applied during the step (computed at the start state, as PlanarPlant's).
        """
        x, wrench = self._checked(x, wrench, k)
        R = self._advance(x, wrench, k)
        return self.from_mujoco(self.data.qpos, self.data.qvel), self._info(x, R)

    def _info(self, x, R) -> MujocoStepInfo:
        """Return the spatial peer's StepInfo reduced to PlanarPlant's layout.

        The extraction runs at the embedded pose (x, 0, z); PlanarPlant's layout has one tangent
        (along the line), y = 0 in points and forces.
        """
        info = super()._info(np.array([x[0], 0.0, x[1]]), R)
        info.friction_forces = info.friction_forces[:, :1].copy()
        for a in (info.contact_points, info.contact_forces, info.mujoco_contact_pos):
            a[:, 1] = 0.0
        return info
