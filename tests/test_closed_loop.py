"""The closed loop from the model: equilibrium, exact sampled linearization, known stability limits."""

import numpy as np
import pytest

from symslide.geometry import preset
from symslide.sim.scenario import load_scenario
from symslide.synthesis.closed_loop import THETA, LinearizationError, LoopParameters, SampledLoop


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper-3wheel")


@pytest.fixture(scope="module")
def loop(scenario):
    return SampledLoop(LoopParameters.from_scenario(scenario))


def theta(scenario, **kw):
    return LoopParameters.from_scenario(scenario, **kw).theta()


def stability_bound(lin, hi=2.0, radius=1.0, tol=1e-4):
    """Smallest k_n > 0 with spectral radius >= radius (bisection after a scan)."""
    ks = np.linspace(1e-3, hi, 200)
    rho = np.array([lin.spectral_radius(k) for k in ks])
    if not (rho >= radius).any():
        return np.inf
    j = int(np.argmax(rho >= radius))
    lo, up = ks[j - 1], ks[j]
    while up - lo > tol:
        mid = (lo + up) / 2
        lo, up = (mid, up) if lin.spectral_radius(mid) < radius else (lo, mid)
    return up


def rigid_limit_bound(points):
    """k_n bound of the rigid limit from statics alone: the torque k_n sum e_i n_i is met at once by
    a new normal-force split, so the loop gain per sample is k_n times this map's spectral radius."""
    n = len(points)
    B = np.vstack([np.ones(n), -points[:, 1], points[:, 0]])  # sum f, moments about x and y of -f z_B
    dirs = []
    for i in range(n):
        d = points[(i + 1) % n] - points[i]
        d[2] = 0
        dirs.append(np.cross([0, 0, 1], d) / np.linalg.norm(d))
    cols = []
    for tau in np.eye(2):
        df = np.linalg.solve(B, np.array([0, -tau[0], -tau[1]]))
        e = np.array([df[(i + 1) % n] - df[i] for i in range(n)])
        cols.append((e[:, None] * np.array(dirs)).sum(0)[:2])
    return 1.0 / np.max(np.abs(np.linalg.eigvals(np.column_stack(cols))))


def test_equilibrium_carries_the_push_evenly(loop, scenario):
    xi, fn = loop.equilibria(np.stack([theta(scenario, stiffness=k) for k in (1e3, 1e4, 1e5)]))
    assert fn.shape == (3, 3)
    np.testing.assert_allclose(fn, scenario.reference.push_force / 3, rtol=1e-6)


def test_equilibrium_with_com_offset_balances_moments(scenario):
    sc = scenario.replace(vehicle={"com_offset": [0.01, -0.006, 0.0]})
    loop = SampledLoop(LoopParameters.from_scenario(sc))
    _, fn = loop.equilibria(loop.params.theta()[None])
    assert fn.sum() == pytest.approx(sc.reference.push_force, rel=1e-3)
    assert np.ptp(fn) > 0.05  # the offset loads the wheels unevenly


def test_exact_discretization_matches_the_rk4_map(loop, scenario):
    """The exact ZOH linearization and the Jacobian of the nonlinear RK4 period map agree."""
    import casadi as ca

    th = theta(scenario, stiffness=1e4, damping=20.0)
    lin = loop.linearize(th[None], k_n=0.5)[0]
    xi, _ = loop.equilibria(th[None], k_n=0.5)
    _, q0 = loop._rest
    z = np.asarray(loop.newton(xi[0], q0, np.zeros(6), 0.5, loop.reference(), th)[2]).ravel()
    zs, k = ca.MX.sym("z", loop.nz), ca.MX.sym("k")
    step = loop.rk4_step(z=zs, d=np.zeros(6), k_n=k, v=np.zeros(3), ref=loop.reference(), theta=th)["z_next"]
    jac = ca.Function("J", [zs, k], [ca.jacobian(step, zs)])
    for k_n in (0.05, 0.3, 0.5):
        rho_rk4 = np.max(np.abs(np.linalg.eigvals(np.asarray(jac(z, k_n)))))
        assert lin.spectral_radius(k_n) == pytest.approx(rho_rk4, abs=2e-3)


