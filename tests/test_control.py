"""Control laws against the paper's equations, the restoring sign, saturation and bad inputs."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from symslide import model
from symslide.control import Gains, ImpedanceController, Measurements, NormalForceController
from symslide.control.laws import planar_quaternion
from symslide.geometry import EndEffector, four_wheel, planar_two_wheel, three_wheel
from symslide.sim.plant import Vehicle

G = Gains()
V = Vehicle()
UP = np.array([1.0, 0, 0, 0])


def _meas(fn, position=(0, 0, 1.7), quat=UP, velocity=(0, 0, 0), omega=(0, 0, 0), est_fz=-10.0,
          ref_position=(0, 0, 1.7), ref_velocity=(0, 0, 0), ref_acceleration=(0, 0, 0), ref_quat=UP, ref_force=10.0):
    return Measurements(t=0.0, position=np.array(position, float), quaternion=np.array(quat, float),
                        velocity=np.array(velocity, float), omega=np.array(omega, float),
                        est_wrench=np.array([0, 0, est_fz, 0, 0, 0], float), pressure=np.array(fn, float),
                        ref_position=np.array(ref_position, float), ref_velocity=np.array(ref_velocity, float),
                        ref_acceleration=np.array(ref_acceleration, float), ref_quaternion=np.array(ref_quat, float),
                        ref_force=ref_force)


def test_planar_law_is_the_papers_equations_in_full_contact():
    ctrl = NormalForceController(planar_two_wheel(), V, G)
    ctrl.integral = 0.3
    m = _meas([6.0, 4.0], position=(0.02, 0, 1.7), velocity=(0.1, 0, 0), est_fz=-11.0, ref_acceleration=(0.5, 0, 0))
    out = ctrl(m)
    e_p, e_d, e_f = 0.02, 0.1, 11.0 - 10.0
    f_x = V.mass * 0.5 - G.k_p[0] * e_p - G.k_d[0] * e_d  # eq. motion
    f_z = 10.0 - G.k_f * e_f - G.k_I * 0.3  # eq. force
    tau = G.k_n * (6.0 - 4.0)  # eq. torque, about -y_B
    np.testing.assert_allclose(out.wrench, [f_x, 0, f_z + V.mass * V.gravity, 0, -tau, 0], atol=1e-12)
    assert out.mode == 2 and out.info["beta"] == 0 and out.contact_mask == 3
    np.testing.assert_allclose(ctrl.integral, 0.3 + 0.01 * e_f)


@pytest.mark.parametrize("fn, beta, mode",
                         [([0.2, 0.3], -2, 0), ([3.0, 0.5], -1, 1), ([0.5, 3.0], 1, 1), ([3, 3], 0, 2)])
def test_planar_contact_conditions_follow_the_table(fn, beta, mode):
    out = NormalForceController(planar_two_wheel(), V, G)(_meas(fn))
    assert out.info["beta"] == beta and out.mode == mode


def test_recovery_mode_holds_the_sliding_references_at_zero():
    ctrl = NormalForceController(planar_two_wheel(), V, G)
    out = ctrl(_meas([3.0, 0.2], position=(0.05, 0, 1.7), velocity=(0.2, 0, 0), ref_acceleration=(2.0, 0, 0)))
    # Only lateral damping: no position error, no feedforward acceleration.
    np.testing.assert_allclose(out.wrench[0], -G.k_d[0] * 0.2, atol=1e-12)


def test_free_flight_is_full_pose_control():
    ctrl = NormalForceController(three_wheel(), V, G)
    small = 0.05
    q = np.array([np.cos(small / 2), np.sin(small / 2), 0, 0])  # rolled about x
    out = ctrl(_meas([0, 0, 0], quat=q, position=(0, 0, 1.6), est_fz=0.0))
    assert out.mode == 0
    assert out.wrench[2] == pytest.approx(V.mass * V.gravity * np.cos(small) - G.k_p[2] * (-0.1) * np.cos(small)
                                          + 0.0, rel=1e-3)
    assert out.wrench[3] < 0  # attitude PD pulls the roll back


def test_three_wheel_torque_is_the_papers_sum_over_planes():
    ee = three_wheel()
    f1, f2, f3 = 2.0, 5.0, 3.5
    out = NormalForceController(ee, V, G)(_meas([f1, f2, f3]))
    p = ee.contact_points
    # The paper's planes: S_23 (e_n1 = f3 - f2), S_31 (e_n2 = f1 - f3), S_12 (e_n3 = f2 - f1), each
    # with its unit torque direction n_i normal to the side, in the tip plane.
    sides = [(1, 2, f3 - f2), (2, 0, f1 - f3), (0, 1, f2 - f1)]
    tau = np.zeros(3)
    for j, k, e in sides:
        d = p[k] - p[j]
        n = np.cross([0, 0, 1.0], d) / np.linalg.norm(d)
        tau += G.k_n * e * n
    np.testing.assert_allclose(out.wrench[3:5], tau[:2], atol=1e-12)
    np.testing.assert_allclose(out.info["e_n"], [f2 - f1, f3 - f2, f1 - f3])  # edge order 1-2, 2-3, 3-1


@pytest.mark.parametrize("ee", [three_wheel(), four_wheel(),
                                EndEffector(0.1, 0.3, (0.0, 72.0, 144.0, 216.0, 288.0))], ids=["3", "4", "5"])
def test_torque_restores_a_lifted_wheel(ee):
    ctrl = NormalForceController(ee, V, Gains(k_n=0.05))
    for lifted in range(ee.n_wheels):
        fn = np.full(ee.n_wheels, 4.0)
        fn[lifted] = 1.5
        tau = ctrl(_meas(fn)).wrench[3:]
        # The rotation along tau moves the light wheel toward the surface (+z_B)...
        assert np.cross(tau, ee.contact_points[lifted])[2] > 0
        # ...and, through the static contact model, loads it.
        f_n = model.function(f"normal_forces_{ee.n_wheels}")(ee.contact_points.ravel(), [0, 0, 10, *tau])[0]
        base = model.function(f"normal_forces_{ee.n_wheels}")(ee.contact_points.ravel(), [0, 0, 10, 0, 0, 0])[0]
        assert float(f_n[lifted]) > float(base[lifted])


def test_planar_restoring_sign_in_the_plant():
    """DESIGN.md: tau_1 = k_n e_n with e_n = f_n1 - f_n2 restores full contact."""
    from symslide.sim.contact import Surface
    from symslide.sim.plant import PlanarPlant

    plant = PlanarPlant(planar_two_wheel(), V, Surface((0, 0, 2.0), (0, 0, -1.0)))
    x = plant.resting_state()
    push = V.mass * V.gravity + 10.0
    e_n = []
    fn = plant.step(x, [0, push, 0.0], 0)[1].normal_forces
    for k in range(300):
        # Wheel 1 pressed harder (e_n > 0) by a disturbance torque, countered by k_n e_n.
        tau = 0.03 * (fn[0] - fn[1]) - 0.2
        x, info = plant.step(x, [0, push, tau], k)
        fn = info.normal_forces
        e_n.append(info.normal_forces[0] - info.normal_forces[1])
    # With the disturbance -0.2 N m alone e_n = +0.2 / r_d = 2.38 N; feedback shrinks it.
    assert 0 < e_n[-1] < 0.2 / 0.084
    np.testing.assert_allclose(e_n[-1], (0.2 / 0.084) / (1 + 0.03 / 0.084), rtol=1e-6)


@settings(max_examples=200, deadline=None)
@given(fn=st.lists(st.floats(-50, 200), min_size=3, max_size=3), tau_max=st.floats(0.1, 10),
       om=st.lists(st.floats(-20, 20), min_size=3, max_size=3), k_n=st.floats(0, 50))
def test_torque_saturation_always_holds(fn, tau_max, om, k_n):
    ctrl = NormalForceController(three_wheel(), V, Gains(k_n=k_n, tau_max=tau_max))
    out = ctrl(_meas(fn, omega=om))
    assert np.all(np.abs(out.wrench[3:]) <= tau_max + 1e-12)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("ee", [planar_two_wheel(), three_wheel()], ids=["planar", "3"])
def test_non_finite_pressure_gives_finite_saturated_command_and_fault(bad, ee):
    fn = np.full(ee.n_wheels, 4.0)
    fn[0] = bad
    out = NormalForceController(ee, V, G)(_meas(fn))
    assert out.fault and np.all(np.isfinite(out.wrench))
    assert np.all(np.abs(out.wrench[3:]) <= 5.0 + 1e-12)
    assert not NormalForceController(ee, V, G)(_meas(np.full(ee.n_wheels, 4.0))).fault


def test_impedance_baseline_uses_attitude_not_pressure():
    ctrl = ImpedanceController(three_wheel(), V, G)
    a = ctrl(_meas([0.0, 5.0, 5.0]))
    b = ctrl(_meas([5.0, 5.0, 5.0]))
    np.testing.assert_allclose(a.wrench, b.wrench)
    tilted = planar_quaternion(0.05)  # 0.05 rad about -y
    out = ImpedanceController(planar_two_wheel(), V, G)(_meas([5, 5], quat=tilted, ref_quat=UP))
    assert out.wrench[4] > 0  # torque about +y brings theta (about -y) back to zero


def test_generated_c_is_resolved_by_the_loop_not_by_control():
    # control does not import codegen (tests/test_layers.py): it names where generated-c is built.
    from symslide.control import make_controller
    from symslide.loop import make_controller as loop_make_controller

    with pytest.raises(ValueError, match="symslide.loop.make_controller"):
        make_controller("generated-c", planar_two_wheel())
    known = r"\['generated-c', 'impedance', 'normal-force'\]"
    with pytest.raises(ValueError, match=rf"unknown controller 'pid'; known: {known}"):
        loop_make_controller("pid", planar_two_wheel())
    assert loop_make_controller("impedance", planar_two_wheel()).name == "impedance"
