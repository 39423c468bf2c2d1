"""The planar MuJoCo peer: the same planar scenario in MujocoPlanarPlant and PlanarPlant agrees.

Checks: the three-joint model and the state conversions; free flight against the derived planar
forward dynamics; the matched contact law inside MuJoCo's rows; quasi-static normal forces under
a push and under a planar torque (sign: positive tau about -y_B loads wheel 2); the wheel lost
under a slowly growing lateral force; a closed-loop run of the preset paper-a through the runner.
"""

import numpy as np
import pytest
from lateral_ramp import lateral_ramp  # tests/lateral_ramp.py

mujoco = pytest.importorskip("mujoco")

from symslide import model  # noqa: E402
from symslide.geometry import planar_two_wheel, three_wheel  # noqa: E402
from symslide.sim.contact import ContactParams, Surface  # noqa: E402
from symslide.sim.mujoco_peer import MujocoStepInfo  # noqa: E402
from symslide.sim.mujoco_planar import MujocoPlanarPlant  # noqa: E402
from symslide.sim.plant import PlanarPlant, SimulationError, StepInfo, Vehicle  # noqa: E402

DT = 1e-3
PUSH = 10.0
GEOMETRY = planar_two_wheel()
R_D, H = GEOMETRY.wheel_distance, GEOMETRY.tip_height
COMPLIANT = ContactParams(mode="compliant", stiffness=1e4, damping=50.0, mu_roll=0.5, mu_lateral=0.5)
CEILING = Surface()  # z = 2 m, normal (0, 0, -1)
TILTED = Surface(point=(0.3, 0.0, 2.0), normal=(0.2, 0.0, -1.0))  # a ceiling tilted in the plane
ALIGNED = {CEILING: 0.0, TILTED: float(np.arctan(0.2))}  # body angle with z_B along -normal


def _gravity_compensation(vehicle):
    rb = model.function("rigid_body_planar")
    J, c = np.asarray(vehicle.inertia, dtype=float)[1, 1], np.asarray(vehicle.com_offset, dtype=float)[[0, 2]]
    return lambda x: np.asarray(rb(x[3:], x[2], vehicle.mass, J, c, vehicle.gravity)[2]).ravel()


def _run(plant, wrench_of_k, steps, theta=0.0):
    """Steps from rest at body angle ``theta`` under gravity compensation plus the caller's
    wrench; the last state and the infos."""
    g = _gravity_compensation(plant.vehicle)
    x = plant.resting_state(theta=theta, standoff=-1e-5)
    infos = []
    for k in range(steps):
        x, info = plant.step(x, g(x) + wrench_of_k(k), k)
        infos.append(info)
    return x, infos


# --- the model and the state convention -------------------------------------------------

def test_model_joints_and_state_conversion_match_mujoco():
    vehicle = Vehicle(com_offset=(0.01, -0.02, 0.03))
    plant = MujocoPlanarPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT)
    m, d = plant.model, plant.data
    assert (m.nq, m.nv, m.npair) == (3, 3, 2)
    assert list(m.jnt_type) == [mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE]
    np.testing.assert_array_equal(m.jnt_axis, [[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    wheels = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"wheel{i}") for i in range(2)]
    assert np.all(m.geom_type[wheels] == mujoco.mjtGeom.mjGEOM_SPHERE)
    np.testing.assert_allclose(m.geom_pos[wheels], [[-R_D, 0, H - 0.02], [R_D, 0, H - 0.02]], atol=1e-15)
    rng = np.random.default_rng(11)
    for _ in range(10):
        x = rng.normal(size=6)
        qpos, qvel = plant.to_mujoco(x)
        np.testing.assert_allclose(plant.from_mujoco(qpos, qvel), x, atol=1e-15)
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(m, d)
        R = plant.rotation(x)
        # The attitude is the planar model's rot_y(-theta); O_B sits at (x, 0, z).
        np.testing.assert_allclose(R, model.function("kinematics_spatial")(
            [np.cos(x[2] / 2), 0, -np.sin(x[2] / 2), 0], np.zeros(6))[2], atol=1e-15)
        np.testing.assert_allclose(d.xmat[1].reshape(3, 3), R, atol=1e-15)
        np.testing.assert_allclose(d.xpos[1], [x[0], 0, x[1]], atol=1e-15)
        # MuJoCo's body velocity at the CoM, (rot, lin) in W: omega about -y and R (v + omega_B x r_c).
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, 1, vel, 0)
        omega_b = np.array([0.0, -x[5], 0.0])
        np.testing.assert_allclose(vel[:3], R @ omega_b, atol=1e-14)
        v_b = np.array([x[3], 0.0, x[4]])
        np.testing.assert_allclose(vel[3:], R @ (v_b + np.cross(omega_b, vehicle.com_offset)), atol=1e-14)
        # The planar pose rate is MuJoCo's qvel.
        pose_dot = np.asarray(model.function("kinematics_planar")(x[2], x[3:])).ravel()
        np.testing.assert_allclose(qvel, pose_dot, atol=1e-14)


