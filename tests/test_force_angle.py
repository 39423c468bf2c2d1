"""Force-angle measure: analytic answers, invariances, the equivalent couple, and the contract."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from symslide import model
from symslide.geometry import EndEffector, four_wheel, planar_two_wheel, support_edges, three_wheel
from symslide.stability import force_angle

LAYOUTS = {"planar": planar_two_wheel(), "3-wheel": three_wheel(), "4-wheel": four_wheel()}


def _edge_normals(ee):
    """Unit outward normals (in the tip plane) of each support edge, or of each planar wheel."""
    start, end = support_edges(ee.contact_points)
    a = end - start
    out = np.cross(a, [0.0, 0.0, 1.0])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


@pytest.mark.parametrize("name", LAYOUTS)
def test_contract_shapes(name):
    ee = LAYOUTS[name]
    T, E = 7, max(ee.n_wheels, 2)
    fa = force_angle(ee.contact_points, np.random.default_rng(0).normal(size=(T, 3)), np.zeros((T, 3)))
    assert fa.alpha.shape == (T,) and fa.theta.shape == (T, E) and fa.critical_edge.shape == (T,)
    np.testing.assert_array_equal(fa.alpha, fa.measure[np.arange(T), fa.critical_edge])
    single = force_angle(ee.contact_points, [0, 0, 10.0], [0, 0, 0])
    assert single.alpha.shape == (1,)


@pytest.mark.parametrize("name", LAYOUTS)
def test_pure_push_gives_equal_angles(name):
    ee = LAYOUTS[name]
    fa = force_angle(ee.contact_points, [0, 0, 15.0], [0, 0, 0])
    expected = np.arctan(ee.edge_distances() / ee.tip_height)
    np.testing.assert_allclose(fa.theta[0], expected, rtol=1e-13)
    assert np.ptp(fa.theta[0]) < 1e-14
    # alpha = theta ||d|| ||f*||, with ||d|| = ||l|| sin(theta) for a push along z_B.
    axis_length = np.hypot(ee.edge_distances()[0], ee.tip_height)
    np.testing.assert_allclose(fa.alpha[0], expected[0] * axis_length * np.sin(expected[0]) * 15.0, rtol=1e-12)


@pytest.mark.parametrize("name", LAYOUTS)
def test_lateral_force_crosses_zero_at_edge_distance_over_h(name):
    ee = LAYOUTS[name]
    f_z = 12.0
    for k, normal in enumerate(_edge_normals(ee)):
        critical = f_z * ee.edge_distances()[k] / ee.tip_height
        for scale, sign in [(1 - 1e-6, 1), (1 + 1e-6, -1)]:
            fa = force_angle(ee.contact_points, normal * critical * scale + [0, 0, f_z], [0, 0, 0])
            assert np.sign(fa.alpha[0]) == sign
            assert fa.critical_edge[0] == k
        exact = force_angle(ee.contact_points, normal * critical + [0, 0, f_z], [0, 0, 0])
        assert abs(exact.theta[0, k]) < 1e-12


def _inside(point, polygon):
    """Strictly inside a counter-clockwise convex polygon (2D)."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    cross = (b[:, 0] - a[:, 0]) * (point[1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (point[0] - a[:, 0])
    return bool(np.all(cross > 0)), float(np.min(np.abs(cross) / np.linalg.norm(b - a, axis=1)))


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(3, 6),
    r_d=st.floats(0.03, 0.3), h=st.floats(0.05, 0.6),
    jitter=st.lists(st.floats(-0.4, 0.4), min_size=6, max_size=6),
    f_lat=st.tuples(st.floats(-30, 30), st.floats(-30, 30)), f_z=st.floats(1, 40),
)
def test_alpha_sign_is_the_line_of_action_inside_the_support(n, r_d, h, jitter, f_lat, f_z):
    # With no moment, f* lies in the plane of the CoM and an axis exactly when the line of action
    # of f_r through the CoM meets that axis: alpha > 0 iff it hits the tip plane inside.
    angles = np.sort((np.arange(n) + np.array(jitter[:n])) * 360.0 / n)
    ee = EndEffector(r_d, h, tuple(angles))
    hit = h * np.array(f_lat) / f_z
    inside, margin = _inside(hit, ee.contact_points[:, :2])
    assume(margin > 1e-6 * r_d)
    fa = force_angle(ee.contact_points, [f_lat[0], f_lat[1], f_z], [0, 0, 0])
    assert (fa.alpha[0] > 0) == inside


@settings(max_examples=100, deadline=None)
@given(m=st.floats(-5, 5), f=st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(2, 20)),
       layout=st.sampled_from(list(LAYOUTS)))
