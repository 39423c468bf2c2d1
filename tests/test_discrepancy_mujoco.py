"""The discrepancy workflow on logs from another engine: the MuJoCo corpus (issue 20, item 1).

The logs are generated here (not shipped; :func:`symslide.sim.mujoco_peer.corpus_scenario`):
MuJoCo soft contact, the impedance baseline in closed loop, three wheels pushing on a ceiling
board and sliding along x (10 s), 10 % pressure noise, and the board's stiffness, damping and
friction left out of the metadata (nuisance). No wrench disturbance: the scenario's coloured one (a bounded random walk)
starts at a uniform draw in its set, so that each seed carries a bias, which the workflow rightly
names (``force_bias`` -0.26 N on a +-0.3 N walk, measured), not noise.
Each case hides one effect in the low level (or none). Most fits use reduced candidate sets, the
effects that compete for the same channels, so that each test asserts one thing; two cases of the
acceptance corpus (``tests/mujoco_corpus.py``, the whole library on every effect at two sizes,
recorded in ``benchmarks/mujoco_corpus.json``) are fitted here with the whole library, 30-45 s
each on 2 cores.

Cases (truth -> what is asserted):

- actuator lag 30 ms -> ``actuator_lag`` named, tau within 30 %, nuisance checks pass;
- noise only -> no dynamics effect named (lag, delay, pressure delay);
- surface tilted 4 deg about x that the metadata does not state -> ``surface_tilt`` named within
  1 deg, the board recovered;
- a 3 N, 1.5 Hz sine along x_B (outside the library) -> nothing named, the x channels
  unexplained with their regions;
- partial contact, a wheel that never touches (issue 20, item 3): the controller believes the
  level ceiling 6 deg off about x_B (``reference.attitude_error_deg = [-6, 0]``) and the metadata
  gives no surface; wheels 2 and 3 carry the push for the whole log, wheel 1 is never loaded ->
  the surface estimated from wheels 2, 3 and the pose, its offset along the normal fitted with the
  board, ``surface_tilt`` named, the augmented surface within 1 deg of the truth.

A tilted ``surface`` section alone (``tilt_deg``) never leaves a wheel unloaded: the controller's
reference is built from the scenario's surface, so it pushes along the tilted normal (at 6 and
8 deg the pressure readings equalled the level board's to the printed digits); what the controller
does not know is ``reference.attitude_error_deg``. With it at -4 deg, wheel 1 was loaded in 1 sample; at -6 and
-8 deg in none (default gains; 60 N m/rad attitude gains give the same at -4 deg).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from symslide.discrepancy import Discrepancy
from symslide.io import read_log, write_log
from symslide.io.log import Log

pytest.importorskip("mujoco")

DYNAMICS = ["actuator_lag", "actuator_delay", "pressure_delay"]


def _mujoco_log(tmp_path_factory, name: str, seed: int = 1, surface_known: bool = True, **sections) -> Log:
    """Run the closed loop in MuJoCo with ``sections`` changed; the metadata keeps the level
    ceiling (``surface_known=False``: drops it too) and drops the board (what the experimenter knows)."""
    from symslide.loop.python import simulate
    from symslide.sim.mujoco_peer import corpus_scenario
    from symslide.sim.scenario import scenario_from_dict

    result = simulate(scenario_from_dict(corpus_scenario(seed, **sections)), plant="mujoco")
    assert result.error is None
    result.log.meta.pop("contact", None)
    result.log.meta["surface"] = {"point": [0.0, 0.0, 2.0], "normal": [0.0, 0.0, -1.0]}
    if not surface_known:
        result.log.meta.pop("surface")
    path = tmp_path_factory.mktemp("mujoco") / f"{name}.csv"
    write_log(result.log, path)
    return read_log(path)


#: Corpus cases: name -> (seed, the scenario sections that hide the effect).
CASES: dict[str, tuple[int, dict]] = {
    "lag30": (1, {"actuator": {"time_constant": 0.03}}),
    "noise": (1, {}),
    "tilt4": (2, {"surface": {"height": 2.0, "tilt_deg": [4.0, 0.0]}}),
    "partial6": (2, {"reference": {"attitude_error_deg": [-6.0, 0.0]}}),
}
#: Cases whose metadata gives no surface (the experimenter does not know where the board is).
NO_SURFACE = {"partial6"}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """The corpus logs by case name, each simulated once per module."""
    @functools.cache
    def log_of(name: str) -> Log:
        seed, sections = CASES[name]
        return _mujoco_log(tmp_path_factory, name, seed, surface_known=name not in NO_SURFACE, **sections)

    return log_of


@pytest.mark.slow
def test_mujoco_actuator_lag_is_named(corpus):
    """A 30 ms first-order lag hidden in MuJoCo's low level, nothing else: named, within 30 %."""
    log = corpus("lag30")
    d = Discrepancy(candidates=DYNAMICS, max_effects=1, max_windows=40).fit(log)
    print(d.summary())
    assert [e.name for e in d.effects_] == ["actuator_lag"], d.candidates_
    assert d.effects_[0].parameters["tau"] == pytest.approx(0.03, rel=0.3)
    ident = {r.name: r.verdict for r in d.identifiability_}
    assert ident["actuator_lag"] == "named" and set(ident) == set(DYNAMICS), ident
    assert d.held_out_cost_["augmented"] < 0.7 * d.held_out_cost_["nominal"]
    stiffness = {c.effect: c for c in d.nuisance_checks_}["contact_stiffness"]
    assert stiffness.status == "agrees" and stiffness.direct == pytest.approx(1500.0, rel=0.05), stiffness