def test_free_flight_agrees_with_the_derived_planar_forward_dynamics():
    # Products of inertia and c_y load only the degrees of freedom the joints remove.
    vehicle = Vehicle(inertia=((0.0784, 0.003, -0.002), (0.003, 0.0818, 0.001), (-0.002, 0.001, 0.1534)),
                      com_offset=(0.01, -0.02, 0.03))
    plant = MujocoPlanarPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT)
    planar = PlanarPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT)
    fd = model.function("forward_dynamics_planar")
    J, r_c = np.asarray(vehicle.inertia)[1, 1], np.asarray(vehicle.com_offset)[[0, 2]]
    rng = np.random.default_rng(5)
    for _ in range(6):
        x = np.concatenate([[0.2, 0.5, rng.normal() * 0.5], rng.normal(size=3)])  # 1.2 m below: no contact
        w = rng.normal(size=3) * [5, 5, 0.3] + [0, 40, 0]
        nu_dot = np.asarray(fd(x[3:], x[2], vehicle.mass, J, r_c, vehicle.gravity, w)).ravel()
        acc = plant.acceleration(x, w)
        assert plant.data.nefc == 0
        np.testing.assert_allclose(acc, nu_dot, rtol=0, atol=1e-11 * np.abs(nu_dot).max())
        x1, info = plant.step(x, w)
        assert np.all(info.mode == 0) and np.all(info.normal_forces == 0) and np.all(info.gaps > 1.0)
        # MuJoCo's semi-implicit Euler in its coordinates (x_W, z_W, theta) with the derived rate.
        qpos, qvel = plant.to_mujoco(x)
        c, s = np.cos(x[2]), np.sin(x[2])
        a_b = nu_dot[:2] + x[5] * np.array([-x[4], x[3]])  # R^T a_W = v_B' + omega_B x v_B
        qvel1 = qvel + DT * np.array([c * a_b[0] - s * a_b[1], s * a_b[0] + c * a_b[1], nu_dot[2]])
        np.testing.assert_allclose(x1, plant.from_mujoco(qpos + DT * qvel1, qvel1), rtol=0, atol=1e-13)
        # PlanarPlant integrates the body-frame twist instead: O(dt^2) apart.
        xp, _ = planar.step(x, w)
        assert np.abs(x1 - xp).max() < 10 * DT ** 2 * (1 + np.abs(nu_dot).max()) * (1 + np.abs(x[3:]).max())


# --- the matched contact law ------------------------------------------------------------

def test_compliant_rows_realise_the_matched_spring_damper():
    plant = MujocoPlanarPlant(GEOMETRY, Vehicle(), CEILING, COMPLIANT, DT, implicitness=0.5)
    params = plant.contact_parameters()
    k, c = COMPLIANT.stiffness, COMPLIANT.damping
    np.testing.assert_allclose(params["stiffness"], k, rtol=1e-12)
    np.testing.assert_allclose(params["implicitness"], 0.5, rtol=1e-9)
    np.testing.assert_allclose(params["damping_end"] + params["damping_start"], k * DT + c, rtol=1e-9)
    np.testing.assert_allclose(params["friction"], COMPLIANT.mu_roll)
    _run(plant, lambda k: np.array([0.3, PUSH, 0.05]), 60)
    m, d = plant.model, plant.data
    rows = np.array([d.contact[i].efc_address for i in range(d.ncon) if d.contact[i].efc_address >= 0])
    assert len(rows) == 2
    # Ahat of the three-joint body: MuJoCo's mean translational invweight, not 1/m.
    np.testing.assert_allclose(d.efc_diagA[rows], plant.diag_approx, rtol=1e-12)
    assert plant.diag_approx == pytest.approx(m.body_invweight0[1, 0])
    assert plant.diag_approx == pytest.approx(2 / (3 * plant.vehicle.mass), rel=1e-6)
    v_end = np.zeros(d.nefc)
    mujoco.mj_mulJacVec(m, d, v_end, d.qvel)
    expected = -k * d.efc_pos[rows] - (k * DT + c) * 0.5 * (d.efc_vel[rows] + v_end[rows])
    np.testing.assert_allclose(d.efc_force[rows], expected, rtol=1e-8)
    # The lateral (y) friction row moves nothing in the plane and carries no force.
    assert np.all(np.abs(d.efc_force[rows + 1]) < 1e-9 * d.efc_force[rows].max())


