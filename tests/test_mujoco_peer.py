"""The MuJoCo peer: the same scenario in MujocoPlant and SpatialPlant agrees.

Checks: state conversions; free flight against the derived forward dynamics; the matched contact
law inside MuJoCo's solver rows; quasi-static normal forces (compliant with k = 1e4 N/m, and
rigid); the tip-over threshold under a slowly growing lateral force; sliding friction.
"""

import numpy as np
import pytest
from lateral_ramp import lateral_ramp  # tests/lateral_ramp.py

mujoco = pytest.importorskip("mujoco")

from symslide import model  # noqa: E402
from symslide.geometry import three_wheel  # noqa: E402
from symslide.sim.contact import ContactParams, Surface  # noqa: E402
from symslide.sim.mujoco_peer import DEFAULT_IMPLICITNESS, MujocoPlant, MujocoStepInfo  # noqa: E402
from symslide.sim.plant import SimulationError, SpatialPlant, StepInfo, Vehicle  # noqa: E402

DT = 1e-3
PUSH = 10.0
GEOMETRY = three_wheel()
COMPLIANT = ContactParams(mode="compliant", stiffness=1e4, damping=50.0, mu_roll=0.5, mu_lateral=0.5)
CEILING = Surface()  # the default: z = 2 m, normal -z
WALL = Surface(point=(1.0, 0.5, 1.0), normal=(-1.0, 0.2, 0.1))  # an oblique wall


def _gravity_compensation(vehicle):
    rb = model.function("rigid_body_spatial")
    J, r_c = vehicle.inertia_entries, np.asarray(vehicle.com_offset, dtype=float)
    return lambda x: np.asarray(rb(x[7:], x[3:7], vehicle.mass, J, r_c, vehicle.gravity)[2]).ravel()


def _run(plant, vehicle, wrench_of_k, steps, x=None, every=None):
    """Run ``steps`` steps with the caller's wrench plus gravity compensation; return the last
    state and info, and (if ``every``) the list of infos."""
    g = _gravity_compensation(vehicle)
    x = plant.resting_state(standoff=-1e-5) if x is None else x
    infos = []
    for k in range(steps):
        x, info = plant.step(x, g(x) + wrench_of_k(k), k)
        if every:
            infos.append(info)
    return x, info, infos


def _random_state(rng):
    q = rng.normal(size=4)
    return np.concatenate([rng.normal(size=3), q / np.linalg.norm(q), rng.normal(size=3), rng.normal(size=3)])


# --- state conventions ------------------------------------------------------------------

def test_state_conversion_round_trips_and_matches_mujoco_free_joint_semantics():
    vehicle = Vehicle(com_offset=(0.01, -0.02, 0.03))
    plant = MujocoPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT)
    m, d = plant.model, plant.data
    rng = np.random.default_rng(7)
    for _ in range(20):
        x = _random_state(rng)
        qpos, qvel = plant.to_mujoco(x)
        back = plant.from_mujoco(qpos, qvel)
        np.testing.assert_array_equal(back[:7], x[:7])
        np.testing.assert_allclose(back, x, rtol=0, atol=1e-15 * max(1.0, np.abs(x).max()) * 4)
        # What MuJoCo makes of it: body origin at p, attitude quat, CoM at p + R r_c, world
        # angular velocity R omega, CoM velocity R (v + omega x r_c).
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(m, d)
        R = plant.rotation(x)
        np.testing.assert_allclose(d.xpos[1], x[:3], atol=1e-14)
        np.testing.assert_allclose(d.xmat[1].reshape(3, 3), R, atol=1e-14)
        np.testing.assert_allclose(d.xipos[1], x[:3] + R @ vehicle.com_offset, atol=1e-14)
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, 1, vel, 0)  # (rot, lin) at the CoM, W
        np.testing.assert_allclose(vel[:3], R @ x[10:13], atol=1e-13)
        np.testing.assert_allclose(vel[3:], R @ (x[7:10] + np.cross(x[10:13], vehicle.com_offset)), atol=1e-13)


