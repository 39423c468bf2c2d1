"""The verdicts of :mod:`symslide.discrepancy.identifiability` on hand-made records (no fit).

A dynamics candidate that is not named is either contradicted by the held-out data (the fit
windows want it, the held-out cost rises), not identifiable (the cost is flat within noise), or
not supported (the data put it at its nominal value); the fits that produce these records are
tested in tests/test_discrepancy.py (fast, a synthetic log) and on the virtual experiment (slow).
"""

from __future__ import annotations

import json

from symslide.discrepancy.effects import library
from symslide.discrepancy.identifiability import VERDICTS, Identifiability, Thresholds, identifiability_lines, verdict

LAG = library(True, 2)["actuator_lag"]
TH = Thresholds(min_improvement=0.03, min_channel_drop=0.5, max_iterations=6,
                channel_drop=lambda ref, cand: {})
PENALTY = 6.0
GRID = [0.0, 0.003, 0.006, 0.0125, 0.025, 0.05, 0.1, 0.2]


def _record(tau, ci, held, dbic, drop=0.0, profile=None):
    return Identifiability(name="actuator_lag", verdict="", why="", parameters={"tau": tau}, ci={"tau": ci},
                           units={"tau": "s"}, nominal={"tau": 0.0}, held_out_change=held,
                           training_change=None, delta_bic=dbic, channel_drop=drop,
                           profile={"parameter": "tau", "values": GRID,
                                    "training_change": profile or [0.0, -50, -120, -200, -260, -300, -250, 40],
                                    "held_out_change": [0.0] * len(GRID)})


def test_a_lag_the_fit_windows_want_and_the_held_out_windows_refuse_is_contradicted():
    # The virtual experiment's case: 83 ms fitted, interval excludes 0, held-out cost 16 % worse.
    rec = _record(0.083, [0.07, 0.096], held=0.16, dbic=-300.0)
    key, why = verdict(rec, LAG, {}, [], PENALTY, TH)
    assert key == "contradicted"
    assert "0.083" in why and "+16.0 %" in why and "held-out" in why and "disagree" not in why
    # ... and where the profile's held-out cost is lowest elsewhere, the line says so.
    rec.profile.update(held_out_best=0.025, held_out_best_change=-0.13)
    key, why = verdict(rec, LAG, {}, [], PENALTY, TH)
    assert key == "contradicted" and "lowest at tau = 0.025 s (-13.0 %)" in why and "disagree" in why


def test_a_flat_cost_is_not_identifiable():
    rec = _record(0.01, [-0.05, 0.07], held=0.001, dbic=5.0, profile=[0.0, 1.0, -2.0, 3.0, -1.0, 2.0, 4.0, 5.0])
    key, why = verdict(rec, LAG, {}, [], PENALTY, TH)
    assert key == "not_identifiable" and "flat within noise" in why


def test_a_steep_cost_about_the_nominal_value_is_not_supported():
    rec = _record(0.0005, [-0.0003, 0.0013], held=0.4, dbic=1.0,
                  profile=[0.0, 4000.0, 12000.0, 4e4, 1e5, 2e5, 3e5, 6e5])
    key, why = verdict(rec, LAG, {}, [], PENALTY, TH)
    assert key == "not_supported" and "0.003 s off" in why


def test_a_fit_ending_on_the_nominal_bound_is_not_supported():
    rec = _record(0.0, [None, None], held=0.0, dbic=PENALTY)
    key, _ = verdict(rec, LAG, {"actuator_lag.tau": 0.0}, [], PENALTY, TH)
    assert key == "not_supported"
    key, _ = verdict(_record(0.2, [None, None], held=0.1, dbic=-10.0), LAG, {"actuator_lag.tau": 0.2}, [],
                     PENALTY, TH)
    assert key == "at_bound"


def test_held_out_improvements_below_the_tests_are_not_confirmed():
    assert verdict(_record(0.02, [0.01, 0.03], held=-0.01, dbic=-40.0), LAG, {}, [], PENALTY, TH)[0] == "unconfirmed"
    assert verdict(_record(0.02, [0.01, 0.03], held=-0.2, dbic=-40.0, drop=0.1), LAG, {}, [], PENALTY,
                   TH)[0] == "below_noise"
    assert verdict(_record(0.02, [0.01, 0.03], held=-0.2, dbic=-40.0, drop=2.0), LAG, {}, [], PENALTY,
                   TH)[0] == "not_selected"


def test_records_are_json_and_summary_lines():
    rec = _record(0.083, [0.07, 0.096], held=0.16, dbic=-300.0)
    rec.verdict, rec.why = verdict(rec, LAG, {}, [], PENALTY, TH)
    assert rec.verdict in VERDICTS
    out = json.loads(json.dumps(rec.to_dict()))
    assert out["verdict"] == "contradicted" and out["held_out_change"] == 0.16 and out["ci"] == {"tau": [0.07, 0.096]}
    lines = identifiability_lines([rec])
    assert any("actuator_lag" in line and "+16.0 %" in line and "contradicted" in line for line in lines)
    assert identifiability_lines([]) == []


def test_a_held_out_change_within_the_margin_is_unconfirmed_not_contradicted():
    # The MuJoCo corpus's pressure delays: the fit windows find 15 ms (delta BIC -618), the
    # held-out windows move by +0.03 %; a rise that small is no contradiction.
    for held in (0.0003, -0.0003, 0.029):
        rec = _record(0.015, [0.0144, 0.0153], held=held, dbic=-618.0)
        key, why = verdict(rec, LAG, {}, [], PENALTY, TH)
        assert key == "unconfirmed" and "delta BIC -618" in why and "either way" in why
    rec = _record(0.015, [0.0144, 0.0153], held=0.031, dbic=-618.0)
    assert verdict(rec, LAG, {}, [], PENALTY, TH)[0] == "contradicted"