def _normal_forces(plant, wrench_of_k, steps, theta=0.0):
    _, infos = _run(plant, wrench_of_k, steps, theta)
    return np.array([i.normal_forces for i in infos])


def test_compliant_push_transient_matches_planar_plant():
    push = lambda k: np.array([0.0, PUSH, 0.0])  # noqa: E731
    vehicle = Vehicle()
    reference = _normal_forces(PlanarPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT), push, 200)
    peak = reference.max()
    assert peak > 6.0  # a real transient: overshoot above the 5 N static share
    exact = _normal_forces(MujocoPlanarPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT, implicitness=1.0), push, 200)
    np.testing.assert_allclose(exact, reference, rtol=0, atol=1e-9 * peak)  # the same discrete law
    default = _normal_forces(MujocoPlanarPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT), push, 200)
    np.testing.assert_allclose(default, reference, rtol=0, atol=0.05 * peak)


# --- quasi-static normal forces ---------------------------------------------------------

@pytest.mark.parametrize("mode", ["compliant", "rigid"])
def test_resting_push_normal_forces_agree(mode):
    vehicle = Vehicle()
    contact = ContactParams(mode=mode, stiffness=1e4, damping=50.0, mu_roll=0.5, mu_lateral=0.5)
    wrench = np.array([0.0, vehicle.mass * vehicle.gravity + PUSH, 0.0])  # gravity compensation at theta = 0
    fn = {}
    for cls in (MujocoPlanarPlant, PlanarPlant):
        plant = cls(GEOMETRY, vehicle, CEILING, contact, DT)
        x = plant.resting_state(standoff=-1e-5)
        for k in range(500):
            x, info = plant.step(x, wrench, k)
        assert isinstance(info, StepInfo) and np.all(info.mode == 1)
        assert abs(x[2]) < 1e-12  # symmetric: no rotation
        np.testing.assert_allclose(info.contact_wrench, [0, 0, -PUSH, 0, 0, 0], atol=0.05)
        fn[cls] = info.normal_forces
    np.testing.assert_allclose(fn[MujocoPlanarPlant], fn[PlanarPlant], rtol=0.05)
    np.testing.assert_allclose(fn[MujocoPlanarPlant], PUSH / 2, rtol=0.01)
    np.testing.assert_allclose(fn[PlanarPlant], PUSH / 2, rtol=0.01)


@pytest.mark.parametrize("surface", [CEILING, TILTED], ids=["ceiling", "tilted"])
def test_planar_torque_shifts_the_normal_forces(surface):
    # tau about -y_B, ramped in smoothly after the push settles, then held: the static solution
    # f_n = PUSH / 2 -+ tau / (2 r_d): positive tau unloads wheel 1 (x_B = -r_d) and loads wheel 2.
    tau, start, ramp, steps = 0.3, 200, 600, 1500
    s = lambda k: min(1.0, max(0.0, (k - start) / ramp))  # noqa: E731
    wrench = lambda k: np.array([0.0, PUSH, tau * 0.5 * (1 - np.cos(np.pi * s(k)))])  # noqa: E731
    # The rocking mode about the tip (2 k r_d^2 against J_yy + m h^2: 0.35 s, lightly damped)
    # is averaged over one period.
    period = int(round(2 * np.pi * np.sqrt((0.0818 + 4.04 * H ** 2) / (2 * COMPLIANT.stiffness * R_D ** 2)) / DT))
    fn = {}
    for cls in (MujocoPlanarPlant, PlanarPlant):
        hist = _normal_forces(cls(GEOMETRY, Vehicle(), surface, COMPLIANT, DT), wrench, steps, ALIGNED[surface])
        fn[cls] = hist[-period:].mean(axis=0)
    shift = tau / (2 * R_D)  # 1.79 N
    for f in fn.values():
        np.testing.assert_allclose(f, [PUSH / 2 - shift, PUSH / 2 + shift], rtol=0.02)
    np.testing.assert_allclose(fn[MujocoPlanarPlant], fn[PlanarPlant], rtol=0.01)


# --- tip-over ---------------------------------------------------------------------------

