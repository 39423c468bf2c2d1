"""Robust synthesis: sets, the scenario bound, the certificate's interval, and toy sets with known answers."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from symslide.geometry import preset
from symslide.synthesis import RobustTuner, UncertaintySets, clopper_pearson, scenario_bound
from symslide.synthesis.robust import margins, stationary_covariance


def point_sets(**kw):
    """A set reduced to one model (every range a point), no wrench uncertainty."""
    base = dict(stiffness=(1e4, 1e4), damping_ratio=(0.5, 0.5), mu=(0.05, 0.05), mass_scale=(1.0, 1.0),
                inertia_scale=(1.0, 1.0), com_offset_xy=0.0, com_offset_z=0.0, actuator_lag=(0.02, 0.02),
                pressure_delay_steps=(0, 0), pressure_gain=(1.0, 1.0), pressure_bias=(0.0, 0.0),
                push_force=(12.0, 12.0), a_max=(0.5, 0.5))
    base.update(kw)
    return UncertaintySets(**base)


def test_scenario_bound_matches_the_binomial_tail():
    from math import comb

    S, eps, d = 200, 0.05, 3
    exact = sum(comb(S, i) * eps ** i * (1 - eps) ** (S - i) for i in range(d))
    assert scenario_bound(S, eps, d) == pytest.approx(exact, rel=1e-9)
    assert scenario_bound(1000, 0.02, 3) < scenario_bound(500, 0.02, 3) < 1e-2


def test_clopper_pearson_known_values():
    lo, hi = clopper_pearson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 10), rel=1e-9)
    lo, hi = clopper_pearson(5, 10)
    assert lo < 0.5 < hi and lo == pytest.approx(1 - hi, rel=1e-9)


def test_sets_reject_bad_ranges():
    with pytest.raises(ValueError, match="sets.stiffness"):
        UncertaintySets(stiffness=(1e5, 1e3))
    with pytest.raises(ValueError, match="sets.wrench_bias"):
        UncertaintySets(wrench_bias=(0.0, 1.0))
    with pytest.raises(ValueError, match="sets.wrench_model"):
        UncertaintySets(wrench_model="gaussian")


def test_identified_sets_record_their_sources():
    sets = UncertaintySets.identified()
    d = sets.to_dict()
    assert "identified" in d["wrench_bias"]["source"]
    assert d["wrench_bias"]["value"][2] > 1.0  # the virtual experiment's axial error, about 2.3 N
    assert all(v["source"] for v in d.values())


def test_one_point_set_recovers_the_grid_optimum():
    """Ten copies of one model: the program's answer is the brute-force optimum over admissible k_n."""
    tuner = RobustTuner(sets=point_sets(), n_scenarios=10, filters=(0.0,), sequential_passes=1).fit()
    best = tuner.best_
    L = best["linear_models"]
    k_max = best["stable_gain"] / tuner.gain_margin
    assert tuner.k_n_ <= k_max * (1 + 1e-6)
    grid = np.linspace(1e-3, k_max, 60)
    brute = max(margins(L, k, tuner.horizon, 1.0)["margin"].min() for k in grid)
    assert tuner.worst_case_margin_ == pytest.approx(brute, abs=0.02)
    assert np.ptp(best["final"]["margin"]) < 1e-9  # identical models
    # A grid of gains in one call (one gain per repeated model) equals one call per gain.
    from symslide.synthesis.robust import subset

    ks = grid[::15]
    one = np.stack([margins(L, k, 50, 1.0)["f_low"][:2] for k in ks]).reshape(-1, 3)
    rep = subset(L, np.tile([0, 1], len(ks)))
    assert np.allclose(margins(rep, np.repeat(ks, 2), 50, 1.0)["f_low"], one, rtol=0, atol=1e-12)


def test_rigid_limit_toy_set_recovers_the_static_gain_bound():
    """Stiff, critically damped contact and a fast actuator: the admissible gain is r_d / sqrt(3)."""
    sets = point_sets(stiffness=(1e7, 1e7), damping_ratio=(1.0, 1.0), actuator_lag=(1e-4, 1e-4))
    tuner = RobustTuner(sets=sets, n_scenarios=10, filters=(0.0,), sequential_passes=1).fit()
    r_d = np.linalg.norm(preset("3-wheel").contact_points[0, :2])
    assert tuner.best_["stable_gain"] == pytest.approx(r_d / np.sqrt(3), rel=0.05)
    assert tuner.stability_margin_ >= tuner.gain_margin * (1 - 1e-3)


