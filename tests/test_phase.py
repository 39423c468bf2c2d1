"""The robustness phase diagram's theory and verdicts (issue 17, items 3 and 5): the static
boundaries against hand-derived planar cases, the ordering claim and the blockers on made-up curves.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from symslide.sim.scenario import load_scenario
from symslide.studies import phase as P
from symslide.studies import statics as S
from symslide.studies import verdicts as V


def _hand_case(controller: str, *, push: float = 7.5, tau: float = 0.1, f_x: float = 0.0, rigid: bool = True):
    """One sample of paper-a's statics: a constant torque (and lateral) uncertainty, no friction,
    no axial error, no sliding: the analytic planar case.
    """
    sc = load_scenario("paper-a").replace(reference={"push_force": push})
    if rigid:
        sc = sc.replace(contact={"mode": "rigid"})
    ps = S.planar_statics(sc, controller)
    one = np.ones(1)
    return dataclasses.replace(ps, t=one * 5.0, a_x=0 * one, v_x=0 * one, f_x_unc=f_x * one, f_z_unc=0 * one,
                               tau_unc=tau * one, mu=0.0), sc


def _onset(ps, axis_scale="lateral", lateral="rolling", criterion="delta_F") -> float:
    onset = S.static_onset(lambda s: S.static_margin(ps, s, 1.0, lateral=lateral, criterion=criterion))
    assert onset["open"] is None
    return onset["s"]


def test_torque_laws_come_from_the_derived_controllers():
    sc = load_scenario("paper-a")
    gain, offset, limit = S.torque_law(sc, "normal-force")
    assert gain == pytest.approx(0.5) and offset == 0.0 and limit == pytest.approx(5.0)  # tau_1 = k_n e_n
    r_d, k = sc.geometry.wheel_distance, 1e3
    assert abs(S.tilt_per_e_n(sc)) == pytest.approx(1.0 / (2 * k * r_d), rel=1e-6)  # e_n = 2 k r_d theta
    gain, _, limit = S.torque_law(sc, "impedance")
    assert gain == pytest.approx(sc.gains.k_R[1] / (2 * k * r_d), rel=1e-6) and limit == pytest.approx(5.0)
    gain, _, _ = S.torque_law(sc.replace(contact={"mode": "rigid"}), "impedance")
    assert gain == 0.0  # a rigid contact does not let the attitude spring carry any torque


def test_normal_force_equilibrium_crosses_the_bound_at_the_predicted_scale():
    """e_n = s tau / (r_d + k_n) meets the bound |e_n| / 2 = F / 2 - delta_F at
    s* = (F - 2 delta_F)(r_d + k_n) / tau; the force angle (delta_F = 0) at F (r_d + k_n) / tau.
    """
    ps, sc = _hand_case("normal-force")
    F, d, r_d, k_n, tau = 7.5, sc.gains.delta_F, sc.geometry.wheel_distance, 0.5, 0.1
    fn, wrench = S.static_forces(ps, s=2.0)
    assert fn[0, 0] - fn[0, 1] == pytest.approx(2.0 * tau / (r_d + k_n), rel=1e-9)  # f^sim = f - tau_unc
    assert wrench[0, 2] == pytest.approx(-2.0 * tau + k_n * (fn[0, 0] - fn[0, 1]), rel=1e-9)
    assert _onset(ps) == pytest.approx((F - 2 * d) * (r_d + k_n) / tau, rel=1e-5)
    assert _onset(ps, criterion="force_angle") == pytest.approx(F * (r_d + k_n) / tau, rel=1e-4)


def test_impedance_onsets_follow_the_support_moment_balance():
    """Without an e_n feedback (rigid contact) e_n = tau / r_d, and the lateral force held by the
    support adds f_x h: the onsets (F - 2 delta_F) r_d / tau and (F - 2 delta_F) r_d / (f_x h).
    """
    ps, sc = _hand_case("impedance")
    F, d, r_d, h = 7.5, sc.gains.delta_F, sc.geometry.wheel_distance, sc.geometry.tip_height
    assert _onset(ps) == pytest.approx((F - 2 * d) * r_d / 0.1, rel=1e-5)
    wide, _ = _hand_case("impedance", tau=0.0, f_x=0.5)
    assert _onset(wide, lateral="support") == pytest.approx((F - 2 * d) * r_d / (0.5 * h), rel=1e-5)
    assert S.static_onset(lambda s: S.static_margin(wide, s, lateral="rolling"))["open"] == "above"


def test_saturated_torque_and_open_onsets():
    ps, sc = _hand_case("normal-force", push=15.0, tau=1.0)
    F, d, r_d, limit = 15.0, sc.gains.delta_F, sc.geometry.wheel_distance, 5.0
    # Unsaturated the onset would be (F - 2 d)(r_d + k_n) = 7.6 N m of torque, where k_n e_n = 6.5 > 5:
    # the law saturates first and e_n = (tau - tau_max) / r_d.
    assert _onset(ps) == pytest.approx((F - 2 * d) * r_d + limit, rel=1e-5)
    below = dataclasses.replace(ps, push=0.5)  # below 2 delta_F: no scale holds
    assert S.static_onset(lambda s: S.static_margin(below, s)) == {"s": None, "open": "below"}


def test_theory_boundaries_on_a_preset_have_every_axis_and_boundary():
    sc = load_scenario("paper-d")
    out = S.theory_boundaries({("d", "normal_force"): (sc, "normal-force")})
    entry = out["d"]["normal_force"]
    for axis in ("lateral_torque", "axial"):
        assert set(entry[axis]) == set(S.BOUNDARIES)
        for onset in entry[axis].values():
            assert set(onset) == {"s", "open"}
    assert entry["equilibrium"]["torque_gain"] == pytest.approx(0.5)


# --- verdicts on made-up curves -----------------------------------------------------------


def _row(s50_at: float | None, grid=(0.5, 1.0, 2.0, 4.0, 8.0)) -> dict:
    """A phase row whose P steps from 0 to 1 at ``s50_at`` (None: never)."""
    curve = [[s, 0.0 if s50_at is None or s < s50_at else 1.0] for s in grid]
    s50, bracket = P._s50(curve)
    return {"curve": curve, "s50": s50, "s50_ci": bracket, "seeds": 20, "axial": {"curve": curve, "s50": s50,
                                                                                "s50_ci": bracket}}


def _theory(values: dict) -> dict:
    return {a: {axis: {"quasi_static": {"s": v, "open": None}} for axis in V.AXES} for a, v in values.items()}


def test_decided_by_reads_statics_inside_the_interval_and_dynamics_outside():
    m = V.measured_onset(_row(3.0))
    assert m["interval"] == [2.0, 4.0]
    assert V.decided_by(m, {"s": 2.5, "open": None})["decided_by"] == "statics"
    assert V.decided_by(m, {"s": 1.0, "open": None}) == {"decided_by": "dynamics", "direction": "later",
                                                              "static_s": 1.0, "static_open": None}
    assert V.decided_by(m, {"s": None, "open": "above"})["direction"] == "earlier"
    never = V.measured_onset(_row(None))
    assert never["open"] == "above" and never["interval"] == [8.0, math.inf]
    assert V.decided_by(never, {"s": 20.0, "open": None})["decided_by"] == "statics"


def test_ordering_holds_fails_and_names_the_physics():
    phase = {"x": {"impedance": _row(1.5), "impedance_2rd": _row(3.0), "normal_force": _row(6.0)},
             "y": {"impedance": _row(1.5), "impedance_2rd": _row(6.0), "normal_force": _row(3.0)},
             "z": {"impedance": _row(None), "impedance_2rd": _row(None), "normal_force": _row(None)}}
    theory = {"x": _theory({"impedance": 0.5, "impedance_2rd": 1.0, "normal_force": 2.0}),
              "y": _theory({"impedance": 0.5, "impedance_2rd": 1.0, "normal_force": 2.0}),
              "z": _theory({"impedance": 20.0, "impedance_2rd": 20.0, "normal_force": 20.0})}
    order = V.ordering(phase, theory)
    assert order["x"]["holds"] is True and order["x"]["lateral_torque"]["separated"] is True
    y = order["y"]["lateral_torque"]
    assert order["y"]["holds"] is False and y["against"]["impedance"]["above"] is True
    assert [(f["cell"], f["against"], f["physics"]) for f in y["failures"]] == [
        ("y/normal_force", "impedance_2rd", "dynamics")]  # statics puts normal-force above (2 > 1)
    theory["y"]["normal_force"]["lateral_torque"]["quasi_static"]["s"] = 0.9
    again = V.ordering(phase, theory)["y"]["lateral_torque"]["failures"]
    assert [f["physics"] for f in again] == ["statics"]
    assert order["z"]["holds"] is None  # nothing fails on the grid: not resolved
    text = V.case_verdicts(phase, theory, order, {a: {c: False for c in "xyz"} for a in phase["x"]}, [])
    assert set(text) == {"x", "y", "z"} and "fails: against impedance at 2 r_d, decided by dynamics" in text["y"]
    assert "nowhere on the stiffness map" in text["x"]


def test_blockers_name_the_closest_points_and_their_physics():
    paper = {"imp": {"a": True}, "nf": {"a": False}}
    smap = {"a": {"imp": {"stiffness": [1e3, "rigid"], "s": [1.0, 2.0], "p": [[0.2, 0.4], [0.6, 1.0]]},
                  "nf": {"stiffness": [1e3, "rigid"], "s": [1.0, 2.0], "p": [[0.0, 0.1], [0.9, 0.7]]}}}
    blockers = P.paper_table_blockers(smap, paper)
    assert blockers["fewest_mismatched"] == 1
    points = {(p["stiffness"], p["s"]) for p in blockers["closest_points"]}
    assert points == {(1e3, 1.0), (1e3, 2.0), ("rigid", 1.0), ("rigid", 2.0)}
    stiff = {"a": {"imp": {"stiffness": [1e3, "rigid"], "onset": [{"s": 1.5, "open": None}, {"s": 0.8, "open": None}]},
                   "nf": {"stiffness": [1e3, "rigid"], "onset": [{"s": None, "open": "above"}] * 2}}}
    explained = V.explain_blockers(blockers, stiff)
    at = {(p["stiffness"], p["s"]): p["mismatched"][0] for p in explained["closest_points"]}
    assert at[(1e3, 1.0)]["cell"] == "a/imp" and at[(1e3, 1.0)]["physics"] == "statics"  # statics holds too
    assert at[(1e3, 2.0)]["physics"] == "dynamics"  # statics fails at 2 > 1.5, the loop holds
    assert at[("rigid", 1.0)]["cell"] == "a/nf" and at[("rigid", 1.0)]["physics"] == "dynamics"


def test_stiffness_decisions_read_each_map_row_against_its_static_onset():
    row = {"stiffness_map": {"stiffness": [1e3, "rigid"], "s": [1.0, 2.0, 4.0, 8.0],
                             "p": [[0.0, 0.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]],
                             "static_onset": [{"s": 2.5, "open": None}, {"s": 11.0, "open": None}]}}
    soft, rigid = V.stiffness_decisions(row)
    assert soft["stiffness"] == 1e3 and soft["interval"] == [2.0, 4.0] and soft["decided_by"] == "statics"
    assert rigid["open"] == "below" and (rigid["decided_by"], rigid["direction"]) == ("dynamics", "earlier")
    assert "normal-force at rigid" in V._stiffness_text({"normal_force": row})


def test_probabilities_figure_takes_wilson_bounds_at_zero_and_one(tmp_path):
    """wilson_interval(0, 50) has a lower bound a rounding error above 0: no negative error bar."""
    from symslide.campaign import wilson_interval
    from symslide.studies import validation as VAL

    probs = {c: {a: {"p_tipover": float(k == 50), "p_tipover_ci95": wilson_interval(k, 50), "runs": 50}
                 for a, k in zip(VAL.APPROACHES, (0, 50, 0))} for c in VAL.CASES}
    name = VAL.probabilities_figure(probs, tmp_path / "p.png")
    assert (tmp_path / name).stat().st_size > 0


def test_wilson_interval_is_exact_at_the_ends():
    from symslide.campaign import wilson_interval

    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(50, 50)[1] == 1.0
    lo, hi = wilson_interval(5, 50)
    assert 0.0 < lo < 0.1 < hi < 0.25  # the textbook value: [0.043, 0.214]
    assert wilson_interval(5, 50) == pytest.approx([0.0435, 0.2136], abs=5e-4)