@pytest.mark.slow
def test_mujoco_noise_only_names_no_dynamics(corpus):
    """Noise only: no lag, delay or pressure delay is named."""
    d = Discrepancy(candidates=DYNAMICS, max_effects=1, max_windows=40).fit(corpus("noise"))
    print(d.summary())
    assert d.effects_ == [], [(e.name, e.parameters) for e in d.effects_]
    # Each says why: none of them passes against the selected (null) model.
    ident = {r.name: r for r in d.identifiability_}
    assert set(ident) == set(DYNAMICS)
    assert all(r.verdict not in ("named", "not_selected") for r in ident.values()), [r.why for r in ident.values()]


@pytest.mark.slow
def test_mujoco_unknown_surface_tilt_is_named(corpus):
    """The board is tilted 4 deg about x and the metadata says level: ``surface_tilt`` named within
    1 deg and the board recovered. (Before the full fit started from the screened values, the
    nuisance took the tilt up as a 790 N/m, 131 N s/m board, and the tilt was fitted at exactly 0.)"""
    log = corpus("tilt4")
    d = Discrepancy(candidates=["surface_tilt", "com_offset"], max_effects=1, max_windows=40).fit(log)
    print(d.summary())
    assert [e.name for e in d.effects_] == ["surface_tilt"], d.candidates_
    assert np.degrees(d.effects_[0].parameters["about_x"]) == pytest.approx(4.0, abs=1.0)
    assert abs(np.degrees(d.effects_[0].parameters["about_y"])) < 1.0
    board = {e.name: e.parameters for e in d.nuisance_}
    assert board["contact_stiffness"]["stiffness"] == pytest.approx(1500.0, rel=0.2)
    assert d.held_out_cost_["augmented"] < 0.1 * d.held_out_cost_["nominal"]


