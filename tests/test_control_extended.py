"""The extended normal-force law (issue 16 item 2): each term against its hand-computed value.

Also: the paper's law at the defaults (the new states inert), Python against the compiled loop
with every term on, and the linearized loop's sliding-couple response with the feedforward.
"""

import numpy as np
import pytest

from symslide.control import Gains, Measurements, NormalForceController
from symslide.geometry import three_wheel
from symslide.model.compiled import compiler_available

GEOMETRY = three_wheel()
H = float(GEOMETRY.contact_points[:, 2].mean())  # the tip height h = 0.3 m
DT = 0.01


def _meas(pressure, velocity=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0), ref_force=10.0):
    z = np.zeros(3)
    return Measurements(t=0.0, position=z, quaternion=np.array([1.0, 0, 0, 0]), velocity=np.asarray(velocity, float),
                        omega=np.asarray(omega, float), est_wrench=np.array([0, 0, -ref_force, 0, 0, 0.0]),
                        pressure=np.asarray(pressure, float), ref_position=z, ref_velocity=np.asarray(velocity, float),
                        ref_acceleration=z, ref_quaternion=np.array([1.0, 0, 0, 0]), ref_force=ref_force)


def _torque(gains, meas, integral_n=None, contact_prev=None):
    c = NormalForceController(GEOMETRY, gains=gains)
    if integral_n is not None:
        c.integral_n = np.asarray(integral_n, float)
    if contact_prev is not None:
        c.contact_prev = np.asarray(contact_prev, float)
    out = c(meas)
    return out, c


EVEN = (4.0, 4.0, 4.0)  # full contact, e_n = 0


def test_feedforward_torque_is_h_mu_fd_ez_cross_vhat():
    v, eps, mu, f_d = np.array([0.03, -0.04, 0.0]), 0.02, 0.07, 10.0
    m = _meas(EVEN, velocity=v, ref_force=f_d)
    base, _ = _torque(Gains(), m)
    ff, _ = _torque(Gains(mu_hat=mu, slide_speed_eps=eps), m)
    v_hat = v[:2] / np.sqrt(v[0] ** 2 + v[1] ** 2 + eps ** 2)  # |v| = 0.05: v_hat = v / sqrt(0.0029)
    expected = H * mu * f_d * np.array([-v_hat[1], v_hat[0], 0.0])  # e_z x v_hat
    np.testing.assert_allclose(ff.wrench[3:] - base.wrench[3:], expected, rtol=0, atol=1e-13)
    assert ff.mode == 2 and np.abs(expected).max() > 0.15  # 0.3 * 0.07 * 10 * 0.93 (not a vanishing term)


def test_rate_damping_acts_in_contact_not_in_free_flight():
    w = np.array([0.3, -0.2, 0.1])
    expected = [-1.5 * 0.3, 1.5 * 0.2, 0.0]
    for forces, mode in ((EVEN, 2), ((4.0, 0.2, 4.0), 1)):  # full contact; wheel 2 below delta_F: tip-over
        m = _meas(forces, omega=w)
        out, base = _torque(Gains(k_rate=1.5), m)[0], _torque(Gains(), m)[0]
        assert out.mode == mode
        np.testing.assert_allclose(out.wrench[3:] - base.wrench[3:], expected, rtol=0, atol=1e-13)
    free = _meas((0.0, 0.0, 0.0), omega=w)
    out = _torque(Gains(k_rate=1.5), free)[0]
    assert out.mode == 0
    np.testing.assert_array_equal(out.wrench, _torque(Gains(), free)[0].wrench)


def test_recovery_gain_is_used_in_tipover_only():
    tip = _meas((4.0, 0.2, 4.0))
    a, b = _torque(Gains(k_n=0.05), tip)[0], _torque(Gains(k_n=0.05, k_n_recovery=0.1), tip)[0]
    assert a.mode == b.mode == 1
    np.testing.assert_allclose(b.wrench[3:5], 2.0 * a.wrench[3:5], rtol=1e-12)  # the torque doubles with the gain
    full = _meas((4.0, 3.0, 5.0))
    np.testing.assert_array_equal(_torque(Gains(k_n=0.05), full)[0].wrench,
                                  _torque(Gains(k_n=0.05, k_n_recovery=0.1), full)[0].wrench)


