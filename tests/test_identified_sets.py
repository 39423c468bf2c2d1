"""The synthesis's identified sets: widening, sources, the friction cross-check, the push shortfall.

The slow test builds logs with symslide's closed loop whose friction and thrust shortfall are
known, and checks that the identified ranges contain them.
"""

import numpy as np
import pytest

import symslide as ss
from symslide.discrepancy.checks import check_nuisance, direct_estimates
from symslide.discrepancy.results import Effect
from symslide.synthesis.identified import STRESS, IdentifiedRange, _friction, identify_sets, widen


@pytest.mark.parametrize("estimate, ci, factor, floor, expected", [
    (0.04, (0.039, 0.041), 2.0, 0.1, (0.036, 0.044)),   # the floor wins
    (0.04, (0.03, 0.05), 2.0, 0.1, (0.02, 0.06)),       # the widened interval wins
    (0.04, (0.035, 0.041), 1.0, 0.0, (0.035, 0.041)),   # factor 1, no floor: the interval itself
])
def test_widen_linear(estimate, ci, factor, floor, expected):
    assert widen(estimate, ci, factor, floor) == pytest.approx(expected)


def test_widen_log_scale_is_multiplicative():
    lo, hi = widen(2000.0, (1000.0, 3000.0), 2.0, 0.0, log_scale=True)
    assert lo == pytest.approx(500.0) and hi == pytest.approx(4500.0)
    lo, hi = widen(2000.0, (1990.0, 2010.0), 2.0, 0.25, log_scale=True)
    assert lo == pytest.approx(1600.0) and hi == pytest.approx(2500.0)


@pytest.fixture(scope="module")
def experiment():
    return ss.data.virtual_experiment()


def test_virtual_experiment_sets_without_the_contact_fit(experiment):
    sets = identify_sets(experiment, fit_contact=False)
    mu = sets.ranges["mu"]
    assert mu.lo < mu.ci[0] <= mu.estimate <= mu.ci[1] < mu.hi
    assert "FT lateral/axial force while sliding" in mu.source and "widened x2" in mu.source
    # The thrust along z_B falls short by about a quarter of the 10 N push (the FT reads ~7.7 N).
    short = sets.ranges["push_shortfall"]
    axial = np.median(-experiment["ft_fz"][experiment.t > 8.0])
    assert short.estimate == pytest.approx(10.0 - axial, abs=0.3)
    assert short.lo < short.estimate < short.hi
    assert set(sets.overrides()) == {"mu"}
    assert any("not fitted" in n for n in sets.notes)
    out = sets.sets()
    assert set(out) == {"identified", "stress"} and set(out["stress"]) == set(STRESS)
    for group in out.values():
        for entry in group.values():
            assert entry["lo"] <= entry["hi"] and entry["source"]


@pytest.mark.parametrize("fitted, ci, word", [(0.041, [0.035, 0.045], "agrees with the direct estimate"),
                                              (0.019, [0.012, 0.026], "DISAGREES")])
def test_friction_fit_is_checked_against_the_direct_estimate(experiment, fitted, ci, word):
    # The discrepancy workflow's check of a friction fit (the nuisance checks of its JSON).
    fit = Effect(name="friction", parameters={"mu": fitted}, units={"mu": "1"}, ci={"mu": ci}, nominal={},
                 pinned=[], pinned_at_bound={}, at_bound={}, identifiability={}, fit={})
    [check] = check_nuisance([fit], direct_estimates(experiment, None))
    r = _friction(experiment, check, 2.0, 0.1)
    assert isinstance(r, IdentifiedRange)
    assert len(r.checks) == 1 and word in r.checks[0] and f"fitted {fitted:.4g}" in r.checks[0]
    assert r.estimate == pytest.approx(0.04, abs=0.002)  # the direct one is used either way


@pytest.mark.slow
def test_known_friction_and_shortfall_are_inside_the_identified_sets():
    from symslide.loop import simulate_batch

    base = ss.load_scenario("ceiling-push-3wheel")
    cases = [(0.03, 0.0), (0.06, 1.5), (0.04, -1.0)]  # (mu, the low level's f_z error: a shortfall if > 0)
    scenarios = [base.replace(contact={"mu_roll": mu, "mu_lateral": mu}, scenario={"duration": 10.0},
                              uncertainty={"source": "constant", "bias": [0.0, 0.0, short, 0.0, 0.0, 0.0]})
                 for mu, short in cases]
    for (mu, short), res in zip(cases, simulate_batch(scenarios)):
        assert res.summary["status"] == "completed"
        sets = identify_sets(res.log)
        r_mu, r_short = sets.ranges["mu"], sets.ranges["push_shortfall"]
        assert r_mu.lo <= mu <= r_mu.hi and abs(r_mu.estimate - mu) <= 0.1 * mu, (mu, r_mu)
        assert r_short.estimate == pytest.approx(short, abs=0.2), (short, r_short)
        # ... and the surface receives the reference minus it.
        axial = np.median(-res.log["ft_fz"][res.log.t > 5.0])
        assert axial == pytest.approx(10.0 - r_short.estimate, abs=0.2)
        # The preset's 20 ms actuator lag is not in the nuisance-only model, whose stiffness fit then
        # disagrees with the static penetration: the direct estimate is used, the damping dropped.
        k = sets.ranges["stiffness"]
        assert k.lo <= 1000.0 <= k.hi, k
        if "damping" not in sets.ranges:
            assert "static penetration" in k.source and "disagreed" in k.source


def test_doctests_run():
    import doctest

    from symslide.synthesis import identified

    failed, attempted = doctest.testmod(identified)
    assert attempted > 0 and failed == 0


@pytest.mark.slow
def test_anisotropic_friction_is_identified_as_the_mean_on_the_120_degree_layout():
    """The set is the measured effective friction, sampled isotropic: check that the simulator's
    anisotropic law on three wheels at 120 deg slides on (mu_roll + mu_lateral) / 2, which is what an
    isotropic mu = measured reproduces (and not on mu_lateral alone)."""
    from symslide.friction import sliding_friction
    from symslide.loop import simulate_batch

    base = ss.load_scenario("ceiling-push-3wheel")
    cases = [(0.02, 0.06), (0.06, 0.02)]
    scenarios = [base.replace(contact={"mu_roll": r, "mu_lateral": lat}, scenario={"duration": 10.0},
                              uncertainty={"source": "constant", "bias": [0.0] * 6}) for r, lat in cases]
    for (r, lat), res in zip(cases, simulate_batch(scenarios)):
        mu = sliding_friction(res.log).mu
        assert mu == pytest.approx(0.5 * (r + lat), rel=0.1), (r, lat, mu)