def test_pure_moment_about_an_edge_equals_its_equivalent_couple(m, f, layout):
    ee = LAYOUTS[layout]
    start, end = support_edges(ee.contact_points)
    fn = model.numpy_module("force_angle").edge_measure
    for q0, q1 in zip(start, end):
        a_hat = (q1 - q0) / np.linalg.norm(q1 - q0)
        moment = m * a_hat
        out = dict(zip(["theta", "sigma", "d_norm", "f_star_norm", "measure", "theta_paper", "l", "f_star", "f_m"],
                       fn(q0, q1, np.array(f), moment)))
        axis = out["l"]
        # The couple: -f_m through the foot of l on the axis, +f_m through the CoM, has moment m.
        np.testing.assert_allclose(np.cross(-axis, out["f_m"]), moment, atol=1e-12)
        # Replacing the moment by the couple's member at the CoM leaves the measure unchanged.
        replaced = fn(q0, q1, np.array(f) + out["f_m"], np.zeros(3))
        np.testing.assert_allclose(replaced[4], out["measure"], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(replaced[0], out["theta"], rtol=1e-10, atol=1e-12)


def test_moment_about_an_edge_tips_toward_it():
    ee = three_wheel()
    start, end = support_edges(ee.contact_points)
    a_hat = (end[0] - start[0]) / np.linalg.norm(end[0] - start[0])
    push = np.array([0, 0, 10.0])
    base = force_angle(ee.contact_points, push, [0, 0, 0]).theta[0, 0]
    # A moment along -a_i rotates the far wheel away from the surface about axis i (tipping
    # about it, the angle shrinks); along +a_i it presses the far wheel and unloads the axis.
    toward = force_angle(ee.contact_points, push, -0.5 * a_hat).theta[0, 0]
    away = force_angle(ee.contact_points, push, 0.5 * a_hat).theta[0, 0]
    assert toward < base < away


@settings(max_examples=60, deadline=None)
@given(layout=st.sampled_from(list(LAYOUTS)), shift=st.integers(0, 3), yaw=st.floats(-np.pi, np.pi),
       f=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 30)),
       m=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)))
def test_relabelling_and_rotating_the_layout_leave_alpha_unchanged(layout, shift, yaw, f, m):
    ee = LAYOUTS[layout]
    points = ee.contact_points
    ref = force_angle(points, f, m).alpha[0]
    relabelled = np.roll(points, shift, axis=0)
    np.testing.assert_allclose(force_angle(relabelled, f, m).alpha[0], ref, rtol=1e-12, atol=1e-12)
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    rotated = force_angle(points @ Rz.T, Rz @ np.array(f), Rz @ np.array(m)).alpha[0]
    np.testing.assert_allclose(rotated, ref, rtol=1e-10, atol=1e-12)


def test_planar_tip_over_about_each_wheel():
    ee = planar_two_wheel()
    # A lateral force toward wheel 2 (+x) tips the planar system about wheel 2 (axis index 1).
    critical = 10.0 * ee.wheel_distance / ee.tip_height
    fa = force_angle(ee.contact_points, [[1.001 * critical, 0, 10], [-1.001 * critical, 0, 10]], [0, 0, 0])
    np.testing.assert_array_equal(fa.critical_edge, [1, 0])
    assert np.all(fa.alpha < 0)


def test_zero_resultant_is_finite_and_zero():
    fa = force_angle(three_wheel().contact_points, [0, 0, 0], [0, 0, 0])
    assert np.all(np.isfinite(fa.theta)) and fa.alpha[0] == 0.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=12, max_size=12))
def test_paper_angle_equals_the_atan2_form(values):
    q0, q1, f, m = (np.array(values[i:i + 3]) for i in range(0, 12, 3))
    assume(np.linalg.norm(q1 - q0) > 1e-2 and np.linalg.norm(np.cross(q1 - q0, q1)) > 1e-2)
    out = model.numpy_module("force_angle").edge_measure(q0, q1, f, m)
    theta, theta_paper = out[0], out[5]
    assume(0.05 < abs(theta) < np.pi - 0.05)
    np.testing.assert_allclose(theta, theta_paper, rtol=1e-9)


@pytest.mark.parametrize("magnitude", [1e-170, 1e-155, 1e-300, 0.0])
def test_tiny_resultants_give_a_finite_zero_measure(magnitude):
    fa = force_angle(three_wheel().contact_points, [0, 0, magnitude], [0, 0, 0])
    assert np.all(np.isfinite(fa.theta)) and abs(fa.alpha[0]) < 1e-100


def test_flag_intervals_are_runs_of_true():
    from symslide.stability import flag_intervals

    t = np.arange(8) * 0.1
    flag = np.array([0, 1, 1, 0, 0, 1, 0, 1], bool)
    assert flag_intervals(t, flag) == [[t[1], t[2]], [t[5], t[5]], [t[7], t[7]]]
    assert flag_intervals(t, np.zeros(8, bool)) == []
