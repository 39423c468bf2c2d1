"""Simulator blocks: actuator lag, delay and saturation, injected uncertainty, sensors, momentum observer."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from symslide import model
from symslide.geometry import planar_two_wheel, three_wheel
from symslide.sim.contact import ContactParams
from symslide.sim.lowlevel import (
    ActuatorModel,
    DelayLine,
    FirstOrderLag,
    LowLevelSystem,
    WrenchUncertainty,
    ZeroOrderHold,
    all_axes,
    from_planar,
    gravity_compensation,
    planar_axes,
    to_planar,
)
from symslide.sim.plant import PlanarPlant, SpatialPlant, StepInfo, Vehicle
from symslide.sim.sensors import FTSensor, MomentumObserver, PressureSensors

DT = 1e-3
IDENTITY = np.array([1.0, 0, 0, 0])


def _quat_about_minus_y(theta):
    """The spatial attitude of the planar body angle theta (about -y)."""
    return np.array([np.cos(theta / 2), 0.0, -np.sin(theta / 2), 0.0])


# ---------------------------------------------------------------------------------------------
# Actuator: lag, delay, saturation.


def test_lag_step_response_is_the_exact_exponential_at_the_samples():
    T = np.array([0.005, 0.02, 0.05, 0.1, 0.3, 1.0])
    act = ActuatorModel(dt=DT, time_constant=T)
    out = np.array([act.step(np.ones(6)) for _ in range(400)])
    t = DT * np.arange(1, 401)[:, None]  # step k returns the value at the end of the step
    np.testing.assert_allclose(out, 1 - np.exp(-t / T), rtol=0, atol=1e-12)


def test_zero_time_constant_passes_through_and_the_lag_starts_where_reset_says():
    act = ActuatorModel(n_axes=3, time_constant=0.0)
    u = np.array([1.0, -2.0, 3.0])
    np.testing.assert_array_equal(act.step(u), u)
    lag = FirstOrderLag(2, DT, 0.05)
    lag.reset(initial=[4.0, -4.0])
    np.testing.assert_allclose(lag.step([4.0, -4.0]), [4.0, -4.0], atol=1e-15)


def test_delay_shifts_by_exactly_k_steps():
    u = np.random.default_rng(1).normal(size=(50, 6))
    for k in (0, 1, 3, 7):
        act = ActuatorModel(delay_steps=k)
        out = np.array([act.step(row) for row in u])
        np.testing.assert_array_equal(out[:k], 0.0)
        np.testing.assert_array_equal(out[k:], u[:50 - k])
        line = DelayLine(6, k)
        np.testing.assert_array_equal(np.array([line.step(row) for row in u])[k:], u[:50 - k])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_axes=st.sampled_from([3, 6]), delay=st.integers(0, 4),
       T=st.sampled_from([0.0, 0.003, 0.05]))
def test_saturation_holds_for_random_inputs(seed, n_axes, delay, T):
    rng = np.random.default_rng(seed)
    lower = -rng.uniform(0.1, 10, n_axes)
    upper = rng.uniform(-0.05, 10, n_axes)
    upper = np.maximum(upper, lower)
    act = ActuatorModel(n_axes=n_axes, time_constant=T, delay_steps=delay, lower=lower, upper=upper)
    for u in rng.normal(scale=50, size=(60, n_axes)):
        y = act.step(u)
        assert np.all(y >= lower) and np.all(y <= upper)


def test_saturation_clamps_the_state_so_the_release_is_immediate():
    act = ActuatorModel(n_axes=3, time_constant=0.02, upper=[np.inf, np.inf, 5.0], lower=[-np.inf, -np.inf, -5.0])
    for _ in range(500):
        act.step([0, 0, 50.0])
    assert act.produced[2] == 5.0
    # No windup beyond the limit: the first step back already leaves the bound.
    assert act.step([0, 0, 0.0])[2] == pytest.approx(5.0 * np.exp(-DT / 0.02), abs=1e-12)


def test_torque_limit_preset_saturates_torques_only():
    spatial, planar = ActuatorModel.with_torque_limit(5.0), ActuatorModel.with_torque_limit(5.0, n_axes=3)
    np.testing.assert_array_equal(spatial.step([100.0] * 6), [100, 100, 100, 5, 5, 5])
    np.testing.assert_array_equal(planar.step([-100.0] * 3), [-100, -100, -5])


# ---------------------------------------------------------------------------------------------
# Uncertainty sources and the low-level system.


def test_series_reproduces_samples_and_interpolates_between_them():
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.002, 0.02, 40))
    values = rng.normal(size=(40, 6))
    lin = WrenchUncertainty.series(t, values)
    zoh = WrenchUncertainty.series(t, values, interpolation="zoh")
    np.testing.assert_allclose(lin.value(t), values, atol=1e-14)
    np.testing.assert_array_equal(zoh.value(t), values)
    for i in (0, 10, 38):
        mid = 0.5 * (t[i] + t[i + 1])
        np.testing.assert_allclose(lin(mid), 0.5 * (values[i] + values[i + 1]), atol=1e-14)
        third = t[i] + (t[i + 1] - t[i]) / 3
        np.testing.assert_allclose(lin(third), values[i] + (values[i + 1] - values[i]) / 3, atol=1e-13)
        np.testing.assert_array_equal(zoh(mid), values[i])
    # Outside the data: end values held, or zero.
    np.testing.assert_array_equal(lin(t[0] - 1), values[0])
    np.testing.assert_array_equal(lin(t[-1] + 1), values[-1])
    outside = WrenchUncertainty.series(t, values, outside="zero")
    np.testing.assert_array_equal(outside(np.array([t[0] - 1, t[-1] + 1])), 0.0)
    # Resampled onto a plant grid, one row per step.
    grid = np.arange(t[0], t[-1], DT)
    assert lin.value(grid).shape == (grid.size, 6)


def test_constant_and_bounded_sources():
    bias = np.arange(1.0, 7.0)
    np.testing.assert_array_equal(WrenchUncertainty.constant(bias)(3.0), bias)
    lo, hi = -np.arange(1.0, 7.0), np.arange(1.0, 7.0) * 0.5
    a = WrenchUncertainty.bounded(lo, hi, seed=4)
    b = WrenchUncertainty.bounded(lo, hi, seed=4)
    c = WrenchUncertainty.bounded(lo, hi, seed=5)
    np.testing.assert_array_equal(a(0.0), a(10.0))
    np.testing.assert_array_equal(a(0.0), b(0.0))
    assert not np.array_equal(a(0.0), c(0.0))
    assert np.all(a(0.0) >= lo) and np.all(a(0.0) <= hi)
    walk = WrenchUncertainty.bounded(lo, hi, seed=4, kind="random-walk", walk_std=5.0)
    times = np.arange(0, 20, 0.005)
    path = walk.value(times)
    assert np.all(path >= lo - 1e-12) and np.all(path <= hi + 1e-12)
    assert np.ptp(path, axis=0).min() > 0.5 * (hi - lo).min()  # it does roam the set
    # Reproducible and independent of the query pattern.
    other = WrenchUncertainty.bounded(lo, hi, seed=4, kind="random-walk", walk_std=5.0)
    np.testing.assert_array_equal(other(times[-1]), path[-1])
    walk.reset()
    np.testing.assert_array_equal(walk.value(times), path)


def test_masks_and_the_planar_mapping_and_sign():
    np.testing.assert_array_equal(planar_axes(), [1, 0, 1, 0, 1, 0])
    np.testing.assert_array_equal(all_axes(), [1] * 6)
    w = np.array([1.0, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(to_planar(w), [1.0, 3.0, -5.0])
    np.testing.assert_array_equal(to_planar(from_planar([1.0, 3.0, -5.0])), [1.0, 3.0, -5.0])
    np.testing.assert_array_equal(WrenchUncertainty.constant(w, mask=planar_axes()).planar(0.0), [1, 3, -5])
    # The sign is the model's: the planar gravity term is the spatial one, mapped, for the same
    # attitude and CoM offset (theta about -y).
    v = Vehicle()
    for theta, rc in [(0.3, (0.01, 0.0, -0.02)), (-0.7, (-0.03, 0.0, 0.05))]:
        _, _, Gs = model.function("rigid_body_spatial")(np.zeros(6), _quat_about_minus_y(theta), v.mass,
                                                         v.inertia_entries, np.array(rc), v.gravity)
        _, _, Gp = model.function("rigid_body_planar")(np.zeros(3), theta, v.mass, 0.0818,
                                                        np.array(rc)[[0, 2]], v.gravity)
        np.testing.assert_allclose(to_planar(np.asarray(Gs).ravel()), np.asarray(Gp).ravel(), atol=1e-12)


def test_low_level_system_applies_delay_lag_saturation_then_subtracts_the_uncertainty():
    unc = np.array([0.5, -0.2, 1.5, 0.1, -0.3, 0.05])
    act = ActuatorModel(time_constant=0.01, delay_steps=3, lower=-4.0, upper=4.0)
    lls = LowLevelSystem(act, WrenchUncertainty.constant(unc, mask=all_axes()))
    cmd = np.array([10.0, -10.0, 2.0, 0.0, 1.0, -1.0])
    applied = np.array([lls.step(cmd) for _ in range(60)])
    # Expected: nothing produced during the delay, then the clamped exact lag.
    a = np.exp(-DT / 0.01)
    y, expected = np.zeros(6), []
    for k in range(60):
        u = cmd if k >= 3 else np.zeros(6)
        y = np.clip(a * y + (1 - a) * u, -4, 4)
        expected.append(y - unc)
    np.testing.assert_allclose(applied, expected, atol=1e-12)
    np.testing.assert_allclose(lls.produced - lls.injected, lls.applied)


def test_planar_low_level_system_injects_fx_fz_and_minus_tau_y():
    t = np.arange(0.0, 0.05, 0.01)
    values = np.outer(np.arange(5.0), [1.0, 9.0, 2.0, 9.0, 3.0, 9.0])
    lls = LowLevelSystem(ActuatorModel(n_axes=3), WrenchUncertainty.series(t, values, mask=planar_axes()))
    out = np.array([lls.step(np.zeros(3)) for _ in range(41)])
    k = np.arange(41) * DT / 0.01  # sample index at each step's start time
    np.testing.assert_allclose(out, -np.stack([k * 1.0, k * 2.0, -k * 3.0], axis=1), atol=1e-12)


def test_gravity_compensation_holds_the_free_body_at_rest():
    v = Vehicle(com_offset=(0.0, 0.0, 0.0))
    fd = model.function("forward_dynamics_spatial")
    q = np.array([0.9, 0.2, -0.3, 0.1]) / np.linalg.norm([0.9, 0.2, -0.3, 0.1])
    w = gravity_compensation(q, v)
    nu_dot = fd(np.zeros(6), q, v.mass, v.inertia_entries, np.zeros(3), v.gravity, w)
    np.testing.assert_allclose(np.asarray(nu_dot).ravel(), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(w[:3]), v.mass * v.gravity)
    fdp = model.function("forward_dynamics_planar")
    nu_dot = fdp(np.zeros(3), 0.4, v.mass, 0.0818, np.zeros(2), v.gravity, gravity_compensation(0.4, v))
    np.testing.assert_allclose(np.asarray(nu_dot).ravel(), 0.0, atol=1e-12)
    # A true CoM offset the compensation does not know leaves a gravity torque.
    rc = np.array([0.01, 0.0, 0.0])
    nu_dot = fd(np.zeros(6), IDENTITY, v.mass, v.inertia_entries, rc, v.gravity, gravity_compensation(IDENTITY, v))
    assert np.abs(np.asarray(nu_dot).ravel()[3:]).max() > 1e-3
    nu_dot = fd(np.zeros(6), IDENTITY, v.mass, v.inertia_entries, rc, v.gravity,
                gravity_compensation(IDENTITY, v, com_offset=rc))
    np.testing.assert_allclose(np.asarray(nu_dot).ravel(), 0.0, atol=1e-12)


def test_zero_order_hold_latches_every_period():
    hold = ZeroOrderHold.from_rates(1, plant_dt=1e-3, control_dt=1e-2)
    seen = []
    for k in range(30):
        seen.append(hold.step([float(k)] if hold.due else None)[0])
    np.testing.assert_array_equal(seen, np.repeat([0.0, 10.0, 20.0], 10))
    with pytest.raises(ValueError, match="control_dt"):
        ZeroOrderHold.from_rates(1, plant_dt=1e-3, control_dt=1.5e-3)


@pytest.mark.parametrize("make, field", [
    (lambda: ActuatorModel(n_axes=4), "ActuatorModel.n_axes"),
    (lambda: ActuatorModel(time_constant=-1.0), "ActuatorModel.time_constant"),
    (lambda: ActuatorModel(lower=1.0, upper=0.0), "ActuatorModel.lower"),
    (lambda: ActuatorModel(delay_steps=1.5), "ActuatorModel.delay_steps"),
    (lambda: WrenchUncertainty.series([0.0, 0.0], np.zeros((2, 6))), "WrenchUncertainty.series"),
    (lambda: WrenchUncertainty.series([0.0, 1.0], np.zeros((2, 3))), "WrenchUncertainty.series"),
    (lambda: WrenchUncertainty.bounded(np.ones(6), np.zeros(6)), "WrenchUncertainty.bounded"),
    (lambda: WrenchUncertainty.constant(np.zeros(6), mask=[1, 0]), "WrenchUncertainty.mask"),
    (lambda: PressureSensors(3, noise_fraction=-0.1), "PressureSensors.noise_fraction"),
    (lambda: PressureSensors(3, gain=[1.0, 1.0]), "PressureSensors.gain"),
    (lambda: FTSensor(bias=np.zeros(5)), "FTSensor.bias"),
    (lambda: MomentumObserver(gain=0.0), "MomentumObserver.gain"),
])
def test_bad_parameters_name_the_field(make, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        make()


# ---------------------------------------------------------------------------------------------
# Pressure sensors.


def test_pressure_noise_has_ten_percent_sigma_and_is_reproducible():
    n, f = 20000, np.array([10.0, 4.0, 25.0])
    sensors = PressureSensors(3, seed=7)
    samples = np.array([sensors.measure(f) for _ in range(n)])
    sigma = 0.10 * f
    se_std = sigma / np.sqrt(2 * (n - 1))  # standard error of the sample std of a Gaussian
    assert np.all(np.abs(samples.std(axis=0, ddof=1) - sigma) < 3 * se_std)
    assert np.all(np.abs(samples.mean(axis=0) - f) < 3 * sigma / np.sqrt(n))
    again = PressureSensors(3, seed=7)
    np.testing.assert_array_equal(np.array([again.measure(f) for _ in range(50)]), samples[:50])
    sensors.reset()
    np.testing.assert_array_equal(sensors.measure(f), samples[0])
    assert not np.array_equal(PressureSensors(3, seed=8).measure(f), samples[0])
    with_rng = PressureSensors(3, rng=np.random.default_rng(0))
    assert with_rng.measure(f).shape == (3,)


def test_pressure_noise_floor_gain_bias_and_clipping():
    n = 20000
    floor = PressureSensors(1, noise_fraction=0.0, noise_floor=0.5, bias=100.0, gain=2.0, seed=1)
    s = np.array([floor.measure([5.0]) for _ in range(n)]).ravel()
    assert abs(s.std(ddof=1) - 0.5) < 3 * 0.5 / np.sqrt(2 * n)
    assert abs(s.mean() - 110.0) < 3 * 0.5 / np.sqrt(n)
    # A lifted wheel with a negative bias, and heavy noise at a light load: never below zero.
    clip = PressureSensors(2, bias=[-1.0, 0.0], noise_fraction=[0.1, 2.0], seed=2)
    readings = np.array([clip.measure([0.0, 0.3]) for _ in range(2000)])
    assert np.all(readings >= 0.0)
    np.testing.assert_array_equal(readings[:, 0], 0.0)
    assert np.mean(readings[:, 1] == 0.0) > 0.2


def test_pressure_filter_and_delay():
    sensors = PressureSensors(2, noise_fraction=0.0, time_constant=[0.0, 0.02], delay_steps=4)
    info = StepInfo(np.array([6.0, 6.0]), np.zeros((2, 2)), np.zeros(2), np.zeros(2, int), 0.0, 0,
                    np.zeros((2, 3)), np.zeros((2, 3)))
    out = np.array([sensors.measure(info) for _ in range(100)])
    np.testing.assert_array_equal(out[:4], 0.0)
    np.testing.assert_array_equal(out[4:, 0], 6.0)
    t = DT * np.arange(1, 97)
    np.testing.assert_allclose(out[4:, 1], 6.0 * (1 - np.exp(-t / 0.02)), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# FT sensor.


def _info(points, forces):
    n = len(points)
    return StepInfo(np.zeros(n), np.zeros((n, 2)), np.zeros(n), np.zeros(n, int), 0.0, 0,
                    np.asarray(points, float), np.asarray(forces, float))


def test_ft_sensor_on_an_analytic_contact_wrench():
    geo = three_wheel()
    points = geo.contact_points
    h, h_ft = geo.tip_height, geo.ft_offset
    ft = FTSensor.for_geometry(geo)
    centred = _info(points, np.tile([0.0, 0.0, -10.0 / 3], (3, 1)))
    np.testing.assert_allclose(ft.measure(centred), [0, 0, -10, 0, 0, 0], atol=1e-12)
    lateral = np.array([0.6, -0.9, 0.0])
    pushed = _info(points, np.tile([0.0, 0.0, -10.0 / 3], (3, 1)) + lateral / 3)
    meas = ft.measure(pushed)
    np.testing.assert_allclose(meas[:3], [0.6, -0.9, -10.0], atol=1e-12)
    np.testing.assert_allclose(meas[3:], np.cross([0, 0, h - h_ft], lateral), atol=1e-12)
    # The paper's transport to the CoM recovers the contact wrench at O_B.
    np.testing.assert_allclose(ft.at_com(meas), pushed.contact_wrench, atol=1e-12)
    noisy = FTSensor(bias=0.1, noise_std=0.2, seed=3)
    assert np.abs(noisy.measure(centred) - ft.measure(centred)).max() > 0


def test_ft_sensor_and_observer_in_the_spatial_plant_at_rest():
    """Pushing 10 N against the surface, with a lateral force balanced by a torque so the wheels
    stay equally loaded; the uncertainty the low level injects is recovered as FT - estimate."""
    geo, v = three_wheel(), Vehicle()
    plant = SpatialPlant(geo, v, contact=ContactParams(mu_roll=0.5, mu_lateral=0.5), dt=DT)
    ft, obs = FTSensor.for_geometry(geo), MomentumObserver(v, dt=DT)
    unc = np.array([0.3, -0.2, 2.0, 0.05, -0.04, 0.0])
    lls = LowLevelSystem(ActuatorModel(dt=DT), WrenchUncertainty.constant(unc))
    lateral = np.array([1.0, 0.5, 0.0])
    push = np.concatenate([lateral + [0, 0, 10.0], np.cross([0, 0, geo.tip_height], lateral)])
    x = plant.resting_state()
    for k in range(400):
        cmd = gravity_compensation(x[3:7], v) + push
        estimate = obs.step(x, cmd)
        x, info = plant.step(x, lls.step(cmd), k)
    meas = ft.measure(info)
    contact = -(push - unc)  # at rest the contact balances the applied wrench
    np.testing.assert_allclose(meas[:3], contact[:3], atol=1e-6)
    np.testing.assert_allclose(meas[3:], contact[3:] - np.cross(geo.ft_point, contact[:3]), atol=1e-6)
    np.testing.assert_allclose(ft.at_com(meas), info.contact_wrench, atol=1e-9)
    # Paper, Uncertainty Identification: F_unc = F_meas - F_est (torques at the CoM).
    np.testing.assert_allclose(ft.at_com(meas) - estimate, unc, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# Momentum observer.


def _free_body(vehicle, w_true, believed, steps, nu0, q0, obs):
    """Explicit Euler on the derived forward dynamics; the observer sees the believed wrench."""
    fd, kin = model.function("forward_dynamics_spatial"), model.function("kinematics_spatial")
    r_c = np.asarray(vehicle.com_offset)
    nu, q, est = nu0.copy(), q0.copy(), []
    for _ in range(steps):
        est.append(obs.step(np.concatenate([np.zeros(3), q, nu]), believed(q)))
        nu_dot = np.asarray(fd(nu, q, vehicle.mass, vehicle.inertia_entries, r_c, vehicle.gravity,
                               w_true(q))).ravel()
        q_dot = np.asarray(kin(q, nu)[1]).ravel()
        nu = nu + DT * nu_dot
        q = (q + DT * q_dot) / np.linalg.norm(q + DT * q_dot)
    return np.array(est)


def test_observer_converges_to_a_constant_external_wrench_with_time_constant_one_over_k():
    v = Vehicle(com_offset=(0.004, -0.003, 0.01))
    w_e = np.array([1.5, -2.0, 8.0, 0.3, -0.2, 0.1])
    obs = MomentumObserver(v, dt=DT, gain=30.0)
    steps = int(np.ceil(5 / 30.0 / DT)) + 1

    def command(q):
        return gravity_compensation(q, v, com_offset=v.com_offset) + [0.5, 0, 0, 0, 0.1, 0]

    est = _free_body(v, lambda q: command(q) + w_e, command, steps, np.array([0.1, 0, -0.2, 0.5, -0.3, 1.0]),
                     np.array([0.95, 0.1, 0.2, -0.2]) / np.linalg.norm([0.95, 0.1, 0.2, -0.2]), obs)
    # Exactly first order with time constant 1/K_o at the samples (the body spins: Cv matters).
    t = DT * np.arange(steps)[:, None]
    np.testing.assert_allclose(est, w_e * (1 - np.exp(-30.0 * t)), atol=1e-9)
    assert np.all(np.abs(est[-1] - w_e) <= 0.01 * np.abs(w_e))
    assert t[-1, 0] >= 5 / 30.0


def test_observer_reports_the_actuation_error_when_the_believed_wrench_is_wrong():
    v = Vehicle()
    w_e = np.array([0.0, 0.0, -10.0, 0.0, 0.0, 0.0])
    error = np.array([0.2, 0.0, -1.0, 0.0, 0.05, 0.0])  # e.g. a thrust-model error
    obs = MomentumObserver(v, dt=DT)

    def believed(q):
        return gravity_compensation(q, v) + [0, 0, 10.0, 0, 0, 0]

    est = _free_body(v, lambda q: believed(q) + error + w_e, believed, 300, np.zeros(6), IDENTITY, obs)
    np.testing.assert_allclose(est[-1], w_e + error, atol=1e-3 * np.abs(w_e).max())
    # Told the truth instead, it sees the contact alone.
    obs.reset()
    est = _free_body(v, lambda q: believed(q) + error + w_e, lambda q: believed(q) + error, 300,
                     np.zeros(6), IDENTITY, obs)
    np.testing.assert_allclose(est[-1], w_e, atol=1e-3 * np.abs(w_e).max())


def test_planar_observer_and_ft_sensor_see_the_planar_contact_wrench():
    geo, v = planar_two_wheel(), Vehicle()
    plant = PlanarPlant(geo, v, dt=DT)
    obs, ft = MomentumObserver(v, n_axes=3, dt=DT), FTSensor.for_geometry(geo)
    pressure = PressureSensors.for_geometry(geo, noise_fraction=0.0)
    x = plant.resting_state()
    push = np.array([0.0, 10.0, 0.4])  # the torque unloads one wheel
    for k in range(500):  # e^{-K_o t} = e^{-15}: converged
        cmd = gravity_compensation(x[2], v) + push
        estimate = obs.step(x, cmd)
        x, info = plant.step(x, cmd, k)
    assert ft.n_axes == 3
    np.testing.assert_allclose(estimate, to_planar(info.contact_wrench), atol=1e-4)
    np.testing.assert_allclose(estimate, -push, atol=1e-4)
    np.testing.assert_allclose(ft.at_com(ft.measure(info)), -push, atol=1e-6)
    loads = pressure.measure(info)
    # A positive torque about -y_B loads wheel 2 (x_B = +r_d): tau = k_n (f_n1 - f_n2) restores.
    np.testing.assert_allclose(loads[1] - loads[0], 0.4 / geo.wheel_distance, atol=1e-6)
    np.testing.assert_allclose(loads.sum(), 10.0, atol=1e-6)
