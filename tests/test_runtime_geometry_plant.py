"""The wheel geometry as a run-time input of the compiled plant (BatchedPlant, from_arrays).

The plant's packed casadi Function takes the state and a wheel vector (per wheel: centre in B,
rim radius, rolling direction); one compiled library serves every geometry with the same
number of wheels. Checked here:

* the nominal geometry reproduces the plant as it was built before (geometry constants folded
  into the Function): the model terms bit for bit, the compiled trajectories against that
  Python plant to the compiled-plant tests' tolerances;
* a batch whose instances have other wheel distances (or wheel points, or rolling directions)
  steps each instance bit for bit as a single compiled plant built for its geometry, and to
  the same tolerances as the Python plant built for it the old way (geometry baked in), rigid
  and compliant, spatial three-wheel and planar;
* no new compile for a new geometry; the API's checks.
"""


import casadi as ca
import numpy as np
import pytest

from symslide import model
from symslide.geometry import EndEffector, GeometryError, planar_two_wheel, three_wheel
from symslide.model.compiled import compile_count, compiler_available
from symslide.sim.contact import ContactParams, Surface
from symslide.sim.plant import PlanarPlant, SpatialPlant, Vehicle, _midpoint_bias, _Packed

pytestmark = pytest.mark.skipif(not compiler_available(), reason="no C compiler")

from test_compiled_plant import PLANAR_SCALE, SPATIAL_SCALE, WEIGHT, _assert_agree  # noqa: E402

from symslide.sim.compiled_plant import BatchedPlant, CompiledPlanarPlant, CompiledSpatialPlant  # noqa: E402

CEILING = Surface(point=(0.0, 0.0, 2.0), normal=(0.0, 0.0, -1.0))


# --- the plant as it was built before: geometry constants folded into its packed Function ----
def _baked_packed(plant) -> _Packed:
    """The packed Function the plant built before the geometry became an input (the former
    construction, kept here as the reference): the derived functions called with the
    geometry's numbers."""
    g, v, dt = plant.geometry, plant.vehicle, plant.dt
    s, nrm = np.asarray(plant.surface.point), plant.surface.unit_normal
    if isinstance(plant, SpatialPlant):
        rb, wheel = model.function("rigid_body_spatial"), model.function("wheel_contact_spatial")
        x = ca.SX.sym("x", 13)
        params = (v.mass, v.inertia_entries, np.asarray(v.com_offset), v.gravity)
        M, _, G = rb(x[7:], x[3:7], *params)
        bias = _midpoint_bias(lambda nu: rb(nu, x[3:7], *params)[1], M, G, x[7:], dt)
        per_wheel = [wheel(x[:3], x[3:7], g.wheel_centres[i], g.wheel_radius, g.rolling_directions[i], s, nrm)
                     for i in range(g.n_wheels)]
        keys = ["gap", "normal", "point", "t1", "t2", "J_n", "J_t"]
    else:
        rb, wheel = model.function("rigid_body_planar"), model.function("wheel_contact_planar")
        J, c = np.asarray(v.inertia, dtype=float), np.asarray(v.com_offset, dtype=float)
        centres = g.wheel_centres[:, [0, 2]]
        x = ca.SX.sym("x", 6)
        params = (v.mass, J[1, 1], c[[0, 2]], v.gravity)
        M, _, G = rb(x[3:], x[2], *params)
        bias = _midpoint_bias(lambda nu: rb(nu, x[2], *params)[1], M, G, x[3:], dt)
        per_wheel = [wheel(x[:3], centres[i], g.wheel_radius, s[[0, 2]], nrm[[0, 2]]) for i in range(2)]
        keys = ["gap", "normal", "point", "tangent", "J_n", "J_t"]
    blocks = [("M", M), ("bias", bias)]
    for k, key in enumerate(keys):
        blocks += [(f"{key}{i}", per_wheel[i][k]) for i in range(g.n_wheels)]
    packed = _Packed("baked", [x], blocks)
    baked_fn = packed.fn
    packed.fn = lambda x, wheels, env=None: baked_fn(x)  # the plant passes its wheel and env vectors: ignored
    return packed


def _baked_plant(cls, geometry, **kw):
    plant = cls(geometry, surface=CEILING, **kw)
    plant._packed = _baked_packed(plant)
    return plant


def _random_states(plant, n, seed):
    rng = np.random.default_rng(seed)
    n_x = 13 if isinstance(plant, SpatialPlant) else 6
    for _ in range(n):
        x = rng.normal(size=n_x)
        if n_x == 13:
            x[3:7] /= np.linalg.norm(x[3:7])
        yield x


@pytest.mark.parametrize("cls, geometry", [(SpatialPlant, three_wheel()), (PlanarPlant, planar_two_wheel()),
                                           (SpatialPlant, three_wheel(0.06)), (PlanarPlant, planar_two_wheel(0.11)),
                                           (SpatialPlant, EndEffector(0.2, 0.05, (90.0, 200.0, 340.0),
                                                                      rolling_angles_deg=(0.0, 10.0, 20.0)))])
