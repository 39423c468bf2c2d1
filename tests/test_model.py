"""The derived model: three evaluations agree, and the equations have the properties physics demands."""

import numpy as np
import pytest
import sympy as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from symslide import model
from symslide.geometry import four_wheel, planar_two_wheel, three_wheel
from symslide.symbolic.rigid_body import PLANAR_SELECTION, planar_rigid_body, spatial_rigid_body

PROGRAMS = [
    ("force_angle", "edge_measure"), ("planar", "rigid_body_planar"), ("planar", "wheel_contact_planar"),
    ("planar", "normal_forces_planar"), ("spatial", "rigid_body_spatial"), ("spatial", "kinematics_spatial"),
    ("spatial", "wheel_contact_spatial"), ("spatial", "normal_forces_3"), ("spatial", "normal_forces_4"),
    ("spatial", "normal_forces_2"), ("control", "normal_force_controller_planar"),
    ("control", "impedance_controller_planar"), ("control", "normal_force_controller_3"),
    ("control", "normal_force_controller_4"), ("control", "impedance_controller_spatial"),
]


def _random_inputs(program, rng):
    values = {}
    for name, syms in program.inputs:
        v = rng.uniform(-2, 2, len(syms))
        if name in ("m", "g", "rho") or all(s.is_positive for s in syms):
            v = rng.uniform(0.2, 3, len(syms))
        if name in ("quat", "ref_quat"):
            v /= np.linalg.norm(v)
        values[name] = v
    return values


@pytest.mark.parametrize("derivation, name", PROGRAMS)
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1))
def test_sympy_casadi_numpy_agree(derivations, derivation, name, seed):
    program = next(p for p in derivations[derivation].programs if p.name == name)
    inputs = _random_inputs(program, np.random.default_rng(seed))
    exact = program.evaluate(inputs)
    ca_out = model.function(name)(*[inputs[n] for n, _ in program.inputs])
    ca_out = ca_out if isinstance(ca_out, tuple) else (ca_out,)
    np_out = getattr(model.numpy_module(derivation), name)(*[inputs[n] for n, _ in program.inputs])
    np_out = np_out if isinstance(np_out, tuple) else (np_out,)
    for (out_name, _), ref, via_ca, via_np in zip(program.outputs, exact.values(), ca_out, np_out):
        ref = np.array(ref.tolist(), dtype=float)
        np.testing.assert_allclose(np.asarray(via_ca).reshape(ref.shape), ref, rtol=1e-12, atol=1e-12,
                                   err_msg=f"{name}.{out_name} casadi")
        np.testing.assert_allclose(np.asarray(via_np).reshape(ref.shape), ref, rtol=1e-12, atol=1e-12,
                                   err_msg=f"{name}.{out_name} numpy")


def test_mass_matrix_is_symmetric_positive_definite_and_coriolis_does_no_work():
    rb = spatial_rigid_body()
    assert (rb.M - rb.M.T).applyfunc(sp.simplify) == sp.zeros(6, 6)
    assert sp.simplify((rb.nu.T * rb.Cv)[0]) == 0
    rng = np.random.default_rng(1)
    f = model.function("rigid_body_spatial")
    for _ in range(20):
        J = np.diag(rng.uniform(0.05, 0.2, 3))
        M, Cv, _ = f(rng.normal(size=6), [1, 0, 0, 0], 4.04, [J[0, 0], J[1, 1], J[2, 2], 0, 0, 0],
                     rng.normal(scale=0.05, size=3), 9.81)
        assert np.all(np.linalg.eigvalsh(np.asarray(M)) > 0)


def test_gravity_term_is_the_papers_g_B():
    f = model.function("rigid_body_spatial")
    _, _, G = f(np.zeros(6), [1, 0, 0, 0], 4.04, [0.0784, 0.0818, 0.1534, 0, 0, 0], np.zeros(3), 9.81)
    np.testing.assert_allclose(np.asarray(G).ravel(), [0, 0, 4.04 * 9.81, 0, 0, 0])
    # Upside down (z_B = -z_W): gravity acts along +z_B.
    _, _, G = f(np.zeros(6), [0, 1, 0, 0], 1.0, [1, 1, 1, 0, 0, 0], [0.1, 0, 0], 10.0)
    np.testing.assert_allclose(np.asarray(G).ravel(), [0, 0, -10, 0, 1.0, 0], atol=1e-14)


def test_planar_model_is_the_spatial_model_restricted_exactly():
    spatial, planar = spatial_rigid_body(), planar_rigid_body()
    S = PLANAR_SELECTION
    vx, vz, w = planar.nu
    theta = planar.attitude[0]
    sub = {**dict(zip(spatial.nu, S * planar.nu)),
           sp.Symbol("r_c_y", real=True): 0, sp.Symbol("J_xy", real=True): 0, sp.Symbol("J_yz", real=True): 0,
           sp.Symbol("J_xz", real=True): 0}
    q = spatial.attitude
    # The quaternion of a rotation by theta about -y.
    sub.update({q[0]: sp.cos(theta / 2), q[1]: 0, q[2]: -sp.sin(theta / 2), q[3]: 0})
    Cv6 = spatial.Cv.xreplace(sub).applyfunc(sp.simplify)
    g6 = spatial.g.xreplace(sub).applyfunc(lambda e: sp.simplify(sp.expand_trig(e)))
    # Out-of-plane rows vanish: the plane is invariant.
    for row in (1, 3, 5):
        assert Cv6[row] == 0 and g6[row] == 0
    for a, b in [(S.T * Cv6, planar.Cv), (S.T * g6, planar.g), (S.T * spatial.M.xreplace(sub) * S, planar.M)]:
        diff = (_plain(a) - _plain(b)).applyfunc(lambda e: sp.simplify(sp.expand_trig(e)))
        assert diff == sp.zeros(*diff.shape)


