"""The complementarity-contact plant against analytic answers."""

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from symslide import model
from symslide.geometry import EndEffector, planar_two_wheel, three_wheel
from symslide.sim.contact import ContactParams, Surface
from symslide.sim.plant import PlanarPlant, SimulationError, SpatialPlant, Vehicle

FLOOR = Surface(point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))
CEILING = Surface(point=(0.0, 0.0, 2.0), normal=(0.0, 0.0, -1.0))


def _energy(plant, x, gaps=None):
    """Kinetic + gravitational + (compliant contact) spring energy."""
    v = plant.vehicle
    M, _, _ = model.function("rigid_body_spatial")(x[7:], x[3:7], v.mass, v.inertia_entries,
                                                   np.asarray(v.com_offset), v.gravity)
    kinetic = 0.5 * x[7:] @ np.asarray(M) @ x[7:]
    com = x[:3] + plant.rotation(x) @ np.asarray(v.com_offset)
    spring = 0.0
    if plant.contact.mode == "compliant":
        gaps = plant._terms(x)[2]
        spring = 0.5 * float(np.sum(plant.contact.per_wheel("stiffness", len(gaps)) * np.minimum(gaps, 0) ** 2))
    return kinetic + v.mass * v.gravity * com[2] + spring


def _sliding_distance(dt, v0=2.0, mu=0.5):
    # A low, wide block (edge distance / height = 2 > mu: it slides without tipping). All wheels
    # roll along x_B, so a slide along x_B meets the friction polygon at a vertex: the friction
    # force is exactly mu f_n.
    ee = EndEffector(0.2, 0.05, (90.0, 210.0, 330.0), rolling_angles_deg=(0.0, 0.0, 0.0))
    plant = SpatialPlant(ee, surface=FLOOR, contact=ContactParams(mu_roll=mu, mu_lateral=mu), dt=dt)
    x = plant.resting_state()
    R = plant.rotation(x)
    x[7:10] = R.T @ np.array([v0, 0, 0])
    start = x[:3].copy()
    worst = 0.0
    for k in range(int(2 * v0 / (mu * 9.81) / dt) + 10):
        x, info = plant.step(x, np.zeros(6), k)
        worst = max(worst, info.residual)
        if np.linalg.norm(x[7:10]) < 1e-12:
            break
    return np.linalg.norm(x[:3] - start), worst


def test_sliding_block_stops_at_v0_squared_over_2_mu_g():
    distance, residual = _sliding_distance(1e-3)
    expected = 2.0**2 / (2 * 0.5 * 9.81)
    assert abs(distance - expected) / expected < 5e-3
    assert residual < 1e-9


@pytest.mark.slow
def test_sliding_distance_converges_at_first_order():
    expected = 2.0**2 / (2 * 0.5 * 9.81)
    steps = [4e-3, 2e-3, 1e-3]
    errors = [abs(_sliding_distance(dt)[0] - expected) for dt in steps]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(errors[1:] < errors[:-1])
    assert np.all((orders > 0.7) & (orders < 1.5)), orders


def test_lateral_force_loses_a_wheel_at_the_edge_distance_over_h():
    ee = three_wheel()
    plant = SpatialPlant(ee, surface=CEILING, contact=ContactParams(mu_roll=1.0, mu_lateral=1.0))
    x = plant.resting_state()
    f_z, rate = 10.0, 2.0  # N, N/s
    outward = np.array([np.cos(np.deg2rad(150)), np.sin(np.deg2rad(150)), 0.0])  # normal of edge 1-2
    critical = f_z * ee.edge_distances()[0] / ee.tip_height
    weight = np.array([0, 0, plant.vehicle.mass * plant.vehicle.gravity])
    for k in range(int(1.5 * critical / rate / plant.dt)):
        lateral = rate * k * plant.dt
        x, info = plant.step(x, np.concatenate([weight + [0, 0, f_z] + lateral * outward, np.zeros(3)]), k)
        assert info.residual < 1e-9
        if info.normal_forces[2] < 1e-9:  # wheel 3, opposite the edge, lifts
            break
    assert abs(lateral - critical) / critical < 0.01
    assert info.normal_forces[0] > 1 and info.normal_forces[1] > 1


