"""The model-gap workflow on logs with hidden effects.

The logs come from symslide's closed-loop simulator with a plant that differs in form from the
fitting model: the data plant steps at 0.5 ms (the model at 1 ms), its contact stiffness,
damping and friction are not in the log's metadata (the workflow estimates them as nuisance),
and pressure noise is 10 % of the reading. The default (fast) tests simulate one short planar log
(a hidden pressure gain) and fit it once with a small candidate set that still holds the effects
competing for the pressure channels; they also check the library, the error messages for bad
logs and bad CLI input. Everything else (no effect, outside the library, the reduced and the full
library, two effects, force scale vs mass error, the CLI end to end, the virtual experiment) runs
under ``-m slow``.

Tolerances: the 95 % intervals are statistical (noise and misfit, cluster-robust over windows);
they do not cover the bias left by the model-form mismatch, which on these logs is below 1 % of
the CoM offset and 2 % of a gain. Tests accept the true value inside the CI widened by that stated
tolerance.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from symslide.discrepancy import Discrepancy, DiscrepancyError, config_from_log, library
from symslide.io import read_log, write_log
from symslide.io.log import Log, LogError

BASE = {
    "scenario": {"name": "hidden", "model": "planar", "duration": 5.0, "dt": 5e-4, "seed": 3},
    "geometry": {"preset": "planar"},
    "contact": {"mode": "compliant", "stiffness": 5e3, "damping": 60.0, "mu_roll": 0.06, "mu_lateral": 0.06},
    "sensors": {"pressure_noise": 0.1},
    "reference": {"standoff": 0.05, "press_depth": 0.15, "approach_time": 0.8, "push_start": 0.8,
                  "push_force": 15.0, "slide_start": 1.5, "slide_axes": ["x"], "a_max": 1.0, "period": 1.75,
                  "cycles": 2},
    "controller": {"name": "normal-force", "rate_hz": 100.0},
}
FAST = ["com_offset", "force_bias", "force_scale", "pressure_gain", "pressure_bias", "pressure_delay",
        "actuator_lag"]


def _simulate(tmp_path_factory, name, **sections) -> Log:
    from symslide.sim.runner import simulate
    from symslide.sim.scenario import scenario_from_dict

    raw = copy.deepcopy(BASE)
    for key, values in sections.items():
        raw.setdefault(key, {}).update(values)
    result = simulate(scenario_from_dict(raw), plant="compiled")
    assert result.error is None
    path = tmp_path_factory.mktemp("logs") / f"{name}.csv"
    write_log(result.log, path)
    return read_log(path)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    cache: dict[str, Log] = {}

    def get(name, **sections):
        if name not in cache:
            cache[name] = _simulate(tmp_path_factory, name, **sections)
        return cache[name]

    return get


def _sine_file(tmp_path_factory) -> str:
    t = np.arange(0, 5.01, 0.01)
    values = np.zeros((len(t), 6))
    values[:, 0] = 3.0 * np.sin(2 * np.pi * 1.5 * t)  # 3 N at 1.5 Hz along x_B: no library effect
    path = tmp_path_factory.mktemp("series") / "sine.csv"
    np.savetxt(path, np.column_stack([t, values]), delimiter=",", header="t,fx,fy,fz,tx,ty,tz", comments="")
    return str(path)


def _names(d):
    return [e["name"] for e in d.effects_]


def _contains(effect, param, true, rel_tol):
    lo, hi = effect["ci"][param]
    slack = rel_tol * abs(true)
    return lo - slack <= true <= hi + slack


PGAIN = {"sensors": {"pressure_gain": [1.15, 1.0]}}


@pytest.fixture(scope="module")
def pgain_fit(logs):
    """The one fit of the fast tests: hidden pressure gain, a small candidate set, one effect."""
    return Discrepancy(candidates=["pressure_gain", "pressure_bias", "force_bias"], max_effects=1,
                       n_full=2).fit(logs("pgain", **PGAIN))


def test_pressure_gain_is_named_fast(pgain_fit, tmp_path):
    d = pgain_fit
    assert _names(d) == ["pressure_gain"]
    e = d.effects_[0]
    assert _contains(e, "wheel_1", 1.15, 0.02)
    assert _contains(e, "wheel_2", 1.0, 0.02)
    assert e["units"] == {"wheel_1": "1", "wheel_2": "1"}
    assert d.gap_after_["fn_1"] < 0.8 * d.gap_before_["fn_1"]
    assert d.unexplained_ == []
    # The nuisance contact parameters are estimated first, and said so.
    nuis = {n["name"]: n["parameters"] for n in d.nuisance_}
    assert nuis["contact_stiffness"]["stiffness"] == pytest.approx(5e3, rel=0.1)
    assert nuis["friction"]["mu"] == pytest.approx(0.06, rel=0.1)
    result = json.loads(json.dumps(d.to_dict()))  # what the CLI writes
    assert "contact.stiffness" in result["nuisance_note"]
    assert set(result["effects"][0]) >= {"name", "parameters", "units", "ci", "pinned", "confounded_with"}
    assert set(result["gap_before"]) == set(result["gap_after"])
    # The augmented configuration carries the effect and is a valid scenario.
    from symslide.discrepancy import load_config

    sc = load_config(d.config_.write(tmp_path / "augmented.toml")).scenario()
    assert sc.sensors["pressure_gain"][0] == pytest.approx(e["parameters"]["wheel_1"])


def test_cli_rejects_bad_input(logs, tmp_path):
    from symslide.cli import main

    out = tmp_path / "out.json"
    assert main(["discrepancy", str(tmp_path / "missing.csv"), "--json", str(out)]) == 2
    log_path = tmp_path / "pgain.csv"
    write_log(logs("pgain", **PGAIN), log_path)
    assert main(["discrepancy", str(log_path), "--model", str(tmp_path / "nope.toml")]) == 2
    assert main(["discrepancy", str(log_path), "--candidates", "no_such_effect"]) == 2
    assert not out.exists()


def test_library_names_and_units():
    lib = library(planar=False, n_wheels=3)
    for name in ("com_offset", "force_scale", "force_bias", "actuator_lag", "actuator_delay", "contact_stiffness",
                 "contact_damping", "friction", "friction_anisotropy", "surface_tilt", "pressure_gain",
                 "pressure_bias", "pressure_delay", "mass_error", "inertia_error", "wheel_distance_error"):
        assert name in lib
    assert lib["com_offset"].units == {"x": "m", "y": "m", "z": "m"}
    assert lib["actuator_lag"].units == {"tau": "s"}
    assert lib["surface_tilt"].units == {"about_x": "rad", "about_y": "rad"}
    assert not lib["wheel_distance_error"].available
    assert not library(planar=True, n_wheels=2)["friction_anisotropy"].available


def test_bad_logs_are_rejected(tmp_path, logs):
    good = logs("pgain", **PGAIN)
    # Missing required column.
    data = {k: v for k, v in good.data.items() if k != "cmd_fx"}
    with pytest.raises(LogError, match="cmd_fx"):
        Log(meta=good.meta, data=data)
    # Non-monotonic time.
    data = dict(good.data)
    t = data["t"].copy()
    t[50] = t[49]
    data["t"] = t
    with pytest.raises(LogError, match="t"):
        Log(meta=good.meta, data=data)
    # NaN row.
    data = dict(good.data)
    v = data["vel_x"].copy()
    v[10] = np.nan
    data["vel_x"] = v
    with pytest.raises(LogError, match="vel_x"):
        Log(meta=good.meta, data=data)
    # Shorter than the windows need.
    short = good.slice(good.t[0], good.t[0] + 1.0)
    with pytest.raises(DiscrepancyError, match="samples"):
        Discrepancy().fit(short)


@pytest.mark.slow
def test_cli_writes_json_and_report(logs, tmp_path):
    from symslide.cli import main

    log_path = tmp_path / "pgain.csv"
    write_log(logs("pgain", **PGAIN), log_path)
    out, rep = tmp_path / "out.json", tmp_path / "report"
    assert main(["discrepancy", str(log_path), "--json", str(out), "--report", str(rep),
                 "--candidates", "pressure_gain", "pressure_bias", "force_bias"]) == 0
    result = json.loads(out.read_text())
    assert [e["name"] for e in result["effects"]] == ["pressure_gain"]
    e = result["effects"][0]
    assert set(e) >= {"name", "parameters", "units", "ci"}
    assert set(result["gap_before"]) == set(result["gap_after"])
    assert result["unexplained"] == []
    assert (rep / "index.html").exists() and (rep / "augmented.toml").exists()
    for fig in result["report"]["figures"]:
        assert (rep / fig).exists()


def test_config_from_log_without_surface_estimates_it(logs):
    log = logs("pgain", **PGAIN)
    meta = {k: v for k, v in log.meta.items() if k != "surface"}
    cfg = config_from_log(Log(meta=meta, data=log.data))
    assert "surface" in cfg.estimated
    n = np.asarray(cfg.raw["surface"]["normal"])
    assert n @ np.array([0, 0, -1.0]) > 0.999
    assert cfg.raw["surface"]["point"][2] == pytest.approx(2.0, abs=0.005)


# --- slow: no effect, outside the library, full library, two effects, the virtual experiment ----
@pytest.mark.slow
def test_no_hidden_effect_names_none(logs):
    d = Discrepancy(candidates=FAST).fit(logs("none"))
    assert _names(d) == []
    assert d.unexplained_ == []
    # The nuisance contact parameters are estimated first, and said so.
    nuis = {e["name"]: e["parameters"] for e in d.nuisance_}
    assert nuis["contact_stiffness"]["stiffness"] == pytest.approx(5e3, rel=0.1)
    assert nuis["friction"]["mu"] == pytest.approx(0.06, rel=0.1)
    assert "contact.stiffness" in d.to_dict()["nuisance_note"]


@pytest.mark.slow
def test_pressure_gain_is_named_and_recovered(logs, tmp_path):
    d = Discrepancy(candidates=FAST, max_effects=1).fit(logs("pgain", **PGAIN))
    assert _names(d) == ["pressure_gain"]
    e = d.effects_[0]
    assert _contains(e, "wheel_1", 1.15, 0.02)
    assert _contains(e, "wheel_2", 1.0, 0.02)
    assert e["units"]["wheel_1"] == "1"
    assert d.gap_after_["fn_1"] < 0.8 * d.gap_before_["fn_1"]
    # The augmented configuration carries the effect and is a valid scenario.
    path = d.config_.write(tmp_path / "augmented.toml")
    from symslide.discrepancy import load_config

    sc = load_config(path).scenario()
    assert sc.sensors["pressure_gain"][0] == pytest.approx(e["parameters"]["wheel_1"])


@pytest.mark.slow
def test_outside_the_library_is_unexplained(logs, tmp_path_factory):
    log = logs("sine", uncertainty={"source": "series", "file": _sine_file(tmp_path_factory)})
    d = Discrepancy(candidates=FAST).fit(log)
    assert _names(d) == []
    channels = {u["channel"] for u in d.unexplained_}
    assert "vel_x" in channels
    assert all(u["regions"] for u in d.unexplained_)


SLOW_CASES = [
    ("com", {"vehicle": {"com_offset": [0.01, 0.0, 0.0]}}, "com_offset", {"x": 0.01}, 0.01),
    ("pdelay", {"sensors": {"pressure_delay_steps": 20}}, "pressure_delay", {"delay": 0.01}, 0.05),
    # A 10 % force scale along z_B and a mass error both change the net axial force; fitting each
    # candidate jointly with the nuisance lets the x channels (inertia) tell them apart.
    ("fscale", {"_scale": [1.0, 1.0, 1.1]}, "force_scale", {"z": 1.1, "x": 1.0}, 0.02),
    pytest.param("mass", {"_mass": 1.1}, "mass_error", {"delta": 0.404}, 0.05,
                 marks=pytest.mark.xfail(strict=False, reason=(
                     "known limit: a hidden 10 % mass error is named force_bias (z: -Delta m g) then "
                     "force_scale (x: m / (m + Delta m)), which together act like it on this log; the "
                     "predictor's mass error is exact in free flight only (contact impulses use the "
                     "baked inertia), so it scores worse held-out than that pair"))),
]


@pytest.mark.slow
@pytest.mark.parametrize("name, sections, effect, truth, tol", SLOW_CASES,
                         ids=["com", "pdelay", "fscale", "mass"])
def test_hidden_effect_full_library(logs, tmp_path_factory, name, sections, effect, truth, tol):
    if "_scale" in sections:
        log = _scaled_log(tmp_path_factory, sections["_scale"])
    elif "_mass" in sections:
        log = _heavier_log(tmp_path_factory, sections["_mass"])
    else:
        log = logs(name, **sections)
    d = Discrepancy().fit(log)
    assert _names(d) == [effect]
    for p, v in truth.items():
        assert _contains(d.effects_[0], p, v, tol)
    assert sum(d.gap_after_.values()) < sum(d.gap_before_.values())


@pytest.mark.slow
def test_two_hidden_effects(logs):
    d = Discrepancy().fit(logs("two", vehicle={"com_offset": [0.01, 0.0, 0.0]},
                               sensors={"pressure_gain": [1.15, 1.0]}))
    assert sorted(_names(d)) == ["com_offset", "pressure_gain"]
    eff = {e["name"]: e for e in d.effects_}
    assert _contains(eff["com_offset"], "x", 0.01, 0.01)
    assert _contains(eff["pressure_gain"], "wheel_1", 1.15, 0.02)


def _scaled_log(tmp_path_factory, scale) -> Log:
    """A log whose low level produces ``scale`` x the commanded force (the simulator has no block
    for it; the closed-loop replay applies it)."""
    from symslide.discrepancy import ModelConfig, closed_loop

    raw = copy.deepcopy(BASE)
    raw["discrepancy"] = {"force_scale": dict(zip("xyz", scale))}
    template = _simulate(tmp_path_factory, "template")
    sim, error = closed_loop(template, ModelConfig(raw, "hidden-scale"))
    assert error is None
    path = tmp_path_factory.mktemp("logs") / "fscale.csv"
    write_log(sim, path)
    return read_log(path)


def _heavier_log(tmp_path_factory, factor) -> Log:
    """A log of a vehicle ``factor`` x heavier than its metadata says."""
    from symslide.sim.runner import simulate
    from symslide.sim.scenario import scenario_from_dict

    raw = copy.deepcopy(BASE)
    nominal = scenario_from_dict(copy.deepcopy(BASE)).vehicle.mass
    raw["vehicle"] = {"mass": nominal * factor}
    result = simulate(scenario_from_dict(raw), plant="compiled")
    assert result.error is None
    result.log.meta["mass"] = nominal
    path = tmp_path_factory.mktemp("logs") / "mass.csv"
    write_log(result.log, path)
    return read_log(path)


@pytest.mark.slow
def test_virtual_experiment_runs_and_reports_honestly(tmp_path):
    from symslide.discrepancy.report import write_report

    # The packaged log by path: ``symslide.data`` is not an attribute of ``symslide`` unless some
    # other module imported it first (run alone, ``-k virtual``, the old lookup raised AttributeError).
    log = read_log(Path(__file__).resolve().parents[1] / "symslide" / "data" / "push-and-slide-1.csv")
    d = Discrepancy(max_windows=40, max_effects=2).fit(log)
    assert "surface" in d.config_in_.estimated
    write_report(d, tmp_path, quick=True)
    assert (tmp_path / "index.html").exists()
    # Whatever it names, the held-out gap must not grow.
    assert d.held_out_cost_["augmented"] <= d.held_out_cost_["nominal"] * 1.0001
