"""Issue 16's synthesis: the margin stated two ways, the cancelled couple, the certificate's tallies, the JSON."""

import json
from math import comb

import numpy as np
import pytest

from symslide.geometry import preset
from symslide.synthesis import RobustTuner, UncertaintySets, clopper_pearson
from symslide.synthesis.certify import CAUSES, MonteCarlo, cause, tally
from symslide.synthesis.robust import discarding_bound, discarding_epsilon, scenario_bound


def one_model(**kw):
    """A set reduced to one model: every range a point, no wrench uncertainty, no pressure noise."""
    base = dict(stiffness=(1e4, 1e4), damping_ratio=(0.5, 0.5), mu=(0.05, 0.05), mass_scale=(1.0, 1.0),
                inertia_scale=(1.0, 1.0), com_offset_xy=0.0, com_offset_z=0.0, actuator_lag=(0.02, 0.02),
                pressure_delay_steps=(0, 0), pressure_gain=(1.0, 1.0), pressure_bias=(0.0, 0.0),
                push_force=(12.0, 12.0), a_max=(2.5, 2.5), pressure_noise=0.0)
    base.update(kw)
    return UncertaintySets(**base)


@pytest.mark.parametrize("N, k, eps, d, hand", [
    (500, 5, 0.05, 3, 0.000341631217824595),  # 21 * sum_{i<8} C(500, i) 0.05^i 0.95^(500-i)
    (200, 1, 0.05, 2, 0.004672588380127797),  # 2 * (0.95^200 + 200 0.05 0.95^199 + C(200, 2) 0.05^2 0.95^198)
])
def test_discarding_bound_against_hand_values(N, k, eps, d, hand):
    assert discarding_bound(N, k, eps, d) == pytest.approx(hand, rel=1e-9)
    by_formula = comb(k + d - 1, k) * sum(comb(N, i) * eps ** i * (1 - eps) ** (N - i) for i in range(k + d))
    assert discarding_bound(N, k, eps, d) == pytest.approx(by_formula, rel=1e-9)


def test_discarding_reduces_to_the_scenario_bound_and_inverts():
    assert discarding_bound(1000, 0, 0.02, 3) == pytest.approx(scenario_bound(1000, 0.02, 3), rel=1e-12)
    eps = discarding_epsilon(1000, 4, 1e-3, 3)
    assert discarding_bound(1000, 4, eps, 3) == pytest.approx(1e-3, rel=1e-6)
    assert discarding_epsilon(1000, 0, 1e-3, 3) < eps < discarding_epsilon(1000, 20, 1e-3, 3)
    assert discarding_bound(100, 2, 0.05, 3) == 1.0  # the sum times C(4, 2) exceeds one: no statement
    assert discarding_epsilon(20, 18, 1e-3, 3) == 1.0  # k + d - 1 >= N: beta = C(20, 18) whatever eps


@pytest.mark.parametrize("k, n", [(0, 500), (3, 500), (17, 60), (500, 500), (1, 1)])
def test_clopper_pearson_equals_scipy_exact(k, n):
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    assert clopper_pearson(k, n) == pytest.approx([ci.low, ci.high], rel=1e-9, abs=1e-15)


def test_one_model_with_the_couple_cancelled_has_the_analytic_margin():
    """No noise, no bias, centred CoM: the lowest wheel carries F / 3 in the equilibrium; with the
    feedforward h mu_hat f_d cancelling the couple (mu_hat = mu, no shortfall) nothing reverses, so the
    margin is F / 3 - delta_F at every gain; with the paper's law the reversal costs a positive amount."""
    sets = one_model()
    ext = RobustTuner(sets=sets, n_scenarios=10, filters=(0.0,), sequential_passes=1, mu_hat=0.05).fit()
    b = ext.to_dict()["margin_budget"]
    for part in ("at_k_n", "k_low", "k_high"):
        assert b[part]["slide_reversal"] == pytest.approx(0.0, abs=1e-12)
        assert b[part]["noise"] == pytest.approx(0.0, abs=1e-12)
        assert b[part]["margin"] == pytest.approx(12.0 / 3 - 1.0, abs=1e-6)
    assert ext.worst_case_margin_ == pytest.approx(3.0, abs=1e-6)
    paper = RobustTuner(sets=sets, n_scenarios=10, filters=(0.0,), sequential_passes=1).fit()
    assert paper.to_dict()["margin_budget"]["at_k_n"]["slide_reversal"] > 0.05
    assert paper.worst_case_margin_ < ext.worst_case_margin_
    d = ext.to_dict()["discarded"]
    assert d["k"] == 0 and d["epsilon"] == pytest.approx(discarding_epsilon(10, 0, 1e-3, 3))