def _plain(expr):
    """The same expression with assumption-free symbols, so models built separately compare."""
    return expr.xreplace({s: sp.Symbol(s.name) for s in expr.free_symbols})


def _step_pose(p, quat, nu, dt):
    kin = model.function("kinematics_spatial")
    p_dot, q_dot, _ = kin(quat, nu)
    q = np.asarray(quat) + dt * np.asarray(q_dot).ravel()
    return np.asarray(p) + dt * np.asarray(p_dot).ravel(), q / np.linalg.norm(q)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_gap_rate_equals_normal_jacobian_times_twist(seed):
    rng = np.random.default_rng(seed)
    f = model.function("wheel_contact_spatial")
    p, quat, nu = rng.normal(size=3), rng.normal(size=4), rng.normal(size=6)
    quat /= np.linalg.norm(quat)
    c, r, s, n = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    out = f(p, quat, c, 0.02, r, s, n)
    gap, normal, point, t1, t2, J_n, J_t = (np.asarray(o) for o in out)
    dt = 1e-6
    pf, qf = _step_pose(p, quat, nu, dt)
    pb, qb = _step_pose(p, quat, nu, -dt)
    rate = (float(f(pf, qf, c, 0.02, r, s, n)[0]) - float(f(pb, qb, c, 0.02, r, s, n)[0])) / (2 * dt)
    np.testing.assert_allclose(float(J_n.ravel() @ nu), rate, rtol=1e-5, atol=1e-7)
    frame = np.column_stack([normal.ravel(), t1.ravel(), t2.ravel()])
    np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame) > 0


def test_planar_sign_convention_restoring_torque():
    """DESIGN.md: tau_1 = k_n e_n with e_n = f_n1 - f_n2 restores full contact."""
    ee = planar_two_wheel()
    pts = ee.contact_points[:, [0, 2]].ravel()
    f = model.function("normal_forces_planar")
    f_n, _ = f(pts, [0, 10.0, 0])
    np.testing.assert_allclose(np.asarray(f_n).ravel(), [5, 5])
    # Wheel 2 lighter (e_n > 0): a positive tau = k_n e_n must load wheel 2 and unload wheel 1.
    f_n, _ = f(pts, [0, 10.0, 0.4])
    f_n = np.asarray(f_n).ravel()
    assert f_n[0] < 5 < f_n[1]
    np.testing.assert_allclose(f_n[0] - f_n[1], -0.4 / ee.wheel_distance)
    # Kinematically: a positive planar angle brings wheel 2 toward the surface above.
    contact = model.function("wheel_contact_planar")
    wheel2 = ee.wheel_centres[1, [0, 2]]
    gaps = [float(contact([0, 0, th], wheel2, 0.02, [0, 0.4], [0, -1])[0]) for th in (0.0, 0.05)]
    assert gaps[1] < gaps[0]


@pytest.mark.parametrize("ee", [three_wheel(), four_wheel(), planar_two_wheel()], ids=["3", "4", "2"])
def test_static_normal_forces_balance_the_wrench(ee):
    from symslide.stability import static_normal_forces

    rng = np.random.default_rng(2)
    f_r = np.column_stack([rng.normal(size=50), rng.normal(size=50) * (ee.n_wheels > 2), rng.uniform(5, 20, 50)])
    m_r = rng.normal(scale=0.2, size=(50, 3)) * ([1 if ee.n_wheels > 2 else 0, 1, 0])
    fn = static_normal_forces(ee, f_r, m_r)
    np.testing.assert_allclose(fn.sum(axis=1), f_r[:, 2], rtol=1e-12)
    # Moment balance about the CoM in x and y: normals -f_i z_B at the contact points, the
    # tangential resultant -f_lat at their centroid.
    p = ee.contact_points
    normals = -fn[:, :, None] * np.array([0, 0, 1.0])
    tangential = -np.column_stack([f_r[:, :2], np.zeros(50)])
    moment = np.cross(p[None], normals).sum(axis=1) + np.cross(p.mean(axis=0), tangential)
    np.testing.assert_allclose((moment + m_r)[:, :2], 0, atol=1e-10)
    if ee.n_wheels == 3:
        np.testing.assert_allclose(static_normal_forces(ee, [0, 0, 9.0], [0, 0, 0]), [[3, 3, 3]])


def test_four_wheel_distribution_is_the_equal_compliance_solution():
    from symslide.stability import static_normal_forces

    ee = four_wheel()
    p = ee.contact_points
    rng = np.random.default_rng(3)
    for _ in range(10):
        f_r, m_r = np.array([0, 0, rng.uniform(5, 20)]), np.append(rng.normal(scale=0.3, size=2), 0)
        # Equal springs under a rigid tip: f_i = k (z0 + a y_i - b x_i) (small rotations), then
        # the three balance equations fix (z0, a, b).
        A = np.column_stack([np.ones(4), p[:, 1], -p[:, 0]])
        rows = np.vstack([-np.ones(4), -p[:, 1], p[:, 0]])  # F_z, M_x, M_y per unit normal force
        coef = np.linalg.solve(rows @ A, -np.array([f_r[2], m_r[0], m_r[1]]))
        np.testing.assert_allclose(static_normal_forces(ee, f_r, m_r)[0], A @ coef, rtol=1e-10)
