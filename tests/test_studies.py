"""Tests for the studies, their event helpers, the figures and the HTML report."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import symslide
import symslide.studies as studies
from symslide.io import read_log, write_log
from symslide.studies import STUDIES, Study, StudyError, run_all
from symslide.studies import events as ev
from symslide.studies.design_guidelines import design_variants
from symslide.studies.force_angle import default_log_path

REPO = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
masks = st.lists(st.booleans(), min_size=0, max_size=60).map(lambda v: np.array(v, dtype=bool))


def _png_ok(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 1000 and path.read_bytes()[:8] == PNG


# --- event helpers: hand-made cases -----------------------------------------------------


def test_intervals_from_mask_hand_cases():
    assert ev.intervals_from_mask([0, 1, 1, 0, 1]).tolist() == [[1, 3], [4, 5]]
    assert ev.intervals_from_mask([1, 1, 1]).tolist() == [[0, 3]]
    assert ev.intervals_from_mask([0, 0]).shape == (0, 2)
    assert ev.intervals_from_mask([]).shape == (0, 2)


def test_merge_and_drop():
    iv = [[9, 10], [0, 2], [3, 5]]  # unsorted on purpose
    assert ev.merge_intervals(iv, 0).tolist() == [[0, 2], [3, 5], [9, 10]]
    assert ev.merge_intervals(iv, 1).tolist() == [[0, 5], [9, 10]]
    assert ev.merge_intervals(iv, 3).tolist() == [[0, 5], [9, 10]]
    assert ev.merge_intervals(iv, 4).tolist() == [[0, 10]]
    assert ev.merge_intervals([[0, 4], [1, 2]], 0).tolist() == [[0, 4]]  # contained
    assert ev.drop_short([[0, 1], [3, 6]], 2).tolist() == [[3, 6]]
    with pytest.raises(ValueError):
        ev.merge_intervals(iv, -1)


def test_events_bridge_dropouts_before_length_rule():
    mask = np.array([1, 0, 1, 1, 0, 0, 0, 1, 0, 0], dtype=bool)
    assert ev.events(mask).tolist() == [[0, 1], [2, 4], [7, 8]]
    assert ev.events(mask, max_gap=1).tolist() == [[0, 4], [7, 8]]
    assert ev.events(mask, max_gap=1, min_samples=2).tolist() == [[0, 4]]


def test_interval_times_one_sample_lasts_one_period():
    t = np.arange(10) * 0.1
    spans = ev.interval_times([[0, 1], [9, 10]], t)
    np.testing.assert_allclose(spans, [[0.0, 0.1], [0.9, 1.0]])


def test_overlap_tolerance():
    a, b = [[1.0, 2.0]], [[2.1, 3.0]]
    assert not ev.overlap_matrix(a, b, 0.0)[0, 0]
    assert ev.overlap_matrix(a, b, 0.2)[0, 0]
    assert not ev.overlap_matrix([[0.0, 1.0]], [[1.0, 2.0]], 0.0)[0, 0]  # touching is not overlap


def test_event_scores_known_answers():
    pred = [[0.0, 1.0], [5.0, 6.0], [10.0, 11.0]]
    truth = [[0.5, 2.0], [6.1, 7.0]]
    s = ev.event_scores(pred, truth, tolerance=0.0)
    assert (s["tp_predicted"], s["tp_true"]) == (1, 1)
    assert s["precision"] == pytest.approx(1 / 3) and s["recall"] == pytest.approx(1 / 2)
    s = ev.event_scores(pred, truth, tolerance=0.2)
    assert s["precision"] == pytest.approx(2 / 3) and s["recall"] == 1.0
    empty = ev.event_scores(np.zeros((0, 2)), truth)
    assert empty["precision"] is None and empty["recall"] == 0.0
    assert ev.event_scores(pred, np.zeros((0, 2)))["recall"] is None


def test_sample_scores_known_answers():
    p = np.array([1, 1, 0, 0, 1], dtype=bool)
    y = np.array([1, 0, 1, 0, 1], dtype=bool)
    s = ev.sample_scores(p, y)
    assert (s["tp"], s["fp"], s["fn"], s["tn"]) == (2, 1, 1, 1)
    assert s["precision"] == pytest.approx(2 / 3) and s["recall"] == pytest.approx(2 / 3)
    s = ev.sample_scores(p, y, valid=[1, 1, 0, 0, 0])
    assert (s["tp"], s["fp"], s["fn"], s["tn"]) == (1, 1, 0, 0)


def test_coverage_is_chance_precision():
    t = np.arange(10.0)
    assert ev.coverage([[2.0, 4.0]], t) == pytest.approx(0.2)
    assert ev.coverage([[2.0, 4.0]], t, tolerance=1.0) == pytest.approx(0.4)
    assert ev.coverage([[2.0, 4.0]], t, valid=np.zeros(10, bool)) is None


# --- event helpers: properties ----------------------------------------------------------


@settings(max_examples=150, deadline=None)
@given(masks)
def test_mask_interval_round_trip(mask):
    iv = ev.intervals_from_mask(mask)
    np.testing.assert_array_equal(ev.mask_from_intervals(iv, len(mask)), mask)
    assert np.all(iv[1:, 0] > iv[:-1, 1])  # maximal runs: separated by at least one False


@settings(max_examples=150, deadline=None)
@given(masks, st.integers(0, 6))
def test_merge_covers_and_separates(mask, gap):
    merged = ev.merge_intervals(ev.intervals_from_mask(mask), gap)
    covered = ev.mask_from_intervals(merged, len(mask))
    assert np.all(covered[mask])  # nothing true is lost
    assert np.all(merged[1:, 0] - merged[:-1, 1] > gap)  # what stays apart is far apart
    # Every added sample lies in a gap of at most ``gap`` samples between true samples.
    for start, stop in ev.intervals_from_mask(covered & ~mask):
        assert stop - start <= gap and mask[start - 1] and mask[stop]


@settings(max_examples=150, deadline=None)
@given(masks, masks, st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_event_scores_properties(a, b, tol_small, tol_extra):
    n = min(len(a), len(b))
    t = np.arange(n) * 0.1
    if n < 2:
        return
    pa = ev.interval_times(ev.intervals_from_mask(a[:n]), t)
    pb = ev.interval_times(ev.intervals_from_mask(b[:n]), t)
    s1 = ev.event_scores(pa, pb, tol_small)
    s2 = ev.event_scores(pa, pb, tol_small + tol_extra)
    for s in (s1, s2):
        for key in ("precision", "recall"):
            assert s[key] is None or 0.0 <= s[key] <= 1.0
        assert s["tp_predicted"] <= s["n_predicted"] and s["tp_true"] <= s["n_true"]
    # A larger tolerance never loses a match.
    assert s2["tp_predicted"] >= s1["tp_predicted"] and s2["tp_true"] >= s1["tp_true"]
    # Swapping prediction and truth swaps precision and recall.
    swapped = ev.event_scores(pb, pa, tol_small)
    assert swapped["precision"] == s1["recall"] and swapped["recall"] == s1["precision"]
    if len(pa):
        same = ev.event_scores(pa, pa, 0.0)
        assert same["precision"] == 1.0 and same["recall"] == 1.0


@settings(max_examples=100, deadline=None)
@given(masks, masks)
def test_sample_scores_counts_add_up(a, b):
    n = min(len(a), len(b))
    s = ev.sample_scores(a[:n], b[:n])
    assert s["tp"] + s["fp"] + s["fn"] + s["tn"] == n
    assert s["tp"] + s["fn"] == int(b[:n].sum())


# --- the studies on the embedded log ----------------------------------------------------


@pytest.fixture(scope="module")
def force_angle_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("force-angle")
    return out, STUDIES["force-angle"].run(out, quick=True)


@pytest.fixture(scope="module")
def design_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("design")
    return out, STUDIES["design-guidelines"].run(out, quick=True)


def test_registry():
    assert {"force-angle", "design-guidelines"} <= set(STUDIES)
    for name, study in STUDIES.items():
        assert study.name == name and study.title


def test_force_angle_study(force_angle_run):
    out, res = force_angle_run
    json.dumps(res, allow_nan=False)  # plain, strict JSON
    assert res["figures"] and all(_png_ok(out / f) for f in res["figures"])
    assert res["command"].startswith("symslide study force-angle --out ")
    assert res["truth_available"] and res["tolerance_s"] == 0.2
    assert set(res["variants"]) == {"commanded", "dalembert"}
    scored = res["n_samples"]
    for m in res["variants"].values():
        for key in ("precision", "recall", "sample_precision", "sample_recall", "fraction_below_zero"):
            assert m[key] is not None and 0.0 <= m[key] <= 1.0, key
        assert m["tp_predicted"] <= m["n_predicted"] <= m["n_predicted_raw"]
        assert m["tp_true"] <= m["n_true"] == res["n_true_loss"] <= res["n_true_loss_raw"]
        total = m["sample_tp"] + m["sample_fp"] + m["sample_fn"] + m["sample_tn"]
        assert 0 < total <= scored
        assert m["min_alpha"] < 0 < m["time_below_zero_s"]
    assert 0.0 <= res["chance_precision"] <= 1.0


def test_design_guidelines_study(design_run):
    out, res = design_run
    json.dumps(res, allow_nan=False)
    assert _png_ok(out / res["figures"][0])
    assert set(res["variants"]) == set(design_variants()) == {"nominal", "2r_d", "5r_d", "h/2", "h/5"}
    t0, t1 = res["sliding_window_s"]
    assert abs(t0 - 6.0) < 0.1 and abs(t1 - 37.0) < 0.5  # derived from the references
    v = res["variants"]
    for m in v.values():
        assert 0.0 <= m["fraction_below_zero"] <= 1.0 and m["n_tipover_intervals"] >= 0
    # Enlarging the support pattern raises the typical margin (the paper's guideline).
    med = {k: m["median_alpha_sliding"] for k, m in v.items()}
    assert med["nominal"] < med["2r_d"] < med["5r_d"] and med["nominal"] < med["h/2"] < med["h/5"]


def test_force_angle_without_truth_skips_metrics(tmp_path):
    log = read_log(default_log_path()).slice(0.0, 12.0)
    data = {k: v for k, v in log.data.items() if not k.startswith("true_fn")}
    path = write_log((log.meta, data), tmp_path / "no-truth.csv")
    res = STUDIES["force-angle"].run(tmp_path / "out", log_path=path, quick=True)
    assert res["truth_available"] is False
    assert any("skipped" in n for n in res["notes"])
    assert "precision" not in res["variants"]["commanded"]
    assert "--log" in res["command"] and all(_png_ok(tmp_path / "out" / f) for f in res["figures"])


# --- run_all and the page ---------------------------------------------------------------


def _linked(index: Path) -> list[str]:
    return re.findall(r'(?:src|href)="([^"]+)"', index.read_text(encoding="utf-8"))


FAST = ("force-angle", "design-guidelines", "uncertainty")


def test_run_all_writes_page_and_summary(tmp_path, monkeypatch):
    from symslide import studies

    # The simulation studies take minutes; CI runs every study through `symslide reproduce --quick`.
    monkeypatch.setattr(studies, "STUDIES", {k: v for k, v in STUDIES.items() if k in FAST})
    summary = run_all(tmp_path, quick=True, progress=False)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == summary and summary["symslide_version"] == symslide.__version__
    assert summary["errors"] == [] and set(summary["studies"]) == set(studies.STUDIES)
    page = (tmp_path / "index.html").read_text(encoding="utf-8")
    imgs = re.findall(r'<img src="([^"]+)"', page)
    assert len(imgs) == sum(len(e["result"]["figures"]) for e in summary["studies"].values())
    for ref in _linked(tmp_path / "index.html"):
        assert "://" not in ref and (tmp_path / ref).is_file(), ref  # self-contained, relative
    assert "<script" not in page and "<link" not in page
    for entry in summary["studies"].values():
        assert entry["result"]["command"] in page.replace("&#x27;", "'")


def test_run_all_records_errors_and_raises(tmp_path, monkeypatch):
    def good(out_dir, *, log_path=None, quick=False):
        (out_dir / "good.png").write_bytes(PNG)
        return {"value": np.float64(1.5), "figures": ["good.png"], "command": "symslide study good"}

    def broken(out_dir, *, log_path=None, quick=False):
        raise RuntimeError("deliberate failure 42")

    monkeypatch.setattr(studies, "STUDIES", {"broken": Study("broken", "Broken", broken),
                                             "good": Study("good", "Good", good)})
    with pytest.raises(StudyError, match="broken") as info:
        run_all(tmp_path, progress=False)
    assert info.value.failed == ["broken"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["errors"] == ["broken"]
    err = summary["studies"]["broken"]["error"]
    assert err["type"] == "RuntimeError" and "deliberate failure 42" in err["traceback"]
    assert summary["studies"]["good"]["result"]["value"] == 1.5  # later studies still ran
    page = (tmp_path / "index.html").read_text(encoding="utf-8")
    assert "deliberate failure 42" in page and "class=error" in page and "good.png" in page


def test_script_runs_and_rejects_bad_log(tmp_path):
    # The study as a command (the top-level studies/ scripts were the same command behind a shim).
    script = ["-m", "symslide.cli", "study", "design-guidelines"]
    ok = subprocess.run([sys.executable, *script, "--out", str(tmp_path), "--quick",
                         "--json", str(tmp_path / "n.json")], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    numbers = json.loads((tmp_path / "n.json").read_text())
    assert all(_png_ok(tmp_path / f) for f in numbers["figures"])
    bad = subprocess.run([sys.executable, *script, "--out", str(tmp_path), "--log",
                          str(tmp_path / "missing.csv")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "missing.csv" in bad.stderr


@pytest.mark.slow
def test_robustness_study_has_the_issue_shape(tmp_path):
    res = STUDIES["robustness"].run(tmp_path, quick=True)
    assert set(res["cases"]) == {"a", "b", "c", "d"}
    for row in res["cases"].values():
        assert set(row) == {"impedance", "impedance_2rd", "normal_force"}
        for outcome in row.values():
            assert isinstance(outcome["tipover"], bool) and isinstance(outcome["unstable"], bool)
            assert outcome["max_abs_en"] is None or outcome["max_abs_en"] >= 0
    for name in res["figures"]:
        assert (tmp_path / name).stat().st_size > 0
    # Issue 17's JSON: phase (s50, s50_ci, curve, stiffness_map, theory), the region, the ordering.
    for case in "abcd":
        for approach in ("impedance", "impedance_2rd", "normal_force"):
            row = res["phase"][case][approach]
            assert {"s50", "s50_ci", "curve", "stiffness_map", "axial", "theory", "decided_by"} <= set(row)
            assert set(row["theory"]) == {"lateral_torque", "axial", "equilibrium"}
            assert {c["decided_by"] for c in row["decided_by"].values()} <= {"statics", "dynamics"}
        assert set(res["ordering"][case]) == {"lateral_torque", "axial", "holds"}
        assert res["verdicts"][case].startswith(f"Case ({case}).")
    assert res["paper_table_region"] is None or res["paper_table_region"]
    assert res["paper_table_blockers"]["closest_points"]
    assert set(res["paper_level"]["cases"]) == {"a", "b", "c", "d"}
    assert {"robustness-paper-en.png", "robustness-paper-beta.png", "robustness-paper-recovery.png"} <= set(
        res["figures"])


# --- robustness: the parameter analysis -------------------------------------------------


def _fake_outcome(tipover=False, unstable=False, en=1.0):
    return {"tipover": tipover, "unstable": unstable, "max_abs_en": en, "full_contact_reached": True,
            "first_full_contact_t": 2.1, "error": None}


def test_parameter_analysis_runs_are_distinct_and_keep_the_damping_ratio():
    from symslide.studies import validation as v

    quick, zeta = v.analysis_runs(quick=True)
    assert len(quick) <= 12  # the --quick budget
    full, _ = v.analysis_runs(quick=False)
    assert len({r.run_id for r in full}) == len(full)  # no run simulates the same thing twice
    assert zeta == pytest.approx(40.0 / (2 * np.sqrt(1e3 * 4.04 / 2)))
    for r in full:
        c = r.scenario_raw["contact"]
        if r.params["parameter"] == "contact_stiffness":
            if r.params["value"] == "rigid":
                assert c["mode"] == "rigid"
            else:
                n = len(r.build().geometry.contact_points)
                assert c["damping"] / (2 * np.sqrt(c["stiffness"] * 4.04 / n)) == pytest.approx(zeta)
    assert {r.params["approach"] for r in full} == {"impedance", "impedance_2rd", "normal_force"}


def test_parameter_analysis_summary_shape_and_counts(tmp_path):
    """The JSON of the analysis on made-up rows: levels, agreement counts, flips, figure."""
    from symslide.studies import jsonable
    from symslide.studies import validation as v

    runs, zeta = v.analysis_runs(quick=True)
    rows = [{"params": r.params, "status": "ok", "max_abs_en": 2.0, "full_contact_reached": True,
             "first_full_contact_t": 2.0, "error": None,
             "tipover": r.params["value"] == "rigid" and r.params["approach"] != "normal_force",
             "unstable": r.params["value"] == "rigid" and r.params["approach"] == "normal_force"} for r in runs]
    cases = {c: {a: _fake_outcome() for a in v.APPROACHES} for c in v.CASES}
    pa = v.summarize_analysis(rows, cases, zeta, v.loop_margins([1e3, 1e4, 1e5], zeta))
    json.dumps(jsonable(pa), allow_nan=False)
    assert pa["baseline"]["agreement"]["matches"] == 6  # all hold: the paper's 6 non-tip-overs
    stiff = pa["parameters"]["contact_stiffness"]
    assert stiff["values"][0] == "1000" and stiff["values"][-1] == "rigid" and stiff["baseline_value"] == "1000"
    rigid = stiff["levels"]["rigid"]
    assert rigid["compared"] == 3 and rigid["matches"] == 2  # d: impedance both tip (paper), normal-force fails
    assert rigid["mismatched"] == ["d/normal_force"]
    assert {(f["approach"], f["to"]) for f in stiff["flips"] if f["value"] == "rigid"} == {
        ("impedance", "tipover"), ("impedance_2rd", "tipover"), ("normal_force", "unstable")}
    for level in stiff["levels"].values():
        for table in level["cases"].values():
            assert set(table) == set(v.APPROACHES)
    assert pa["loop"]["planar_rigid_limit"]["r_d"]["rigid_loop_gain"] == pytest.approx(0.5 / 0.084, rel=1e-6)
    assert pa["loop"]["three_wheel_spectral_radius"]["100000"] > 1.0 > pa["loop"]["three_wheel_spectral_radius"]["1000"]
    assert 1e3 < pa["loop"]["three_wheel_critical_stiffness"] < 1e5
    assert any("why stiffness" in line for line in pa["finding"])
    assert _png_ok(tmp_path / v.analysis_figure(pa, tmp_path / "p.png"))


@pytest.mark.slow
def test_parameter_analysis_runs_through_the_campaign(tmp_path):
    from symslide.studies import validation as v

    cases = {c: {a: _fake_outcome() for a in v.APPROACHES} for c in v.CASES}
    pa = v.parameter_analysis(tmp_path, cases, quick=True, grid=(("mu", (0.1,), ("d",)),), workers=1,
                              progress=False)
    level = pa["parameters"]["mu"]["levels"]["0.1"]
    assert set(level["cases"]) == {"d"} and level["compared"] == 3
    for o in level["cases"]["d"].values():
        assert isinstance(o["tipover"], bool) and isinstance(o["unstable"], bool)
    assert pa["runs"]["n"] == 3 and pa["runs"]["failed"] == 0
    again = v.parameter_analysis(tmp_path, cases, quick=True, grid=(("mu", (0.1,), ("d",)),), workers=1,
                                 progress=False)
    assert again["runs"]["reused"] == 3  # resumable: nothing is simulated twice


def test_outcome_probabilities_count_the_seeds_single_runs():
    """P(tip-over) per cell is the fraction of its seeds whose own run tips over (compiled loop)."""
    from symslide.loop import simulate
    from symslide.studies import validation as V

    sc = V._variant(V._scenario("paper-d", True, None), "uncertainty_scale", 4.0, 0.5)
    cells = {("d", "impedance"): (sc, "impedance"), ("d", "normal_force"): (sc, "normal-force")}
    probs = V.outcome_probabilities(cells, seeds=4)
    for (case, approach), (s, ctrl) in cells.items():
        alone = [simulate(s.replace(scenario={"seed": k}, controller={"name": ctrl})).summary for k in range(4)]
        cell = probs[case][approach]
        assert cell["tipovers"] == sum(r["tipover"] for r in alone)
        assert cell["p_tipover"] == cell["tipovers"] / 4
        lo, hi = cell["p_tipover_ci95"]
        assert 0 <= lo <= cell["p_tipover"] <= hi <= 1
        assert cell["worst_abs_en"] == max(r["max_abs_en"] for r in alone)
        assert cell["paper_tipover"] == V.PAPER_OUTCOMES[approach][case]
    assert probs["d"]["impedance"]["p_tipover"] == 1.0  # at 4x the identified level impedance always tips


def test_phase_s50_and_the_paper_region_on_known_curves():
    from symslide.studies import phase as P

    s50, bracket = P._s50([[1.0, 0.0], [2.0, 0.25], [4.0, 0.75], [8.0, 1.0]])
    assert bracket == [2.0, 4.0] and s50 == pytest.approx(np.sqrt(8.0))  # halfway in log s
    assert P._s50([[1.0, 0.0], [8.0, 0.4]]) == (None, None)
    paper = {"imp": {"a": True}, "nf": {"a": False}}
    smap = {"a": {"imp": {"stiffness": [1e3, "rigid"], "s": [1.0, 2.0], "p": [[0.2, 0.9], [0.6, 1.0]]},
                  "nf": {"stiffness": [1e3, "rigid"], "s": [1.0, 2.0], "p": [[0.0, 0.1], [0.0, 0.7]]}}}
    assert P.paper_table_region(smap, paper) == [{"stiffness": 1e3, "s": 2.0}, {"stiffness": "rigid", "s": 1.0}]


def test_phase_curve_is_refined_where_it_crosses_one_half():
    from symslide.studies import phase as P
    from symslide.studies import validation as V

    sc = V._scenario("paper-d", True, None)
    out = P.phase_curves({("d", "impedance"): (sc, "impedance")}, seeds=4, refine=2)
    row = out["d"]["impedance"]
    s = [p[0] for p in row["curve"]]
    assert s == sorted(s) and len(s) == len(P.SCALES) + 2  # two bisections inside the crossing
    assert row["curve"][0][1] == 0.0 and row["curve"][-1][1] == 1.0  # none at 0.5x, all at 8x
    lo, hi = row["s50_ci"]
    assert lo <= row["s50"] <= hi
