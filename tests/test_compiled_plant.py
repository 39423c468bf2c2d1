"""The compiled plant (symslide.sim.compiled_plant) against the Python plant, step by step.

"Agree" means, at every step:

* the state to 1e-9 relative, each component against max(|x|, scale) with scale 1 for positions
  and the quaternion and 0.1 m/s or rad/s for velocities; velocities may in addition differ by
  10 |d gap| / h, since a contact step maps a gap difference at its start into a velocity
  difference of up to d gap / h (this matters only where rigid impacts meet round-off in a
  tumbling state);
* the same modes (a wheel exactly at lift-off, its normal force zero within the force
  tolerance, may read either way); gaps and contact points to 1e-9 m, as the positions;
* the normal forces and the total contact wrench to 1e-9 relative to max(1 N, |f|), plus what
  the step's input differences explain: a contact force moves by up to m (|d gap| / h^2 +
  |d nu| / h) when the start state moves (rigid contact closes the gap within one step, so
  ulp-level position differences at |p| = 2 m become ~1e-8 N).

Per-wheel friction forces are compared only through the wrench: with several wheels sticking
they are statically indeterminate (internal forces in the tip plane form a null space of the
LCP), so Lemke from scratch and the warm start may pick different, equally valid splits that
give the same motion.
"""

import dataclasses
import functools

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from symslide.geometry import EndEffector, planar_two_wheel, three_wheel
from symslide.model.compiled import compiler_available
from symslide.sim import lcp as lcp_module
from symslide.sim.contact import ContactParams, Surface
from symslide.sim.plant import PlanarPlant, SimulationError, SpatialPlant, Vehicle

pytestmark = pytest.mark.skipif(not compiler_available(), reason="no C compiler")

from symslide.sim.compiled_plant import BatchedPlant, CompiledPlanarPlant, CompiledSpatialPlant, compiled_plant  # noqa: E402

FLOOR = Surface(point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))
CEILING = Surface(point=(0.0, 0.0, 2.0), normal=(0.0, 0.0, -1.0))
WEIGHT = 4.04 * 9.81
SPATIAL_SCALE = np.array([1.0] * 7 + [0.1] * 6)
PLANAR_SCALE = np.array([1.0] * 3 + [0.1] * 3)


def _pair(python_cls, *args, **kwargs):
    py = python_cls(*args, **kwargs)
    return py, compiled_plant(py)


def _assert_agree(xp, xc, ip, ic, k, scale, x_start_p, x_start_c, mass, dt, n_dof):
    d_gap = float(np.abs(ic.gaps - ip.gaps).max())
    allowed = 1e-9 * np.maximum(np.abs(xp), scale)
    allowed[-n_dof:] += 10 * d_gap / dt
    err = np.abs(xc - xp) / allowed
    assert err.max() <= 1.0, (f"step {k}: state component {err.argmax()} differs by "
                              f"{np.abs(xc - xp)[err.argmax()]:.3g} (allowed {allowed[err.argmax()]:.3g})")
    d_nu = float(np.abs(x_start_c[-n_dof:] - x_start_p[-n_dof:]).max())
    explained = 10 * mass * (d_gap / dt**2 + d_nu / dt)
    tol = lambda f: 1e-9 * max(1.0, float(np.abs(f).max())) + explained  # noqa: E731
    assert np.abs(ic.normal_forces - ip.normal_forces).max() <= tol(ip.normal_forces), k
    assert np.abs(ic.contact_wrench - ip.contact_wrench).max() <= tol(ip.contact_wrench), k
    np.testing.assert_allclose(ic.gaps, ip.gaps, rtol=0, atol=1e-9, err_msg=f"step {k}")
    np.testing.assert_allclose(ic.contact_points, ip.contact_points, rtol=0, atol=1e-9, err_msg=f"step {k}")
    # A wheel exactly at lift-off (lambda = 0 up to round-off) may read separated or pressed.
    zero = tol(ip.normal_forces)
    at_liftoff = (np.abs(ip.normal_forces) <= zero) & (np.abs(ic.normal_forces) <= zero)
    assert np.all((ic.mode == ip.mode) | at_liftoff), (k, ic.mode, ip.mode, ic.normal_forces, ip.normal_forces)
    assert ic.residual <= 1e-9 * max(1.0, float(np.abs(ip.normal_forces).max()) * ip.gaps.size)