def test_model_terms_with_the_wheel_and_env_vectors_equal_the_baked_ones(cls, geometry):
    # Geometry, vehicle, surface and dt as inputs: the same terms to round-off (the midpoint
    # bias multiplies by the env's M^-1 where the baked one had casadi fold the solve with M).
    plant = cls(geometry, vehicle=Vehicle(com_offset=(0.004, -0.002, 0.01)), surface=CEILING)
    baked = _baked_packed(plant)
    for x in _random_states(plant, 100, 7):
        new = np.asarray(plant._packed.fn(x, plant.wheels, plant.env)).ravel()
        old = np.asarray(baked.fn(x, None)).ravel()
        np.testing.assert_allclose(new, old, rtol=1e-12, atol=1e-12)


# --- trajectories ----------------------------------------------------------------------------
def _spatial_push(k, x):
    return np.array([0.8 * np.sin(k * 4e-3), 0.3, WEIGHT + 10.0 + 4.0 * np.sin(k * 3e-3), 0.0, 0.0,
                     0.15 * np.sin(k * 5e-3)])


def _planar_push(k, x):  # a torque that unloads each wheel in turn
    return np.array([1.5 * np.sin(k * 4e-3), WEIGHT + 10.0, 1.2 * np.sin(k * 6e-3)])


CASES = {
    "spatial": (SpatialPlant, CompiledSpatialPlant, three_wheel, _spatial_push, SPATIAL_SCALE,
                dict(tilt=(0.02, np.deg2rad(-5.0)), standoff=0.001)),
    "planar": (PlanarPlant, CompiledPlanarPlant, planar_two_wheel, _planar_push, PLANAR_SCALE,
               dict(theta=0.05, standoff=0.002)),
}


@pytest.mark.parametrize("kind", ["spatial", "planar"])
@pytest.mark.parametrize("mode", ["rigid", "compliant"])
def test_batch_with_other_wheel_distances_agrees_with_plants_built_for_them(kind, mode):
    py_cls, c_cls, make, push, scale, rest = CASES[kind]
    contact = ContactParams(mode=mode, stiffness=2e3, damping=30.0, mu_roll=0.3, mu_lateral=0.2)
    r_d = np.array([0.084, 0.06, 0.084 + 0.005, 0.11])  # nominal, shorter, wheel_distance_error, longer
    base = c_cls(make(), surface=CEILING, contact=contact)
    n_compiles = compile_count()
    batch = BatchedPlant.from_arrays(base, wheel_distance=r_d, threads=2)
    singles = [c_cls(make(r), surface=CEILING, contact=contact) for r in r_d]
    assert compile_count() == n_compiles  # one library for every geometry
    assert all(s.library == base.library for s in singles)
    np.testing.assert_array_equal(batch.wheel_points, np.stack([make(r).contact_points for r in r_d]))
    refs = [_baked_plant(py_cls, make(r), contact=contact) for r in r_d]
    X = batch.resting_state(**rest)
    for b, ref in enumerate(refs):  # the resting state of each instance's own geometry
        np.testing.assert_array_equal(X[b], singles[b].resting_state(**rest))
        np.testing.assert_allclose(X[b], ref.resting_state(**rest), rtol=0, atol=1e-15)
    xs = list(X)
    xp = [x.copy() for x in X]
    steps = 800
    for k in range(steps):
        W = np.stack([push(k, x) for x in xs])
        start_c, start_p = [x.copy() for x in xs], [x.copy() for x in xp]
        X, info = batch.step(X, W, k)
        for b in range(len(r_d)):
            xs[b], ic = singles[b].step(xs[b], W[b], k)
            np.testing.assert_array_equal(X[b], xs[b])  # the same C step on the same data
            np.testing.assert_array_equal(info.contact_forces[b], ic.contact_forces)
            np.testing.assert_array_equal(info.contact_points[b], ic.contact_points)
            xp[b], ip = refs[b].step(xp[b], W[b], k)
            _assert_agree(xp[b], xs[b], ip, ic, k, scale, start_p[b], start_c[b], refs[b].vehicle.mass,
                          refs[b].dt, refs[b].n_dof)
    # The geometry matters: the instances' trajectories and contact points differ.
    assert np.abs(X[1] - X[0]).max() > 1e-6 and np.abs(X[3] - X[0]).max() > 1e-6
    assert not np.allclose(info.contact_points[1], info.contact_points[0])
    # The nominal instance is the nominal plant, bit for bit.
    y = base.resting_state(**rest)
    for k in range(steps):
        y, _ = base.step(y, push(k, y), k)
    np.testing.assert_array_equal(y, X[0])