def test_push_shortfall_enters_the_couple_and_the_equilibrium():
    """The surface receives f_d - shortfall: the friction bound uses it, the feedforward (which knows f_d)
    overshoots by h mu_hat shortfall, and the equilibrium's f_z bias is the sampled shortfall."""
    sets = one_model(push_shortfall=(2.0, 2.0), a_max=(50.0, 50.0))
    s = sets.sample(4, RobustTuner(sets=sets).base(), seed=3)
    g = preset("3-wheel")
    paper = sets.disturbance(s, g)
    ext = sets.disturbance(s, g, mu_hat=0.05)
    assert np.allclose(paper.bias[:, 2], 2.0)
    assert np.allclose(paper.slide[:, 3], g.tip_height * 0.05 * (12.0 - 2.0))
    assert np.allclose(ext.slide[:, 3], g.tip_height * 0.05 * 2.0)


def test_causes_are_exclusive_and_tallied():
    rows = [{"status": "error", "unstable": True},
            {"status": "ok", "full_contact_reached": False, "unstable": True, "tipover": True},  # recovery failed
            {"status": "ok", "unstable": True, "full_contact_reached": True},
            {"status": "ok", "full_contact_reached": True, "tipover": True},
            {"status": "ok", "full_contact_reached": True, "tipover": False}]
    assert [cause(r) for r in rows] == [*CAUSES, None]
    assert CAUSES[1:3] == ("no_full_contact", "unstable")
    t = tally(np.array([cause(r) is not None for r in rows]))
    assert t["runs"] == 5 and t["violations"] == 4 and t["ci"] == clopper_pearson(4, 5)
    assert tally(np.zeros(0, bool))["violation_rate"] is None


def test_certificate_draws_the_sets_wrench_model_or_replays_the_scenarios():
    sets = UncertaintySets()
    drawn = MonteCarlo(sets, runs=3, seed=5, progress=False).scenarios(0.1, 1.0, 0.0)
    assert [sc.uncertainty["kind"] for sc in drawn] == ["ar1-wrench"] * 3
    assert len({sc.seed for sc in drawn}) == 3  # a fresh realization per run
    replayed = MonteCarlo(sets, runs=3, seed=5, disturbance="replay", progress=False).scenarios(0.1, 1.0, 0.0)
    assert [sc.uncertainty.get("kind", "series") for sc in replayed] == ["series"] * 3
    with pytest.raises(ValueError, match="disturbance"):
        MonteCarlo(sets, disturbance="recorded")
    assert UncertaintySets(noise_axes="all").scenario_uncertainty()["kind"] == "ar1"
    assert UncertaintySets(wrench_model="bounded").scenario_uncertainty()["kind"] == "bounded"


def test_rigid_contact_is_in_the_stress_set_only():
    from symslide.synthesis.identified import IdentifiedRange, IdentifiedSets
    from symslide.synthesis.tune import STRESS_RIGID_FRACTION, uncertainty_sets

    def rng(name, lo, hi):
        return IdentifiedRange(name, (lo + hi) / 2, (lo, hi), lo, hi, "", f"{name} from a test")

    ident = IdentifiedSets({"mu": rng("mu", 0.03, 0.05), "stiffness": rng("stiffness", 1e3, 5e3),
                            "damping_ratio": rng("damping_ratio", 0.3, 1.0),
                            "push_shortfall": rng("push_shortfall", 2.0, 2.5)}, log="test", factor=2, min_relative=0.1)
    identified, stress = uncertainty_sets(ident, "identified"), uncertainty_sets(ident, "stress")
    assert identified.rigid_fraction == 0.0 and identified.stiffness == (1e3, 5e3)
    assert "outside the identified stiffness [1000, 5000]" in identified.sources["rigid_fraction"]
    assert stress.rigid_fraction == STRESS_RIGID_FRACTION > 0
    assert not identified.sample(200, RobustTuner().base(), seed=1).rigid.any()