def test_the_model_is_built_from_the_parameters():
    vehicle = Vehicle(mass=3.5, inertia=((0.07, 0.002, 0.0), (0.002, 0.08, 0.0), (0.0, 0.0, 0.15)),
                      com_offset=(0.0, 0.01, -0.02), gravity=9.5)
    plant = MujocoPlant(GEOMETRY, vehicle, WALL, COMPLIANT, 2e-3)
    m = plant.model
    assert m.opt.timestep == 2e-3 and np.allclose(m.opt.gravity, [0, 0, -9.5])
    assert m.body_mass[1] == pytest.approx(3.5)
    np.testing.assert_allclose(m.body_ipos[1], vehicle.com_offset, atol=1e-15)
    # Inertia about the CoM in B axes, from MuJoCo's principal axes and values.
    Ri = np.zeros(9)
    mujoco.mju_quat2Mat(Ri, m.body_iquat[1])
    Ri = Ri.reshape(3, 3)
    np.testing.assert_allclose(Ri @ np.diag(m.body_inertia[1]) @ Ri.T, vehicle.inertia, atol=1e-12)
    wheels = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"wheel{i}") for i in range(3)]
    np.testing.assert_allclose(m.geom_pos[wheels], GEOMETRY.wheel_centres, atol=1e-15)
    np.testing.assert_allclose(m.geom_size[wheels, 0], GEOMETRY.wheel_radius)
    assert m.npair == 3 and np.all(m.pair_dim == 3) and m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC


# --- free flight ------------------------------------------------------------------------

def test_free_flight_agrees_with_the_derived_forward_dynamics():
    vehicle = Vehicle(inertia=((0.0784, 0.003, -0.002), (0.003, 0.0818, 0.001), (-0.002, 0.001, 0.1534)),
                      com_offset=(0.01, -0.02, 0.03))
    plant = MujocoPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT)
    spatial = SpatialPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT)
    fd = model.function("forward_dynamics_spatial")
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = _random_state(rng)
        x[:3] = (0.0, 0.0, 0.5)  # 1.2 m below the ceiling: no contact
        x[7:] *= 0.5
        w = np.concatenate([rng.normal(size=3) * 5 + [0, 0, 40], rng.normal(size=3) * 0.3])
        nu_dot = np.asarray(fd(x[7:], x[3:7], vehicle.mass, vehicle.inertia_entries,
                               np.asarray(vehicle.com_offset), vehicle.gravity, w)).ravel()
        acc = plant.acceleration(x, w)
        assert plant.data.nefc == 0
        np.testing.assert_allclose(acc, nu_dot, rtol=0, atol=1e-10 * np.abs(nu_dot).max())
        x1, info = plant.step(x, w)
        assert np.all(info.mode == 0) and np.all(info.normal_forces == 0) and np.all(info.gaps > 1.0)
        # MuJoCo's semi-implicit Euler step with the derived rate, in its own coordinates.
        R = plant.rotation(x)
        v_w = R @ (x[7:10] + DT * (nu_dot[:3] + np.cross(x[10:13], x[7:10])))
        omega = x[10:13] + DT * nu_dot[3:]
        qpos = np.concatenate([x[:3] + DT * v_w, x[3:7]])
        mujoco.mju_quatIntegrate(qpos[3:], omega, DT)
        expected = plant.from_mujoco(qpos, np.concatenate([v_w, omega]))
        np.testing.assert_allclose(x1, expected, rtol=0, atol=1e-13)
        # SpatialPlant integrates the body-frame twist instead: O(dt^2) apart.
        xs, _ = spatial.step(x, w)
        assert np.abs(x1 - xs).max() < 10 * DT ** 2 * (1 + np.abs(nu_dot).max()) * (1 + np.abs(x[7:]).max())


# --- the matched contact law ------------------------------------------------------------