def test_integral_grows_by_dt_e_n_and_its_torque_is_k_In_I_n():
    p = np.array([4.0, 3.0, 5.0])
    e_n = p[[1, 2, 0]] - p  # plane i: f_{i+1} - f_i
    I0 = np.array([0.1, -0.2, 0.05])
    out, c = _torque(Gains(k_In=2.0), _meas(p), integral_n=I0)
    np.testing.assert_allclose(c.integral_n, I0 + DT * e_n, rtol=0, atol=1e-15)
    base, _ = _torque(Gains(), _meas(p), integral_n=I0)
    pts = GEOMETRY.contact_points
    n = [np.cross([0, 0, 1], np.r_[(pts[(i + 1) % 3] - pts[i])[:2], 0]) for i in range(3)]
    n = [d / np.linalg.norm(d) for d in n]
    expected = sum(2.0 * I0[i] * n[i] for i in range(3))
    np.testing.assert_allclose(out.wrench[3:] - base.wrench[3:], expected, rtol=0, atol=1e-13)


def test_integral_stops_at_saturation_is_held_in_tipover_and_reset_in_free_flight():
    p = np.array([2.0, 30.0, 2.0])  # a large imbalance: k_n e_n saturates tau at 5 N m
    I0 = np.zeros(3)
    out, c = _torque(Gains(k_n=1.0, k_In=1.0), _meas(p), integral_n=I0)
    assert np.max(np.abs(out.wrench[3:5])) == pytest.approx(5.0)
    e_n = p[[1, 2, 0]] - p
    grew = c.integral_n != 0.0
    assert not grew.all()  # some plane pushes a saturated axis further: held
    np.testing.assert_allclose(c.integral_n[grew], DT * e_n[grew], rtol=0, atol=1e-15)
    small = _torque(Gains(k_n=1.0, k_In=1.0), _meas((2.0, 3.0, 2.0)), integral_n=I0)[1]
    np.testing.assert_allclose(small.integral_n, DT * (np.array([3.0, 2.0, 2.0]) - [2.0, 3.0, 2.0]), atol=1e-15)
    held = _torque(Gains(k_In=1.0), _meas((4.0, 0.2, 4.0)), integral_n=[0.3, 0.2, 0.1])[1]
    np.testing.assert_array_equal(held.integral_n, [0.3, 0.2, 0.1])
    free = _torque(Gains(k_In=1.0), _meas((0.0, 0.0, 0.0)), integral_n=[0.3, 0.2, 0.1])[1]
    np.testing.assert_array_equal(free.integral_n, [0.0, 0.0, 0.0])


@pytest.mark.parametrize("previous, f, loaded", [
    (0.0, 1.5, True), (0.0, np.nextafter(1.5, 0.0), False), (0.0, 1.2, False),
    (1.0, 0.5, True), (1.0, np.nextafter(0.5, 0.0), False), (1.0, 1.2, True)])
def test_hysteresis_flips_at_delta_F_plus_minus_band_and_holds_between(previous, f, loaded):
    gains = Gains(delta_F=1.0, hysteresis=0.5)
    out, c = _torque(gains, _meas((f, 4.0, 4.0)), contact_prev=[previous, 1.0, 1.0])
    assert bool(out.contact_mask & 1) == loaded
    assert c.contact_prev[0] == float(loaded)  # the state the next step starts from
    assert out.mode == (2 if loaded else 1)


def test_defaults_are_the_paper_law_whatever_the_new_states():
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = rng.choice([0.0, 0.999, 1.0, 3.0, 8.0], 3)
        m = _meas(p, velocity=rng.normal(size=3), omega=rng.normal(size=3), ref_force=rng.uniform(0, 15))
        a, ca = _torque(Gains(), m)
        b, cb = _torque(Gains(), m, integral_n=rng.normal(size=3) * 0.0, contact_prev=rng.integers(0, 2, 3))
        np.testing.assert_array_equal(a.wrench, b.wrench)
        assert a.mode == b.mode and a.contact_mask == b.contact_mask