@pytest.mark.parametrize("seconds", [pytest.param(2.0, id="2s"), pytest.param(10.0, id="10s", marks=pytest.mark.slow)])
def test_resting_contact_does_not_drift(seconds):
    plant = SpatialPlant(three_wheel(), surface=CEILING, contact=ContactParams(mode="rigid"))
    x = plant.resting_state()
    push = np.array([0, 0, plant.vehicle.mass * plant.vehicle.gravity + 10.0, 0, 0, 0])
    worst_pen, worst_res = 0.0, 0.0
    for k in range(int(seconds / plant.dt)):
        x, info = plant.step(x, push, k)
        worst_pen = max(worst_pen, -info.gaps.min())
        worst_res = max(worst_res, info.residual)
    assert worst_pen < 1e-6 and worst_res < 1e-9
    np.testing.assert_allclose(info.normal_forces, 10 / 3, rtol=1e-6)
    assert np.linalg.norm(x[7:]) < 1e-9


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), compliant=st.booleans())
@example(seed=201587, compliant=True)  # a fast free spin: explicit Coriolis terms gained energy here
def test_energy_never_grows_in_unforced_contact(seed, compliant):
    rng = np.random.default_rng(seed)
    contact = ContactParams(mode="compliant" if compliant else "rigid", stiffness=2e4, damping=20.0,
                            mu_roll=rng.uniform(0.02, 0.8), mu_lateral=rng.uniform(0.02, 0.8))
    plant = SpatialPlant(three_wheel(), surface=FLOOR, contact=contact)
    x = plant.resting_state(tilt=tuple(rng.uniform(-0.2, 0.2, 2)), standoff=rng.uniform(0, 0.01))
    x[7:] = rng.normal(scale=[0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
    energy = _energy(plant, x)
    for k in range(300):
        x, info = plant.step(x, np.zeros(6), k)
        now = _energy(plant, x)
        # Round-off only: the gyroscopic term is applied at its implicit midpoint (energy-neutral).
        assert now <= energy + 1e-9 * max(1.0, abs(energy)), (k, now - energy)
        energy = now


def test_compliant_contact_deflects_by_force_over_stiffness():
    contact = ContactParams(mode="compliant", stiffness=1e4, damping=60)
    plant = SpatialPlant(three_wheel(), surface=CEILING, contact=contact)
    x = plant.resting_state()
    push = np.array([0, 0, plant.vehicle.mass * plant.vehicle.gravity + 12.0, 0, 0, 0])
    for k in range(1500):
        x, info = plant.step(x, push, k)
    np.testing.assert_allclose(info.normal_forces, 4.0, rtol=1e-4)
    np.testing.assert_allclose(info.gaps, -4.0 / 1e4, rtol=1e-3)


def test_planar_plant_restoring_torque_loads_wheel_two():
    plant = PlanarPlant(planar_two_wheel(), surface=CEILING)
    x = plant.resting_state()
    push = plant.vehicle.mass * plant.vehicle.gravity + 10.0
    for k in range(200):
        x, info = plant.step(x, [0, push, 0.21], k)
    np.testing.assert_allclose(info.normal_forces[0] - info.normal_forces[1], -0.21 / 0.084, rtol=1e-9)


def test_bad_input_is_reported_with_the_step():
    plant = SpatialPlant(three_wheel(), surface=CEILING)
    with pytest.raises(SimulationError, match="step 7"):
        plant.step(plant.resting_state(), [np.nan, 0, 0, 0, 0, 0], 7)
    with pytest.raises(ValueError, match="contact.stiffness"):
        SpatialPlant(three_wheel(), contact=ContactParams(stiffness=(1e4, 1e4)))
    with pytest.raises(ValueError, match="surface.normal"):
        Surface(normal=(0, 0, 0))
    with pytest.raises(ValueError, match="vehicle.mass"):
        Vehicle(mass=-1)