@pytest.mark.parametrize("implicitness", [1.0, DEFAULT_IMPLICITNESS])
def test_compliant_rows_realise_the_matched_spring_damper(implicitness):
    plant = MujocoPlant(GEOMETRY, Vehicle(), CEILING, COMPLIANT, DT, implicitness=implicitness)
    params = plant.contact_parameters()
    k, c = COMPLIANT.stiffness, COMPLIANT.damping
    np.testing.assert_allclose(params["stiffness"], k, rtol=1e-12)
    np.testing.assert_allclose(params["damping_end"], implicitness * (k * DT + c), rtol=1e-9)
    np.testing.assert_allclose(params["damping_start"], (1 - implicitness) * (k * DT + c), atol=1e-9)
    np.testing.assert_allclose(params["implicitness"], implicitness, rtol=1e-9)
    x, info, _ = _run(plant, plant.vehicle, lambda k: np.array([0, 0, PUSH, 0.05, -0.03, 0]), 60)
    m, d = plant.model, plant.data
    normal = d.efc_type == mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC
    rows = np.array([d.contact[i].efc_address for i in range(d.ncon) if d.contact[i].efc_address >= 0])
    assert len(rows) == 3 and np.all(normal[rows])
    imp = params["impedance"][0]
    np.testing.assert_allclose(d.efc_diagA[rows], plant.diag_approx, rtol=1e-12)  # Ahat = 1/m
    assert plant.diag_approx == pytest.approx(1 / plant.vehicle.mass)
    np.testing.assert_allclose(d.efc_KBIP[rows, 2], imp, rtol=1e-12)  # constant impedance
    np.testing.assert_allclose(d.efc_R[rows], (1 - imp) / imp * plant.diag_approx, rtol=1e-12)
    np.testing.assert_allclose(d.efc_R[rows + 1], d.efc_R[rows] / m.opt.impratio, rtol=1e-12)
    # The force MuJoCo applied in the last step, f = -k r - (k dt + c) [(1 - lambda) v + lambda v+]:
    # r and v the distance and normal velocity at the start of the step (efc_pos, efc_vel) and v+
    # the normal velocity at its end (J at the start times qvel after the step).
    v_end = np.zeros(d.nefc)
    mujoco.mj_mulJacVec(m, d, v_end, d.qvel)
    v_blend = (1 - implicitness) * d.efc_vel[rows] + implicitness * v_end[rows]
    expected = -k * d.efc_pos[rows] - (k * DT + c) * v_blend
    np.testing.assert_allclose(d.efc_force[rows], expected, rtol=1e-8)
    np.testing.assert_allclose(np.sort(info.normal_forces), np.sort(d.efc_force[rows]), rtol=1e-12)


def _normal_force_history(plant, vehicle, wrench, steps=200):
    _, _, infos = _run(plant, vehicle, lambda k: wrench, steps, every=True)
    return np.array([i.normal_forces for i in infos])


def test_compliant_transient_matches_spatial_plant():
    push = np.array([0, 0, PUSH, 0, 0, 0])
    vehicle = Vehicle()
    reference = _normal_force_history(SpatialPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT), vehicle, push)
    peak = reference.max()
    assert peak > 4.0  # a real transient: overshoot above the 10/3 N static share
    exact = _normal_force_history(MujocoPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT, implicitness=1.0),
                                  vehicle, push)
    np.testing.assert_allclose(exact, reference, rtol=0, atol=1e-9 * peak)  # the same discrete law
    default = _normal_force_history(MujocoPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT), vehicle, push)
    np.testing.assert_allclose(default, reference, rtol=0, atol=0.05 * peak)  # mostly explicit damping
    # An uneven load with a true CoM off the nominal one.
    vehicle = Vehicle(com_offset=(0.004, -0.003, 0.01))
    wrench = np.array([0, 0, PUSH, 0.1, -0.05, 0.0])
    reference = _normal_force_history(SpatialPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT), vehicle, wrench)
    peer = _normal_force_history(MujocoPlant(GEOMETRY, vehicle, CEILING, COMPLIANT, DT), vehicle, wrench)
    np.testing.assert_allclose(peer, reference, rtol=0, atol=0.05 * reference.max())


# --- quasi-static normal forces ---------------------------------------------------------

@pytest.mark.parametrize("surface", [CEILING, WALL], ids=["ceiling", "wall"])
def test_quasi_static_normal_forces_agree_compliant(surface):
    vehicle = Vehicle()
    fn = {}
    for cls in (MujocoPlant, SpatialPlant):
        plant = cls(GEOMETRY, vehicle, surface, COMPLIANT, DT)
        _, info, _ = _run(plant, vehicle, lambda k: np.array([0, 0, PUSH, 0, 0, 0]), 500)
        assert isinstance(info, StepInfo) and np.all(info.mode == 1)
        fn[cls] = info.normal_forces
        np.testing.assert_allclose(info.contact_wrench[:3], [0, 0, -PUSH], atol=0.05)
    np.testing.assert_allclose(fn[MujocoPlant], fn[SpatialPlant], rtol=0.05)
    np.testing.assert_allclose(fn[MujocoPlant], PUSH / 3, rtol=0.01)
    np.testing.assert_allclose(fn[SpatialPlant], PUSH / 3, rtol=0.01)