def test_stiffer_contact_lowers_the_tuned_gain():
    soft = RobustTuner(sets=point_sets(stiffness=(2e3, 2e3)), n_scenarios=10, filters=(0.0,),
                       sequential_passes=1).fit()
    stiff = RobustTuner(sets=point_sets(stiffness=(1e5, 1e5), damping_ratio=(0.1, 0.1)), n_scenarios=10,
                        filters=(0.0,), sequential_passes=1).fit()
    assert stiff.best_["stable_gain"] < soft.best_["stable_gain"]
    assert stiff.k_n_ < soft.k_n_


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), rho=st.floats(0.1, 0.999), n=st.integers(1, 8))
def test_stationary_covariance_solves_the_discrete_lyapunov_equation(seed, rho, n):
    """Batched doubling against scipy's solver, down to slow modes (spectral radius 0.999)."""
    from scipy.linalg import solve_discrete_lyapunov

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, n, n))
    A *= rho / np.abs(np.linalg.eigvals(A)).max(axis=1)[:, None, None]
    B = rng.normal(size=(3, n, 2))
    Q = B @ B.transpose(0, 2, 1)
    P = stationary_covariance(A, Q)
    for a, q, p in zip(A, Q, P):
        ref = solve_discrete_lyapunov(a, q)
        assert np.allclose(p, ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
    unstable = stationary_covariance(A * 1.01 / rho, Q)
    assert np.all(np.isinf(unstable))


def test_margin_budget_adds_up_and_the_friction_couple_is_bounded():
    """margin = f* - box - slide reversal - noise - delta_F for the worst wheel; the couple of
    sliding never exceeds the friction bound mu F h, and the lateral wrench noise is not counted
    again as noise (it can tip the vehicle only through that friction)."""
    sets = UncertaintySets.identified(mu=(0.04, 0.1), a_max=(0.05, 2.5))
    tuner = RobustTuner(sets=sets, n_scenarios=12, filters=(0.0,), sequential_passes=1).fit()
    b = tuner.to_dict()["margin_budget"]
    for part in ("at_k_n", "k_low", "k_high"):
        e = b[part]
        assert e["margin"] == pytest.approx(e["f_star"] - e["box"] - e["slide_reversal"] - e["noise"] - e["delta_F"],
                                            abs=1e-9)
        assert 0.0 <= e["noise_pressure"] <= e["noise"] + 1e-12
    assert b["at_k_n"]["margin"] == pytest.approx(tuner.worst_case_margin_, abs=1e-9)
    assert 0.0 <= b["models_holding"] <= 1.0
    s = tuner.samples_
    dist = sets.disturbance(s, preset("3-wheel"))
    bound = 0.3 * s.column("mu_lateral") * s.column("push_force")
    assert np.all(dist.slide[:, 3] <= bound + 1e-12)
    assert np.any(dist.slide[:, 3] < bound)  # a slow slide reacts less than the friction limit
    assert dist.ar_phi[:2].tolist() == [0.0, 0.0] and np.all(dist.ar_innovation_cov[:2] == 0)


@pytest.mark.slow
def test_tune_cli_writes_the_issue_shape(tmp_path):
    from symslide.cli import main

    out = tmp_path / "tune.json"
    assert main(["tune", "--quick", "--scenarios", "60", "--monte-carlo", "2", "--json", str(out),
                 "--report", str(tmp_path / "report"), "--quiet"]) == 0
    d = json.loads(out.read_text())
    for key, kind in [("k_n", float), ("tau_max", float), ("worst_case_margin", float), ("stability_margin", float),
                      ("scenarios", int), ("epsilon", float), ("beta", float), ("seconds", float)]:
        assert isinstance(d[key], kind), key
    mc = d["monte_carlo"]
    assert mc["runs"] == 2 and mc["baseline_k_n"] == 0.5 and len(mc["ci"]) == 2
    assert 0.0 <= mc["violation_rate"] <= 1.0 and 0.0 <= mc["baseline_violation_rate"] <= 1.0
    page = (tmp_path / "report" / "index.html").read_text()
    for fig in ("stability-region.png", "margins.png", "worst-case.png"):
        assert fig in page and (tmp_path / "report" / fig).is_file()


def test_tune_cli_rejects_bad_counts(capsys):
    from symslide.cli import main

    assert main(["tune", "--scenarios", "3", "--monte-carlo", "0"]) != 0
    assert "--scenarios" in capsys.readouterr().err