@pytest.mark.slow
def test_mujoco_partial_contact_tilt_is_named(corpus):
    """Issue 20, item 3: the controller believes the level ceiling 6 deg off about x_B (reference
    ``attitude_error_deg``), so the impedance baseline pushes the whole log on wheels 2 and 3 and
    wheel 1 never touches; the metadata gives no surface. The workflow treats it as a regime: the
    surface from wheels 2 and 3 and the pose, its position along the normal fitted with the board
    (nuisance), ``surface_tilt`` named, the surface within 1 deg of the truth."""
    log = corpus("partial6")
    fn = log.normal_forces()
    assert np.all(fn > 1.0, axis=1).sum() < 10 and (fn[:, 0] > 1.0).sum() < 10  # one wheel never loaded
    d = Discrepancy(candidates=["surface_tilt", "com_offset"], max_effects=1, max_windows=40).fit(log)
    print(d.summary())
    est = d.config_in_.surface_estimate
    assert not est["full_contact"] and est["wheels"] == [2, 3]
    assert "surface" in d.config_in_.estimated and "surface.offset" in d.config_in_.estimated
    truth = np.array([0.0, 0.0, -1.0])

    def angle_deg(n):
        n = np.asarray(n, float)
        return float(np.degrees(np.arccos(np.clip(n @ truth / np.linalg.norm(n), -1.0, 1.0))))

    assert [e.name for e in d.effects_] == ["surface_tilt"], d.candidates_
    tilt = d.effects_[0].parameters
    # Named within 1 deg: the tilt fitted from the estimated plane is its angle to the truth, and
    # the augmented surface is the true one.
    assert np.degrees(np.hypot(tilt["about_x"], tilt["about_y"])) == pytest.approx(
        angle_deg(d.config_in_.raw["surface"]["normal"]), abs=1.0)
    assert angle_deg(d.config_.raw["surface"]["normal"]) < 1.0
    board = {e.name: e.parameters for e in d.nuisance_}
    assert board["contact_stiffness"]["stiffness"] == pytest.approx(1500.0, rel=0.2)
    assert board["surface_offset"]["offset"] > 0  # the contact points sit inside the board
    assert d.held_out_cost_["augmented"] < 0.1 * d.held_out_cost_["nominal"]
    assert d.to_dict()["surface_estimate"] == est


@pytest.mark.slow
def test_mujoco_outside_the_library_is_unexplained(tmp_path_factory):
    """An effect the library does not have: a 3 N, 1.5 Hz sine along x_B added to the produced
    wrench (the low level's series uncertainty). Nothing is named (the dynamics candidates that
    could stand in for it are refused with their reasons), and the x channels are reported as
    unexplained with the regions where the gap lives."""
    t = np.arange(0.0, 10.01, 0.01)
    values = np.zeros((len(t), 6))
    values[:, 0] = 3.0 * np.sin(2 * np.pi * 1.5 * t)
    path = tmp_path_factory.mktemp("series") / "sine.csv"
    np.savetxt(path, np.column_stack([t, values]), delimiter=",", header="t,fx,fy,fz,tx,ty,tz", comments="")
    log = _mujoco_log(tmp_path_factory, "sine", 1, uncertainty={"source": "series", "file": str(path)})
    d = Discrepancy(candidates=DYNAMICS + ["force_bias", "com_offset"], max_effects=1, max_windows=40).fit(log)
    print(d.summary())
    assert d.effects_ == [], [(e.name, e.parameters) for e in d.effects_]
    unexplained = {u.channel: u for u in d.unexplained_}
    assert {"pos_x", "vel_x"} <= set(unexplained), list(unexplained)
    assert all(u.regions for u in d.unexplained_)
    assert {r.name for r in d.identifiability_} == set(DYNAMICS)
    assert all(r.verdict != "named" for r in d.identifiability_)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["com_x10", "tilt_y2"])
def test_mujoco_corpus_case_with_the_whole_library(name):
    """Two acceptance-corpus cases (``tests/mujoco_corpus.py``) fitted with the whole library and
    the defaults, as ``symslide discrepancy`` fits a log: a 10 mm CoM offset along x (the replay's
    vehicle of each instance is exact: an equivalent wrench let inertia and com_z take it up) and
    a 2 deg tilt about y of a board slid along x (one effect's two tilt axes searched jointly
    from the grid: x first took 6 deg against a softened board). Named alone, within 30 % or 1 mm /
    1 deg, and the held-out gap of the best channel shrinks at least 1.5x."""
    from mujoco_corpus import run_case

    record = run_case(name)
    print(record.get("summary", record))
    assert record.get("error") is None, record["error"]
    assert record["named"] == record["hidden"] and record["ok"], record["parameters"]
    assert record["best_channel_shrink"] >= 1.5
    assert record["worst_channel_change_above_half_floor"] <= 0.1