@pytest.mark.parametrize("mode", ["compliant", "rigid"])
def test_quasi_static_normal_forces_agree_under_an_uneven_load(mode):
    # A true CoM off the nominal one and a torque: unequal wheel loads on an oblique wall.
    vehicle = Vehicle(com_offset=(0.005, -0.01, 0.02))
    contact = ContactParams(mode=mode, stiffness=1e4, damping=50.0, mu_roll=0.3, mu_lateral=0.3)
    wrench = np.array([0, 0, PUSH, 0.3, -0.2, 0.0])
    fn = {}
    for cls in (MujocoPlant, SpatialPlant):
        _, info, _ = _run(cls(GEOMETRY, vehicle, WALL, contact, DT), vehicle, lambda k: wrench, 500)
        fn[cls] = info.normal_forces
    np.testing.assert_allclose(fn[MujocoPlant], fn[SpatialPlant], rtol=0.05)
    if mode == "rigid":
        # Rigid: the static (frictionless) solution. (Compliant tilts, and friction at the
        # wheels then carries part of the torque: both plants agree on that too.)
        static = np.asarray(model.function("normal_forces_3")(GEOMETRY.contact_points.ravel(), wrench)[0]).ravel()
        np.testing.assert_allclose(fn[MujocoPlant], static, rtol=1e-4)
        np.testing.assert_allclose(fn[SpatialPlant], static, rtol=1e-4)


# --- tip-over ---------------------------------------------------------------------------

def _lateral_ramp(plant, vehicle, rate=1.0, t0=0.2, f_max=1.6):
    """A lateral force toward -y_B at the CoM, growing at ``rate`` N/s after ``t0``: the force
    at which a wheel's normal force first drops below 1 N, and at which a wheel first lifts off."""
    return lateral_ramp(plant, lambda f: np.array([0, -f, PUSH, 0, 0, 0]), _gravity_compensation(vehicle), DT,
                        rate, t0, f_max)

def test_tip_over_threshold_agrees():
    vehicle = Vehicle()
    h, r_d = GEOMETRY.tip_height, GEOMETRY.wheel_distance
    d_e = GEOMETRY.edge_distances()[1]  # edge 2-3, at y = -r_d / 2, facing -y_B
    f_lift = PUSH * d_e / h  # moment balance about the edge: 1.4 N
    f_1N = (PUSH / 3 - 1.0) * (r_d + d_e) / h  # wheel 1 at 1 N: 0.98 N
    results = {cls: _lateral_ramp(cls(GEOMETRY, vehicle, CEILING, COMPLIANT, DT), vehicle)
               for cls in (MujocoPlant, SpatialPlant)}
    for below_1N, lift, until in results.values():
        assert below_1N is not None and lift is not None
        assert below_1N[1] == 0 and lift[1] == 0  # wheel 1, opposite the edge, in both
        assert below_1N[0] == pytest.approx(f_1N, rel=0.03)
        assert lift[0] == pytest.approx(f_lift, rel=0.03)
        assert until >= 0.95 * f_lift  # no tip-over below the threshold
    (mb, ml, _), (sb, sl, _) = results[MujocoPlant], results[SpatialPlant]
    assert mb[0] == pytest.approx(sb[0], rel=0.01) and ml[0] == pytest.approx(sl[0], rel=0.01)


# --- friction ---------------------------------------------------------------------------

def test_sliding_friction_is_mu_times_the_normal_force():
    vehicle = Vehicle()
    mu = 0.05
    contact = ContactParams(mode="compliant", stiffness=1e4, damping=50.0, mu_roll=mu, mu_lateral=mu)
    h = GEOMETRY.tip_height
    f = 2.0  # along -y_B, acting in the tip plane (torque h f about x_B): slides
    wrench = np.array([0, -f, PUSH, h * f, 0, 0])
    v, bias = {}, {}
    for name, plant in (("spatial", SpatialPlant(GEOMETRY, vehicle, CEILING, contact, DT)),
                        ("peer", MujocoPlant(GEOMETRY, vehicle, CEILING, contact, DT)),
                        ("peer-implicit", MujocoPlant(GEOMETRY, vehicle, CEILING, contact, DT, implicitness=1.0))):
        x, info, infos = _run(plant, vehicle, lambda k: wrench, 500, every=True)
        assert np.all(info.mode == 2)
        v[name] = x[8]
        # The normal force the wheel springs do not carry, over the last 0.2 s.
        fn = np.array([i.normal_forces for i in infos[-200:]])
        spring = -contact.stiffness * np.array([i.gaps for i in infos[-200:]])
        bias[name] = np.abs(fn.mean(axis=0) - spring.mean(axis=0)).max()
        if name != "spatial":
            np.testing.assert_allclose(np.linalg.norm(info.friction_forces, axis=1), mu * info.normal_forces,
                                       rtol=1e-3)
    assert v["peer"] == pytest.approx(v["spatial"], rel=0.02)
    assert v["peer"] == pytest.approx(-(f - mu * PUSH) / vehicle.mass * 500 * DT, rel=0.05)
    # MuJoCo's soft cone lifts a sliding wheel by ~ mu lambda (k dt + c) |v_slip|; SpatialPlant not.
    lift = mu * (contact.stiffness * DT + contact.damping) * abs(v["peer"])
    assert bias["spatial"] < 0.02 and bias["peer"] < 0.1 * lift
    assert bias["peer-implicit"] == pytest.approx(lift, rel=0.3)