def test_wheel_points_and_rolling_directions_and_plants_of_different_geometries():
    """Arbitrary wheel points with their rolling directions (a layout that is not a scaled copy
    of the nominal one): the instance steps as the plant built for that layout; a batch of
    plants with different geometries does the same."""
    contact = ContactParams(mode="compliant", stiffness=5e3, damping=40.0, mu_roll=0.2, mu_lateral=0.4)
    nominal = three_wheel()
    other = EndEffector(0.1, 0.3, (80.0, 200.0, 345.0), rolling_angles_deg=(0.0, 100.0, 260.0))
    base = CompiledSpatialPlant(nominal, surface=CEILING, contact=contact)
    batch = BatchedPlant.from_arrays(base, wheel_points=[nominal.contact_points, other.contact_points],
                                     rolling_directions=[nominal.rolling_directions, other.rolling_directions])
    single = CompiledSpatialPlant(other, surface=CEILING, contact=contact)
    from_plants = BatchedPlant([base, single])
    np.testing.assert_array_equal(from_plants._params, batch._params)
    moved = BatchedPlant.from_arrays(base, wheel_points=[other.contact_points])  # rolling kept: the nominal's
    np.testing.assert_array_equal(moved.rolling_directions[0], nominal.rolling_directions)
    ref = _baked_plant(SpatialPlant, other, contact=contact)
    X = batch.resting_state(tilt=(0.03, -0.04), standoff=0.001)
    x, xp = X[1].copy(), X[1].copy()
    for k in range(600):
        w = _spatial_push(k, x)
        X, info = batch.step(X, np.stack([w, w]), k)
        x0, xp0 = x, xp
        x, ic = single.step(x, w, k)
        np.testing.assert_array_equal(X[1], x)
        xp, ip = ref.step(xp, w, k)
        _assert_agree(xp, x, ip, ic, k, SPATIAL_SCALE, xp0, x0, ref.vehicle.mass, ref.dt, 6)
    # the contact points in StepInfo are the instance's (the tip plane sits on the surface: the
    # rim points reported are the nominal ones up to the tilt)
    np.testing.assert_allclose(info.contact_points[1][:, :2], other.contact_points[:, :2], atol=2e-3)


def test_wheel_radius_per_instance():
    contact = ContactParams(mode="compliant", stiffness=3e3, damping=40.0)
    base = CompiledSpatialPlant(three_wheel(), surface=CEILING, contact=contact)
    bigger = three_wheel(wheel_radius=0.03)
    batch = BatchedPlant.from_arrays(base, wheel_radius=[0.02, 0.03])
    single = CompiledSpatialPlant(bigger, surface=CEILING, contact=contact)
    np.testing.assert_array_equal(batch._params[1], single._par)
    np.testing.assert_array_equal(batch._params[0], base._par)


def test_geometry_arguments_are_checked():
    spatial = CompiledSpatialPlant(three_wheel(), surface=CEILING)
    planar = CompiledPlanarPlant(planar_two_wheel(), surface=CEILING)
    pts = three_wheel().contact_points
    with pytest.raises(ValueError, match="not both"):
        BatchedPlant.from_arrays(spatial, wheel_distance=[0.08], wheel_points=[pts])
    with pytest.raises(ValueError, match=r"wheel_points: expected shape \(B, 3, 3\)"):
        BatchedPlant.from_arrays(spatial, wheel_points=pts)
    with pytest.raises(ValueError, match="wheel_distance: expected shape"):
        BatchedPlant.from_arrays(spatial, wheel_distance=0.08)
    with pytest.raises(GeometryError, match="wheel_distance: must be > 0"):
        BatchedPlant.from_arrays(spatial, wheel_distance=[0.08, -0.01])
    with pytest.raises(ValueError, match="values per field"):
        BatchedPlant.from_arrays(spatial, wheel_distance=[0.08, 0.09, 0.1], mu_roll=[0.1, 0.2])
    with pytest.raises(ValueError, match="disagree on B"):
        BatchedPlant.from_arrays(spatial, wheel_distance=[0.08, 0.09], wheel_radius=[0.02])
    with pytest.raises(ValueError, match="instance 1: rolling directions: each needs a component"):
        BatchedPlant.from_arrays(spatial, rolling_directions=[three_wheel().rolling_directions,
                                                              np.tile([0.0, 0.0, 1.0], (3, 1))])
    with pytest.raises(ValueError, match="instance 0: wheel radius: must be finite and > 0"):
        BatchedPlant.from_arrays(spatial, wheel_radius=[0.0])
    with pytest.raises(ValueError, match="planar plant has none"):
        BatchedPlant.from_arrays(planar, rolling_directions=np.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match=r"x-z plane \(y = 0\)"):
        BatchedPlant.from_arrays(planar, wheel_points=[planar_two_wheel().contact_points + [0, 0.01, 0]])
    with pytest.raises(ValueError, match="2 wheels in a batch of 3-wheel"):
        BatchedPlant([spatial, SpatialPlant(EndEffector(0.08, 0.3, (0, 180)), surface=CEILING)])
    with pytest.raises(ValueError, match=r"values per field.*vehicles"):
        BatchedPlant.from_arrays(spatial, wheel_distance=[0.08, 0.09], vehicles=[spatial.vehicle])
    planar_batch = BatchedPlant.from_arrays(planar, wheel_distance=[0.07])
    assert planar_batch.rolling_directions is None and planar_batch.wheel_radius.shape == (1, 2)