def test_static_requirement_numbers_of_the_issue():
    from symslide.synthesis.tune import static_requirement

    base = RobustTuner().base()
    for F, expected in ((10.0, 0.098), (15.0, 0.112)):
        r = static_requirement(base, UncertaintySets(push_force=(F, F), mu=(0.1, 0.1)))
        assert r["mu_allowed"] == pytest.approx(expected, abs=5e-4)
        assert r["feasible"] is (0.1 < expected)
    r = static_requirement(base, UncertaintySets(push_force=(10.0, 10.0), mu=(0.1, 0.1), push_shortfall=(2.0, 2.5)))
    assert r["true_push"] == pytest.approx(7.5)
    assert r["mu_allowed"] == pytest.approx(0.5 * 0.084 / 0.3 * (1 - 3 / 7.5))
    # What makes it feasible, exactly on the boundary.
    assert 0.1 == pytest.approx(0.5 * r["r_d_over_h_needed"] * (1 - 3 / 7.5))
    assert 0.1 == pytest.approx(0.5 * 0.084 / 0.3 * (1 - 3 / r["true_push_needed"]))


@pytest.mark.slow
def test_tune_json_has_the_issue_keys(tmp_path):
    from symslide.cli import main

    out = tmp_path / "tune.json"
    assert main(["tune", "--quick", "--scenarios", "30", "--monte-carlo", "4", "--json", str(out), "--quiet"]) == 0
    d = json.loads(out.read_text())
    for key in ("law", "sets", "models_holding", "budget", "discarded", "k_n", "worst_case_margin", "monte_carlo"):
        assert key in d, key
    for name, r in d["sets"].items():
        assert {"lo", "hi", "source"} <= set(r) and r["lo"] <= r["hi"], name
    assert {"mu", "stiffness", "push_shortfall"} <= set(d["sets"])
    assert {"equilibrium", "reversal", "noise_3sigma", "delta_F", "margin"} <= set(d["budget"])
    assert d["budget"]["margin"] == pytest.approx(d["worst_case_margin"], abs=1e-9)
    assert {"k", "epsilon", "beta", "bound"} <= set(d["discarded"])
    arms = d["monte_carlo"]["arms"]
    assert set(arms) == {"paper_k_n_0.5", "paper_tuned", "extended_tuned"}
    for a in arms.values():
        assert a["runs"] == 4 and len(a["ci"]) == 2 and set(a["per_cause"]) == set(CAUSES)
        assert sum(c["violations"] for c in a["per_cause"].values()) == a["violations"]
        assert sum(b["runs"] for b in a["per_stiffness_bin"].values()) == 4
    assert arms["extended_tuned"]["gains"]["mu_hat"] == pytest.approx(d["sets"]["mu"]["estimate"])
    assert {"identified/extended", "identified/paper", "stress/extended"} == set(d["laws"])
    mc = d["monte_carlo"]
    assert arms["extended_tuned"]["per_stiffness_bin"]["rigid"]["runs"] == 0  # rigid is outside the identified set
    for side in ("replayed_series", "stress"):
        assert set(mc[side]["arms"]) == {"extended_tuned", "paper_k_n_0.5"}
        assert all(a["runs"] == 4 for a in mc[side]["arms"].values())
    assert (mc["replayed_series"]["disturbance"], mc["stress"]["sets"]) == ("replay", "stress")


@pytest.mark.slow
def test_the_extended_law_is_certified_on_the_identified_set(tmp_path):
    """Issue 16's bar: margin >= 0 over 1000 models; 500 runs per arm, upper bound <= 5 %, below k_n = 0.5 per bin."""
    from symslide.synthesis.tune import tune

    out = tune(n_scenarios=1000, mc_runs=500, report_dir=tmp_path / "report", progress=False)
    assert out["scenarios"] == 1000 and out["law"]["name"] == "extended" and out["worst_case_margin"] >= 0
    mc = out["monte_carlo"]
    ext, base = mc["arms"]["extended_tuned"], mc["arms"]["paper_k_n_0.5"]
    assert ext["runs"] == base["runs"] == 500 and ext["ci"][1] <= 0.05
    assert mc["extended_not_below_baseline_in"] == []
    for name, b in base["per_stiffness_bin"].items():
        if b["violations"] or ext["per_stiffness_bin"][name]["violations"]:
            assert ext["per_stiffness_bin"][name]["violations"] < b["violations"], name
    page = (tmp_path / "report" / "index.html").read_text()
    for section in ("Where the margin goes", "Stability region", "Worst case found", "Monte Carlo certificate",
                    "Beside the certificate", "Identified from"):
        assert section in page, section