def _run_both(py, cp, x0, wrench, steps, scale=SPATIAL_SCALE):
    """Step both plants from x0 under wrench(k, x); assert agreement; return the trajectory."""
    xp, xc = x0.copy(), x0.copy()
    infos = []
    for k in range(steps):
        w = wrench(k, xp)
        xp0, xc0 = xp, xc
        xp, ip = py.step(xp, w, k)
        xc, ic = cp.step(xc, w, k)
        _assert_agree(xp, xc, ip, ic, k, scale, xp0, xc0, py.vehicle.mass, py.dt, py.n_dof)
        infos.append(ip)
    return xp, infos


# --- the scenarios ---------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["rigid", "compliant"])
def test_resting_three_wheel_push_agrees(mode):
    contact = ContactParams(mode=mode, stiffness=1e3, damping=40.0)
    py, cp = _pair(SpatialPlant, three_wheel(), surface=CEILING, contact=contact)
    x0 = py.resting_state(tilt=(0.0, np.deg2rad(-5.0)), standoff=0.001)
    def push(k, x):
        return np.array([0, 0, WEIGHT + 10.0 + 5.0 * np.sin(k * 2e-3), 0, 0, 0.2 * np.sin(k * 5e-3)])

    x, infos = _run_both(py, cp, x0, push, 2000)
    assert np.all(infos[-1].mode > 0) and np.all(infos[-1].normal_forces > 1.0)  # all wheels pressed
    assert cp.stats["warm_accepted"] > 0.9 * cp.stats["warm_tried"]


def test_lateral_force_tipover_agrees():
    ee = three_wheel()
    py, cp = _pair(SpatialPlant, ee, surface=CEILING, contact=ContactParams(mu_roll=1.0, mu_lateral=1.0))
    outward = np.array([np.cos(np.deg2rad(150)), np.sin(np.deg2rad(150)), 0.0])

    def wrench(k, x):
        return np.concatenate([[0, 0, WEIGHT + 10.0] + 2.0 * k * py.dt * outward, np.zeros(3)])

    x, infos = _run_both(py, cp, py.resting_state(), wrench, 2000)
    lifted = [k for k, i in enumerate(infos) if i.normal_forces[2] < 1e-9 and i.normal_forces[0] > 1]
    assert lifted, "wheel 3 never lifted"
    critical = 10.0 * ee.edge_distances()[0] / ee.tip_height
    assert abs(2.0 * lifted[0] * py.dt - critical) / critical < 0.01


def test_sliding_block_with_friction_agrees():
    ee = EndEffector(0.2, 0.05, (90.0, 210.0, 330.0), rolling_angles_deg=(0.0, 0.0, 0.0))
    py, cp = _pair(SpatialPlant, ee, surface=FLOOR, contact=ContactParams(mu_roll=0.5, mu_lateral=0.5))
    x0 = py.resting_state()
    x0[7:10] = py.rotation(x0).T @ np.array([2.0, 0, 0])
    x, infos = _run_both(py, cp, x0, lambda k, x: np.zeros(6), 2000)
    expected = 2.0 ** 2 / (2 * 0.5 * 9.81)
    assert abs(x[0] - expected) / expected < 5e-3  # it slid to a stop: v0^2 / (2 mu g)
    assert any(2 in i.mode for i in infos) and infos[-1].mode.tolist() == [1, 1, 1]