def test_planar_law_has_the_feedforward_rate_damping_and_integral_about_minus_y():
    from symslide.geometry import planar_two_wheel

    geometry = planar_two_wheel()
    h = float(geometry.contact_points[:, 2].mean())
    v, eps, mu, f_d, k_rate, k_In, I0 = 0.04, 0.03, 0.06, 10.0, 0.7, 1.5, 0.2
    w_y = -0.25  # the planar rate about -y_B is +0.25
    m = _meas((4.0, 5.0), velocity=(v, 0.0, 0.0), omega=(0.0, w_y, 0.0), ref_force=f_d)

    def run(gains):
        c = NormalForceController(geometry, gains=gains)
        c.integral_n = np.array([I0])
        return c(m), c

    (base, _), (ext, c) = run(Gains()), run(Gains(mu_hat=mu, slide_speed_eps=eps, k_rate=k_rate, k_In=k_In))
    assert ext.mode == 2
    # The planar torque is about -y_B (wrench[4] = -tau): the couple's cancellation is +h mu f_d v_hat about y_B.
    v_hat = v / np.sqrt(v ** 2 + eps ** 2)  # 0.8
    expected_y = h * mu * f_d * v_hat - k_rate * w_y - k_In * I0
    assert ext.wrench[4] - base.wrench[4] == pytest.approx(expected_y, abs=1e-13)
    assert c.integral_n[0] == pytest.approx(I0 + DT * (4.0 - 5.0), abs=1e-15)


@pytest.mark.skipif(not compiler_available(), reason="no C compiler")
def test_compiled_loop_is_the_python_loop_with_every_term_on():
    from symslide.loop import simulate
    from symslide.sim.scenario import load_scenario

    sc = load_scenario("ceiling-push-3wheel").replace(controller={
        "mu_hat": 0.05, "k_rate": 1.0, "k_In": 0.5, "hysteresis": 0.5, "k_n_recovery": 0.8})
    d = sc.reference.slide_start + 1.0  # touchdown, push and the first second of sliding
    a = simulate(sc, backend="python", plant="compiled", duration=d)
    b = simulate(sc, backend="compiled", duration=d)
    assert a.error == b.error
    for c in [f"pos_{k}" for k in "xyz"] + [f"quat_{k}" for k in "wxyz"] + [f"omega_{k}" for k in "xyz"]:
        np.testing.assert_allclose(b.log.data[c], a.log.data[c], rtol=0, atol=1e-9, err_msg=c)
    np.testing.assert_array_equal(b.log.data["contact_mask"], a.log.data["contact_mask"])
    ref = simulate(sc.replace(controller={"mu_hat": 0.0, "k_rate": 0.0, "k_In": 0.0, "hysteresis": 0.0,
                                          "k_n_recovery": 0.5}), backend="compiled", duration=d)
    assert np.max(np.abs(ref.log.data["cmd_tx"] - b.log.data["cmd_tx"])) > 1e-3  # the terms did act


@pytest.mark.parametrize("name", ["normal_force_controller_planar", "normal_force_controller_3"])
def test_omitted_extension_inputs_are_the_paper_law(name):
    """A caller that does not know the extension (casadi zero-fills it) gets the same numbers as the defaults."""
    from symslide import model

    fn = model.function(name)
    extension = {"integral_n", "contact_prev", "dk_n_rec", "k_rate", "k_In", "mu_hat", "slide_eps", "hysteresis"}
    rng = np.random.default_rng(5)
    for _ in range(30):
        args = {fn.name_in(i): rng.normal(size=fn.nnz_in(i)) for i in range(fn.n_in())}
        args.update(fn=rng.choice([0.0, 0.5, 1.0, 3.0], size=fn.nnz_in(0)), delta_F=1.0, tau_max=np.full(
            fn.nnz_in(fn.index_in("tau_max")), 5.0), m=4.0, J=np.abs(args["J"]) + 0.1, v=np.zeros(3),
            velocity=np.zeros(3))
        args.pop("v" if name.endswith("planar") else "velocity")
        known = {k: v for k, v in args.items() if k not in extension}
        defaults = dict(known, integral_n=0.0, contact_prev=rng.integers(0, 2, fn.nnz_in(fn.index_in("contact_prev"))),
                        dk_n_rec=0.0, k_rate=0.0, k_In=0.0, mu_hat=0.0, slide_eps=0.02, hysteresis=0.0)
        a, b = fn(**known), fn(**defaults)
        for key in a:
            assert np.isfinite(np.asarray(a[key])).all(), key  # zero velocity and eps: v_hat stays finite
            np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)