def test_interface_and_errors():
    plant = MujocoPlant(GEOMETRY, Vehicle(), CEILING, ContactParams(), DT)
    x = plant.resting_state()
    np.testing.assert_array_equal(x, SpatialPlant(GEOMETRY, Vehicle(), CEILING, ContactParams(), DT).resting_state())
    x1, info = plant.step(x, np.zeros(6))
    assert isinstance(info, MujocoStepInfo) and x1.shape == (13,)
    assert info.contact_points.shape == (3, 3) and info.friction_forces.shape == (3, 2)
    # Gaps, rim points and tangents as the derived wheel contact has them (tilted, pressed state).
    plant = MujocoPlant(GEOMETRY, Vehicle(), WALL, COMPLIANT, DT)
    x = plant.resting_state(tilt=(0.01, -0.01), standoff=-3e-3)
    _, info = plant.step(x, np.zeros(6))
    wheel = model.numpy_module("spatial").wheel_contact_spatial
    gap, normal, point, t1, t2, _, _ = wheel(x[:3], x[3:7], GEOMETRY.wheel_centres, [GEOMETRY.wheel_radius],
                                             GEOMETRY.rolling_directions, np.asarray(WALL.point), WALL.unit_normal)
    np.testing.assert_allclose(info.gaps, gap, atol=1e-12)
    np.testing.assert_allclose(info.contact_points, point, atol=1e-12)
    assert np.all(info.normal_forces > 0)
    ft = info.friction_forces
    np.testing.assert_allclose(info.normal_forces[:, None] * normal + ft[:, :1] * t1 + ft[:, 1:] * t2,
                               info.contact_forces, atol=1e-12)
    with pytest.raises(SimulationError, match="non-finite"):
        plant.step(x, [np.nan, 0, 0, 0, 0, 0], k=7)
    with pytest.raises(ValueError, match="friction"):
        MujocoPlant(GEOMETRY, Vehicle(), CEILING, ContactParams(), DT, friction="min")
    with pytest.raises(ValueError, match="implicitness"):
        MujocoPlant(GEOMETRY, Vehicle(), CEILING, COMPLIANT, DT, implicitness=0.0)


def test_a_polygon_turned_to_the_body_axes_slides_like_mujocos_ellipse():
    """Closed loop, the corpus slide along x_B on MuJoCo's soft board (isotropic mu = 0.06). The
    compiled plant's 8-direction polygon from the rolling directions (+-60 deg on two wheels)
    leans the friction to a vertex 15 deg off the slide: a lateral FT force and a yaw rate MuJoCo
    does not have. Turned by ``body_axis_offsets`` it slides as MuJoCo does."""
    from symslide.friction import sliding_samples
    from symslide.loop.python import simulate
    from symslide.sim.contact import body_axis_offsets
    from symslide.sim.mujoco_peer import corpus_scenario
    from symslide.sim.scenario import scenario_from_dict

    def slide(plant: str, offsets=None):
        raw = corpus_scenario(1)
        raw["scenario"]["duration"] = 7.0
        raw["sensors"]["pressure_noise"] = 0.0
        if offsets is not None:
            raw["contact"]["polygon_offset_deg"] = list(offsets)
        log = simulate(scenario_from_dict(raw), plant=plant).log
        m = sliding_samples(log)
        assert m.sum() > 100
        return np.sqrt(np.mean(log["ft_fy"][m] ** 2)), np.mean(np.abs(log["omega_z"][m])), np.mean(log["ft_fx"][m])

    offsets = body_axis_offsets(three_wheel().rolling_directions)
    lateral_mj, yaw_mj, push_mj = slide("mujoco")
    lateral_0, yaw_0, _ = slide("compiled")
    lateral_b, yaw_b, push_b = slide("compiled", offsets)
    assert lateral_mj < 1e-3 and yaw_mj < 1e-4
    assert lateral_0 > 0.02 and yaw_0 > 1e-3
    assert lateral_b < 0.01 and yaw_b < 3e-4
    assert push_b == pytest.approx(push_mj, rel=0.01)