@pytest.mark.parametrize("mode", ["rigid", "compliant"])
def test_planar_plant_agrees(mode):
    contact = ContactParams(mode=mode, stiffness=2e3, damping=30.0, mu_roll=0.3)
    py, cp = _pair(PlanarPlant, planar_two_wheel(), surface=CEILING, contact=contact)
    assert isinstance(cp, CompiledPlanarPlant)

    def wrench(k, x):  # push, a lateral force and a torque that unloads each wheel in turn
        return np.array([1.5 * np.sin(k * 4e-3), WEIGHT + 10.0, 1.2 * np.sin(k * 6e-3)])

    x, infos = _run_both(py, cp, py.resting_state(theta=0.05, standoff=0.002), wrench, 2000, PLANAR_SCALE)
    modes = {m for i in infos for m in i.mode}
    assert modes >= {0, 1, 2}, modes  # separated, sticking and sliding all visited


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), compliant=st.booleans())
@example(seed=40342, compliant=False)  # tumbles on one wheel, then rigid impacts
@example(seed=2248, compliant=False)  # a rigid LCP with two solutions (a repaired warm basis found the other)
def test_random_initial_states_agree(seed, compliant):
    rng = np.random.default_rng(seed)
    contact = ContactParams(mode="compliant" if compliant else "rigid", stiffness=2e4, damping=20.0,
                            mu_roll=rng.uniform(0.02, 0.8), mu_lateral=rng.uniform(0.02, 0.8))
    py, cp = _pair(SpatialPlant, three_wheel(), surface=FLOOR, contact=contact)
    x0 = py.resting_state(tilt=tuple(rng.uniform(-0.2, 0.2, 2)), standoff=rng.uniform(0, 0.01))
    x0[7:] = rng.normal(scale=[0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
    w = np.concatenate([rng.normal(scale=2.0, size=3), rng.normal(scale=0.2, size=3)])
    # Tumbling and repeated rigid impacts amplify round-off chaotically (numpy's and C's sums
    # differ in order), so whole trajectories from violent random states are compared as step
    # functions: both plants step from the same state, the Python trajectory's, every step.
    xp = x0
    for k in range(250):
        xn_p, ip = py.step(xp, w, k)
        xn_c, ic = cp.step(xp, w, k)
        _assert_agree(xn_p, xn_c, ip, ic, k, SPATIAL_SCALE, xp, xp, py.vehicle.mass, py.dt, 6)
        xp = xn_p


def test_stiff_monte_carlo_vehicle_lemke_agrees():
    # One vehicle of the sim_batched benchmark's Monte Carlo batch: stiff, lightly damped contact
    # and a small lateral load, so the wheels stick and slide and change friction facets while
    # the normal forces ring. With the warm start off, the compiled Lemke (condensed tableau, the
    # final basis solved as its z block) solves every step and must give the Python plant's.
    contact = ContactParams(mode="compliant", stiffness=(82571.0, 71028.0, 31369.0),
                            damping=(141.98, 131.68, 87.51), mu_roll=0.0915, mu_lateral=0.0709)
    py, cp = _pair(SpatialPlant, three_wheel(), surface=CEILING, contact=contact)
    cp.warm_start = False
    x0 = py.resting_state()
    w = np.array([-0.154, 0.176, WEIGHT + 9.3, 0.0, 0.0, 0.0])
    _run_both(py, cp, x0, lambda k, x: w, 400)
    assert cp.stats["lemke"] == 400 and cp.stats["pivots"] > 4000, cp.stats


@pytest.mark.slow
@pytest.mark.parametrize("angles", [(45.0, 135.0, 225.0, 315.0), (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)])
def test_four_and_six_wheels_compliant_agree(angles):
    # More wheels: larger warm bases (six wheels can exceed the reduced solve's 15 unknowns and
    # take the full basis system). Compliant contact only: with four or more rigid wheels the
    # normal impulses are statically indeterminate and the LCP has several solutions (the warm
    # start and Lemke may pick different ones, before and after the current solver alike).
    contact = ContactParams(mode="compliant", stiffness=3e3, damping=40.0, mu_roll=0.1, mu_lateral=0.08)
    py, cp = _pair(SpatialPlant, EndEffector(0.084, 0.3, angles), surface=CEILING, contact=contact)
    x0 = py.resting_state(tilt=(0.02, -0.03), standoff=0.001)

    def push(k, x):
        return np.array([0.6 * np.sin(k * 4e-3), 0.3, WEIGHT + 10.0, 0.0, 0.0, 0.1 * np.sin(k * 3e-3)])

    _run_both(py, cp, x0, push, 600)
    assert cp.stats["warm_accepted"] > 0.9 * cp.stats["warm_tried"]


# --- step_many, warm start, batches ----------------------------------------------------------
def _ceiling_push(mode="compliant", **kw):
    contact = ContactParams(mode=mode, stiffness=1e3, damping=40.0, **kw)
    return CompiledSpatialPlant(three_wheel(), surface=CEILING, contact=contact)


def test_step_many_is_n_single_steps():
    a, b = _ceiling_push(), _ceiling_push()
    x0 = a.resting_state(tilt=(0.03, -0.05), standoff=0.002)
    w = np.array([0.4, -0.2, WEIGHT + 10.0, 0.0, 0.05, 0.0])
    x = x0
    for k in range(300):
        x, info = a.step(x, w, k)
    y, info_many = b.step_many(x0, w, 300)
    np.testing.assert_array_equal(x, y)  # the same C step: bit for bit
    np.testing.assert_array_equal(info.contact_forces, info_many.contact_forces)
    assert b.stats["steps"] == 300


@pytest.mark.parametrize("mode", ["rigid", "compliant"])
def test_warm_start_changes_nothing_but_speed(mode):
    # Stick-slip: the lateral force swings across the friction limit mu (push) = 0.8 N and stays
    # below the tip-over limit (10 N x 0.042 m / 0.3 m = 1.4 N), so the basis changes (sticking
    # <-> sliding, the sliding direction turns) many times with all wheels pressed.
    warm = _ceiling_push(mode, mu_roll=0.08, mu_lateral=0.08)
    cold = _ceiling_push(mode, mu_roll=0.08, mu_lateral=0.08)
    cold.warm_start = False
    x0 = warm.resting_state()
    xw, xc = x0.copy(), x0.copy()
    seen = set()
    for k in range(3000):
        w = np.array([1.1 * np.sin(k * 4e-3), 0.4 * np.cos(k * 3e-3), WEIGHT + 10.0, 0.0, 0.0, 0.0])
        xw0, xc0 = xw, xc
        xw, iw = warm.step(xw, w, k)
        xc, ic = cold.step(xc, w, k)
        _assert_agree(xc, xw, ic, iw, k, SPATIAL_SCALE, xc0, xw0, warm.vehicle.mass, warm.dt, 6)
        if k > 500:
            assert np.all(iw.normal_forces > 1.0), k  # all wheels pressed, no tip-over
            seen.update(iw.mode.tolist())
    assert seen == {1, 2}  # sticking and sliding
    s_w, s_c = warm.stats, cold.stats
    assert s_c["warm_tried"] == 0 and s_c["lemke"] == s_c["lcp_steps"] == 3000
    assert s_w["warm_accepted"] >= 0.9 * s_w["warm_tried"]
    assert s_w["pivots"] < 0.2 * s_c["pivots"]


def test_batched_plant_equals_independent_single_steps():
    base = _ceiling_push()
    B = 7
    rng = np.random.default_rng(3)
    stiffness, damping = rng.uniform(5e2, 5e3, (B, 3)), rng.uniform(10, 60, B)
    mu = rng.uniform(0.03, 0.3, B)
    batch = BatchedPlant.from_arrays(base, stiffness=stiffness, damping=damping, mu_roll=mu,
                                     mu_lateral=mu, threads=2)
    singles = [CompiledSpatialPlant(three_wheel(), surface=CEILING,
                                    contact=dataclasses.replace(base.contact, stiffness=tuple(stiffness[b]),
                                                                damping=damping[b], mu_roll=mu[b], mu_lateral=mu[b]))
               for b in range(B)]
    X = np.stack([s.resting_state(tilt=(0.02 * b, -0.03), standoff=0.001) for b, s in enumerate(singles)])
    W = np.tile([0, 0, WEIGHT + 10.0, 0, 0, 0.0], (B, 1))
    W[:, :2] = rng.uniform(-1.0, 1.0, (B, 2))
    X0 = X.copy()
    # Instance 0 also against the Python plant, step by step.
    py = SpatialPlant(three_wheel(), surface=CEILING, contact=singles[0].contact)
    xp = X0[0].copy()
    xs, last = list(X), [None] * B
    for k in range(400):
        start_c, start_p = xs[0], xp
        X, info = batch.step(X, W, k)
        for b in range(B):
            xs[b], last[b] = singles[b].step(xs[b], W[b], k)
        xp, ip = py.step(xp, W[0], k)
        _assert_agree(xp, xs[0], ip, last[0], k, SPATIAL_SCALE, start_p, start_c, py.vehicle.mass, py.dt, 6)
    for b in range(B):  # the same C step on the same data: bit for bit
        np.testing.assert_array_equal(X[b], xs[b])
        np.testing.assert_array_equal(info.normal_forces[b], last[b].normal_forces)
        np.testing.assert_array_equal(info.contact_forces[b], last[b].contact_forces)
        np.testing.assert_array_equal(info.mode[b], last[b].mode)
    # run() (all steps in one call) and the thread count change nothing.
    one = BatchedPlant.from_arrays(base, stiffness=stiffness, damping=damping, mu_roll=mu, mu_lateral=mu,
                                   threads=1)
    Y, _ = one.run(X0, W, 400)
    np.testing.assert_array_equal(Y, X)


def test_friction_directions_pick_their_library_and_agree():
    # A library is built for one number of friction directions (its loops unrolled), or for any
    # when a batch's instances differ: the same IEEE operations either way, so a mixed batch
    # equals single plants on their own fixed-K libraries bit for bit, and a plant whose contact
    # is reassigned to another K moves to that K's library.
    base = _ceiling_push(mu_roll=0.08, mu_lateral=0.08)
    ks = np.array([4, 8, 6, 4])
    batch = BatchedPlant.from_arrays(base, friction_directions=ks, threads=2)
    assert batch._model.k_fixed == 0
    singles = [_ceiling_push(mu_roll=0.08, mu_lateral=0.08, friction_directions=int(k)) for k in ks]
    assert [s._model.k_fixed for s in singles] == ks.tolist()
    assert len({s.library for s in singles} | {batch._model.path}) == 4
    py = SpatialPlant(three_wheel(), surface=CEILING, contact=singles[0].contact)
    x0 = singles[0].resting_state(tilt=(0.02, -0.03), standoff=0.001)
    X, xs, xp = np.tile(x0, (len(ks), 1)), [x0] * len(ks), x0
    for k in range(300):
        W = np.array([1.1 * np.sin(k * 4e-3), 0.4 * np.cos(k * 3e-3), WEIGHT + 10.0, 0.0, 0.0, 0.0])
        start_p, start_c = xp, xs[0]
        X, _ = batch.step(X, W, k)
        for b, s in enumerate(singles):
            xs[b], info = s.step(xs[b], W, k)
            if b == 0:
                xp, ip = py.step(xp, W, k)
                _assert_agree(xp, xs[0], ip, info, k, SPATIAL_SCALE, start_p, start_c, py.vehicle.mass, py.dt, 6)
    np.testing.assert_array_equal(X, np.stack(xs))
    # Reassigned to 8 directions: plant 0 now steps as plant 1 does.
    singles[0].contact = singles[1].contact
    singles[0].reset_warm_start(), singles[1].reset_warm_start()
    ya, _ = singles[0].step_many(x0, W, 50)
    yb, _ = singles[1].step_many(x0, W, 50)
    np.testing.assert_array_equal(ya, yb)
    assert singles[0].library == singles[1].library


def test_batched_plant_returns_fresh_arrays_and_leaves_inputs_alone():
    """run() copies through fixed C buffers: what it returned earlier must not change with later
    calls, its inputs must not be written, and a shared wrench broadcasts."""
    batch = BatchedPlant([_ceiling_push()] * 3, threads=1)
    X0 = batch.resting_state()
    X0_copy = X0.copy()
    w = np.array([0, 0, WEIGHT + 10.0, 0, 0, 0])
    X1, i1 = batch.step(X0, w, 0)
    f1, X1_copy = i1.normal_forces.copy(), X1.copy()
    assert i1.normal_forces.shape == (3, 3) and i1.friction_forces.shape == (3, 3, 2)
    assert i1.contact_forces.shape == (3, 3, 3) and i1.mode.dtype == np.int64
    X2, i2 = batch.step(X1, np.tile(w, (3, 1)) * 1.5, 1)
    np.testing.assert_array_equal(X0, X0_copy)
    np.testing.assert_array_equal(X1, X1_copy)
    np.testing.assert_array_equal(i1.normal_forces, f1)
    assert not np.array_equal(i2.normal_forces, f1)
    assert X2 is not X1 and not np.shares_memory(X2, X1)
    with pytest.raises(ValueError, match="W: expected shape"):
        batch.step(X2, np.zeros(5))
    with pytest.raises(ValueError, match="X: expected shape"):
        batch.step(X2[:2], w)


def _batch_in_child(queue):
    batch = BatchedPlant([_ceiling_push()] * 8, threads=2)
    X, _ = batch.run(batch.resting_state(), [0, 0, WEIGHT + 10.0, 0, 0, 0], 300)
    queue.put(X)


def test_batched_plant_threads_work_after_fork():
    import multiprocessing

    batch = BatchedPlant([_ceiling_push()] * 8, threads=2)
    X, _ = batch.run(batch.resting_state(), [0, 0, WEIGHT + 10.0, 0, 0, 0], 300)  # the pool exists now
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_batch_in_child, args=(queue,))
    child.start()
    Y = queue.get(timeout=60)
    child.join(timeout=60)
    assert child.exitcode == 0
    np.testing.assert_array_equal(X, Y)


def test_avx2_and_baseline_builds_agree_bit_for_bit():
    a, b = _ceiling_push("rigid", mu_roll=0.08, mu_lateral=0.08), _ceiling_push("rigid", mu_roll=0.08, mu_lateral=0.08)
    if "avx2" not in a._model.isas:
        pytest.skip("no AVX2 on this CPU")
    a.isa, b.isa = "default", "avx2"
    x = y = a.resting_state(tilt=(0.03, -0.04), standoff=0.002)
    for k in range(1000):
        w = np.array([1.1 * np.sin(k * 4e-3), 0.4, WEIGHT + 10.0, 0.0, 0.0, 0.1])
        x, ia = a.step(x, w, k)
        y, ib = b.step(y, w, k)
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(ia.contact_forces, ib.contact_forces)
    assert a.stats == b.stats and a.stats["lemke"] > 0


def test_the_compiled_model_is_the_plants_packed_function():
    # Everything the plant bakes into its model terms counts, dt included (the midpoint
    # Coriolis bias): two plants differing only in dt get their own compiled terms.
    x = None
    for dt in (1e-3, 5e-4):
        py, cp = _pair(SpatialPlant, three_wheel(), surface=CEILING, dt=dt)
        x = py.resting_state(standoff=0.01) if x is None else x
        x[7:] = [0.1, -0.2, 0.05, 3.0, -2.0, 5.0]  # spinning: the bias depends on dt
        xp, ip = py.step(x, np.zeros(6), 0)
        xc, ic = cp.step(x, np.zeros(6), 0)
        np.testing.assert_allclose(xc, xp, rtol=1e-13, atol=1e-15)


def test_reassigned_contact_takes_effect_as_in_the_python_plant():
    py, cp = _pair(SpatialPlant, three_wheel(), surface=CEILING)
    x = py.resting_state()
    w = np.array([0, 0, WEIGHT + 10.0, 0, 0, 0])
    for plant in (py, cp):
        plant.contact = ContactParams(mode="compliant", stiffness=2e3, damping=30.0)
    xp, xc = x, x
    for k in range(200):
        xp, ip = py.step(xp, w, k)
        xc, ic = cp.step(xc, w, k)
    np.testing.assert_allclose(xc, xp, rtol=1e-9, atol=1e-12)
    assert ic.gaps.min() < -1e-3  # compliant now


def test_limits_are_checked():
    with pytest.raises(ValueError, match="up to 8"):
        _ceiling_push(friction_directions=10)
    with pytest.raises(ValueError, match="up to 6 wheels"):
        CompiledSpatialPlant(EndEffector(0.1, 0.3, tuple(range(0, 360, 45))), surface=CEILING)


def test_batched_plant_from_plants_checks_compatibility():
    a = _ceiling_push()
    b = SpatialPlant(three_wheel(), surface=CEILING, contact=ContactParams(mode="rigid"))
    batch = BatchedPlant([a, b])
    X = np.stack([a.resting_state(), b.resting_state()])
    W = np.array([[0, 0, WEIGHT + 10.0, 0, 0, 0]] * 2)
    Y, info = batch.run(X, W, 2000)
    np.testing.assert_allclose(info.normal_forces, 10.0 / 3, rtol=1e-6)
    assert np.all(info.gaps[1] > -1e-9) and np.all(info.gaps[0] < -1e-3)  # rigid vs compliant
    with pytest.raises(ValueError, match=r"plants\[1\].dt"):  # a batch shares its time grid
        BatchedPlant([a, SpatialPlant(three_wheel(), surface=CEILING, dt=5e-4)])
    # Vehicle and surface are inputs of the model terms: a batch may mix them, each instance
    # stepping as its own plant does.
    heavy = CompiledSpatialPlant(three_wheel(), Vehicle(mass=5.0, com_offset=(0.01, 0.0, 0.0)), surface=FLOOR)
    mixed = BatchedPlant([a, heavy])
    X = np.stack([a.resting_state(standoff=0.001), heavy.resting_state(standoff=0.001)])
    np.testing.assert_array_equal(mixed.resting_state(standoff=0.001), X)
    Y, _ = mixed.run(X, W, 50)
    for i, single in enumerate((a, heavy)):
        single.reset_warm_start()
        y, _ = single.step_many(X[i], W[i], 50)
        np.testing.assert_array_equal(Y[i], y)
    with pytest.raises(ValueError, match=r"X: expected shape"):
        batch.step(X[:1], W)


# --- failures --------------------------------------------------------------------------------
def test_non_finite_velocity_fails_like_the_python_plant():
    py, cp = _pair(SpatialPlant, three_wheel(), surface=CEILING)
    x = py.resting_state()
    x[9] = np.nan
    w = np.array([0, 0, WEIGHT + 10.0, 0, 0, 0])
    with pytest.raises(SimulationError) as ref:
        py.step(x, w, 7)
    with pytest.raises(SimulationError, match=r"step 7 \(t = 0.007 s\): contact LCP failed at state") as got:
        cp.step(x, w, 7)
    _assert_same_failure(ref.value, got.value)
    with pytest.raises(SimulationError, match="step 7: non-finite actuation wrench"):
        cp.step(py.resting_state(), [np.nan, 0, 0, 0, 0, 0], 7)


def _assert_same_failure(ref: SimulationError, got: SimulationError):
    r, g = ref.__cause__, got.__cause__
    assert isinstance(g, lcp_module.LCPError)
    assert g.M.shape == r.M.shape and g.q.shape == r.q.shape
    np.testing.assert_allclose(g.M, r.M, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(g.q, r.q, rtol=1e-12, atol=1e-15)  # NaN where the Python one has NaN
    assert str(g).split("\nM =")[0] == str(r).split("\nM =")[0]  # the same message and attempts
    head = str(got).removeprefix("instance 1: ")
    assert head.split(": ", 1)[0] == str(ref).split(": ", 1)[0]  # "step k (t = ...)"


def test_solver_failure_raises_with_the_problem_data(monkeypatch):
    py, cp = _pair(SpatialPlant, three_wheel(), surface=CEILING, contact=ContactParams(mode="compliant"))
    x = py.resting_state(standoff=-0.001)
    w = np.array([0, 0, WEIGHT + 10.0, 0, 0, 0])
    # Starve Lemke of pivots in both plants: every attempt, and the reduced fallback, fails.
    monkeypatch.setattr(lcp_module, "lemke", functools.partial(lcp_module.lemke, max_iterations=1))
    with pytest.raises(SimulationError) as ref:
        py.step(x, w, 3)
    cp.warm_start = False
    cp.lemke_max_iterations = 1
    with pytest.raises(SimulationError, match="step 3 .*contact LCP failed") as got:
        cp.step(x, w, 3)
    assert "iteration limit reached" in str(got.value)
    _assert_same_failure(ref.value, got.value)
    # In a batch: the failing instance is named, with the same data.
    batch = BatchedPlant([cp, cp])
    batch.warm_start = False
    batch._params[1, cp._model.P["MAXIT"]] = 1
    with pytest.raises(SimulationError, match=r"instance 1: step 3 .*contact LCP failed") as bat:
        batch.step(np.stack([x, x]), w, 3)
    _assert_same_failure(ref.value, bat.value)