def test_rigid_limit_recovers_the_static_gain_bound(scenario):
    """Stiff, well-damped contact and a fast actuator: instability at the analytic rigid-limit k_n."""
    points = preset("3-wheel").contact_points
    bound = rigid_limit_bound(points)
    assert bound == pytest.approx(np.linalg.norm(points[0, :2]) / np.sqrt(3), rel=1e-9)  # r_d / sqrt(3)
    k = 1e7
    c = 2.0 * np.sqrt(k * scenario.vehicle.mass / 3)
    loop = SampledLoop(LoopParameters.from_scenario(scenario, stiffness=k, damping=c, actuator_lag=1e-4))
    lin = loop.linearize(k_n=0.01)[0]
    assert stability_bound(lin, hi=0.2) == pytest.approx(bound, rel=0.05)


def test_design_finding_stiff_contact_destabilizes_the_paper_gain(loop, scenario):
    soft, stiff = loop.linearize(np.stack([theta(scenario, stiffness=1e3, damping=40.0),
                                           theta(scenario, stiffness=1e5, damping=20.0)]))
    assert soft.spectral_radius(0.5) < 1.0
    assert stiff.spectral_radius(0.5) > 1.0
    assert stiff.spectral_radius(0.02) < 1.0


def test_pressure_filter_and_delay_change_the_bound(scenario):
    """A pressure delay lowers the admissible gain; a filter trades soft-contact for stiff-contact margin."""
    th = [dict(stiffness=1e3, damping=10.0), dict(stiffness=1e5, damping=20.0)]
    bounds = {}
    for tf, delay in [(0.0, 0), (0.0, 3), (0.05, 0)]:
        loop = SampledLoop(LoopParameters.from_scenario(scenario, pressure_filter=tf, pressure_delay_steps=delay))
        lins = loop.linearize(np.stack([theta(scenario, pressure_filter=tf, **t) for t in th]), k_n=0.01)
        bounds[tf, delay] = [stability_bound(lin) for lin in lins]
    assert bounds[0.0, 3][1] < bounds[0.0, 0][1]
    assert bounds[0.05, 0][0] < bounds[0.0, 0][0]
    assert bounds[0.05, 0][1] > bounds[0.0, 0][1]


def test_errors_name_the_problem(scenario):
    with pytest.raises(ValueError, match="geometry.n_wheels"):
        SampledLoop(LoopParameters(geometry=preset("planar")))
    with pytest.raises(ValueError, match="controller.rate_hz"):
        SampledLoop(LoopParameters.from_scenario(scenario, rate_hz=300.0))
    loop = SampledLoop(LoopParameters.from_scenario(scenario))
    th = theta(scenario)
    th[THETA.index("push_force")] = 1.0  # 1/3 N per wheel: below delta_F, no full contact to linearize
    with pytest.raises(LinearizationError, match="without full contact"):
        loop.equilibria(th[None])


@pytest.mark.slow
def test_equilibrium_matches_the_complementarity_simulator():
    """Independent engine: the LCP plant's steady normal forces under a static push with a CoM offset."""
    from symslide.loop.python import simulate

    sc = load_scenario("ceiling-push-3wheel").replace(
        scenario={"duration": 4.5}, reference={"slide_start": 100.0},
        vehicle={"com_offset": [0.01, -0.006, 0.0]}, sensors={"pressure_noise": 0.0})
    result = simulate(sc, plant="compiled")
    assert result.error is None
    d = result.log.data
    late = d["t"] > 4.0
    sim = np.array([d[f"true_fn_{i}"][late].mean() for i in (1, 2, 3)])
    loop = SampledLoop(LoopParameters.from_scenario(sc))
    _, fn = loop.equilibria(loop.params.theta()[None])
    np.testing.assert_allclose(fn[0], sim, rtol=0.01)