def _lateral_ramp(plant, rate=2.0, t0=0.2, f_max=3.2):
    """A lateral force along +x_B at O_B growing at ``rate`` N/s after ``t0``: the force at which
    a wheel's normal force first drops below 1 N, and at which a wheel first lifts off."""
    return lateral_ramp(plant, lambda f: np.array([f, PUSH, 0.0]), _gravity_compensation(plant.vehicle), DT,
                        rate, t0, f_max)

def test_lateral_force_loses_a_wheel_at_the_same_threshold():
    f_lift = PUSH * R_D / H  # moment balance about wheel 2's contact: 2.8 N
    f_1N = (PUSH / 2 - 1.0) * 2 * R_D / H  # wheel 1 at 1 N: 2.24 N
    results = {cls: _lateral_ramp(cls(GEOMETRY, Vehicle(), CEILING, COMPLIANT, DT))
               for cls in (MujocoPlanarPlant, PlanarPlant)}
    for below_1N, lift, until in results.values():
        assert below_1N is not None and lift is not None
        assert below_1N[1] == 0 and lift[1] == 0  # wheel 1, at x_B = -r_d, opposite the push
        assert below_1N[0] == pytest.approx(f_1N, rel=0.03)
        assert lift[0] == pytest.approx(f_lift, rel=0.03)
        assert until >= 0.95 * f_lift
    (mb, ml, _), (pb, pl, _) = results[MujocoPlanarPlant], results[PlanarPlant]
    assert mb[0] == pytest.approx(pb[0], rel=0.01) and ml[0] == pytest.approx(pl[0], rel=0.01)


# --- interface, runner ------------------------------------------------------------------

def test_interface_and_errors():
    plant = MujocoPlanarPlant(GEOMETRY, Vehicle(), TILTED, COMPLIANT, DT)
    reference = PlanarPlant(GEOMETRY, Vehicle(), TILTED, COMPLIANT, DT)
    theta = ALIGNED[TILTED] + 0.002
    x = plant.resting_state(theta=theta, standoff=-2e-3)
    np.testing.assert_array_equal(x, reference.resting_state(theta=theta, standoff=-2e-3))
    x1, info = plant.step(x, np.array([0.0, 5.0, 0.0]))
    assert isinstance(info, MujocoStepInfo) and x1.shape == (6,)
    assert info.normal_forces.shape == (2,) and info.friction_forces.shape == (2, 1)
    assert info.contact_points.shape == (2, 3) and info.contact_forces.shape == (2, 3)
    assert np.all(info.normal_forces > 0) and np.all(info.mode > 0)
    # Gaps, rim points, normal and tangent as PlanarPlant's derived wheel contact has them.
    _, _, gaps, _, _, (points, normals, tangents) = reference._terms(x)
    np.testing.assert_allclose(info.gaps, gaps, atol=1e-12)
    np.testing.assert_allclose(info.contact_points, points, atol=1e-12)
    assert np.all(info.contact_points[:, 1] == 0) and np.all(info.contact_forces[:, 1] == 0)
    np.testing.assert_allclose(info.normal_forces[:, None] * normals + info.friction_forces[:, :1] * tangents[:, 0],
                               info.contact_forces, atol=1e-12)
    with pytest.raises(SimulationError, match="non-finite"):
        plant.step(x, [np.nan, 0, 0], k=7)
    with pytest.raises(SimulationError, match="shape"):
        plant.step(np.zeros(13), np.zeros(3))
    with pytest.raises(ValueError, match="2 wheels"):
        MujocoPlanarPlant(three_wheel(), Vehicle(), CEILING, COMPLIANT, DT)
    with pytest.raises(ValueError, match="x-z plane"):
        MujocoPlanarPlant(GEOMETRY, Vehicle(), Surface(normal=(0.0, 0.3, -1.0)), COMPLIANT, DT)
    with pytest.raises(ValueError, match="implicitness"):
        MujocoPlanarPlant(GEOMETRY, Vehicle(), CEILING, COMPLIANT, DT, implicitness=0.0)


def test_paper_a_runs_closed_loop_in_the_mujoco_peer():
    from symslide.loop.python import build_loop, simulate
    from symslide.sim.scenario import load_scenario

    sc = load_scenario("paper-a")
    assert isinstance(build_loop(sc, plant="mujoco").plant, MujocoPlanarPlant)
    res = simulate(sc, plant="mujoco", duration=4.0)
    assert res.error is None and res.summary["error"] is None
    assert res.summary["plant"] == "mujoco" and res.summary["full_contact_reached"]
    assert not res.summary["unstable"]
    fn = res.log.normal_forces(true=True)
    assert np.all(fn[-50:] > 1.0)  # both wheels pressed at the end (push 15 N from t = 2 s)
