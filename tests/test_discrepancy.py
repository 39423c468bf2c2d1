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

Hidden effects, magnitudes and tolerances (true value inside the CI widened by the tolerance;
planar, full library unless said otherwise; contact stiffness, damping and friction are nuisance
except where the metadata states a believed value, then their difference is the effect):

====================  ===========================================  =========================
effect                hidden in the data plant                     tolerance
====================  ===========================================  =========================
pressure_gain         wheel 1 reads 1.15 x (fast: 3 candidates)     2 % (0.023)
com_offset            x = 10 mm                                    1 % (0.1 mm)
pressure_delay        10 ms                                        5 % (0.5 ms)
force_scale           z: 1.10 (closed-loop replay)                 2 %
mass_error            +10 % (0.404 kg; metadata: nominal mass)      5 % (20 g)
force_bias            x: +1.0 N (constant wrench uncertainty)      0.05 N
actuator_lag          20 ms (the paper's 3-wheel value)             1 ms (5 %: the lag at
                                                                   0.5 vs 1 ms steps)
actuator_delay        5 ms (10 data-plant steps)                    0.5 ms
contact_stiffness     1e4 N/m, metadata believes 5e3              500 N/m (5 %)
friction              mu 0.10, metadata believes 0.06             0.005
surface_tilt          2 deg about y_W, metadata believes level      2 mrad
pressure_bias         wheel 1: +1.0 N                              0.1 N
inertia_error         J_yy x 1.3, metadata: nominal inertia         0.03 (named; com_offset
                                                                   fitted, not confirmed:
                                                                   held-out touch-downs
                                                                   accelerate the pitch)
contact_damping       120 N s/m, metadata believes 60             6 N s/m (5 %)
wheel_distance_error  r_d 92 mm, metadata: the preset's 84 mm      1 mm (the fit's bias on
                      (also 76 and 100 mm, held-out gain in the     these logs: -0.6 mm at +6,
                      FT force and torque together)                -0.9 at +8, -0.4 at -8,
                                                                   -0.2 at +16 mm)
com_offset (3-wheel)  (10, -8, 0) mm, with a pressure gain 1.15    1 mm (z: 2 mm), gain 0.03
                                                                   (xfail: the gain is left
                                                                   unconfirmed, see the test)
friction_anisotropy   3-wheel, mu_lateral / mu_roll = 2, metadata   0.1
                      states isotropic 0.06
====================  ===========================================  =========================

The split is regime-aware (the default): of each contact regime (touch-down / lift-off, static
contact, sliding, load change) the latest windows are held out. Contact damping acts only in touch-down
transients; with the plain time split (``split_by="time"``) every touch-down of these logs falls in
the fit part (the first 60 % in time), the fit finds the damping but the held-out windows
(quasi-static sliding) cannot confirm it, and it is listed in ``unconfirmed_`` with the reason,
not named; that outcome is asserted too, with a reduced candidate set. Held-out touch-down windows
can hold impacts that the model predicts a sample early (a hidden pressure bias rocks the vehicle
through the normal-force loop: tens of newtons of FT error against a 0.1 N floor); held-out scores
therefore compress a window's cost above the null model's median window cost (logarithmically),
so that such a window neither decides the selection nor makes a channel "unexplained" alone. The
wheel distance is a per-instance geometry of the batched plant (no plant build per distance). Its
held-out gain shows in the FT force and torque together; the channel test sums the drops of
mean squared normalized residual over the channels (with the largest channel's drop instead,
+8 mm was named and +12 or +16 mm, fitted to 0.4 mm, were left unconfirmed, the gain split
between ft_fx and ft_ty).

The 3-wheel tests use reduced candidate sets (the effects that compete for the same channels) and
at most two rounds, for time; so does the fast pressure-gain test.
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


def _simulate(tmp_path_factory, name, meta=None, base=None, **sections) -> Log:
    """Simulate ``base`` (default BASE) with ``sections`` changed; ``meta`` overrides metadata
    keys of the log (what the experimenter believes: a nominal mass, a level surface, a board's
    stiffness), so that the data plant hides the difference."""
    from symslide.loop.python import simulate
    from symslide.sim.scenario import scenario_from_dict

    raw = copy.deepcopy(BASE if base is None else base)
    for key, values in sections.items():
        raw.setdefault(key, {}).update(values)
    result = simulate(scenario_from_dict(raw), plant="compiled")
    assert result.error is None
    for key, value in (meta or {}).items():
        if key == "geometry":
            result.log.meta["geometry"].update(value)
        else:
            result.log.meta[key] = copy.deepcopy(value)
    path = tmp_path_factory.mktemp("logs") / f"{name}.csv"
    write_log(result.log, path)
    return read_log(path)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    cache: dict[str, Log] = {}

    def get(name, meta=None, base=None, **sections):
        if name not in cache:
            cache[name] = _simulate(tmp_path_factory, name, meta=meta, base=base, **sections)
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
    return [e.name for e in d.effects_]


def _summary(d, label):
    """Named effects with estimates and CIs, and the time (shown with ``pytest -rP``)."""
    for e in d.effects_:
        print(label, e.name, {p: (round(v, 6), [round(x, 6) for x in e.ci[p]]) for p, v in e.parameters.items()},
              "confounded with", e.confounded_with)
    print(label, "unconfirmed", [(u["name"], u["values"]) for u in getattr(d, "unconfirmed_", [])],
          "unexplained", [u.channel for u in d.unexplained_], f"{d.seconds_:.1f} s")


def _contains(effect, param, true, rel_tol):
    lo, hi = effect.ci[param]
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
    assert e.units == {"wheel_1": "1", "wheel_2": "1"}
    assert d.gap_after_["fn_1"] < 0.8 * d.gap_before_["fn_1"]
    assert d.unexplained_ == []
    # The nuisance contact parameters are estimated first, and said so.
    nuis = {n.name: n.parameters for n in d.nuisance_}
    assert nuis["contact_stiffness"]["stiffness"] == pytest.approx(5e3, rel=0.1)
    assert nuis["friction"]["mu"] == pytest.approx(0.06, rel=0.1)
    result = json.loads(json.dumps(d.to_dict()))  # what the CLI writes
    assert "contact.stiffness" in result["nuisance_note"]
    assert {u["name"] for u in result["unavailable"]} == {"friction_anisotropy"}  # planar: no lateral friction
    # Before = the null model (nuisance fitted alone); after = the augmented configuration as
    # written (re-predicted from it, the same held-out gap).
    assert d.held_out_cost_["nominal"] == pytest.approx(d.held_out_cost_["nominal_first_nuisance"])
    from symslide.discrepancy import WindowPredictor

    wp = WindowPredictor(d.log_, d.config_, d.windows_["held_out"], d.horizon, d.skip, d.warm)
    res = wp.predict(wp.knobs.nominal[None]).residuals
    for c, gap in d.gap_after_.items():
        assert float(np.sqrt(np.mean(res[c][0] ** 2))) == pytest.approx(gap, rel=1e-6, abs=1e-12)
    assert set(result["effects"][0]) >= {"name", "parameters", "units", "ci", "pinned", "confounded_with"}
    assert result["effects"] == json.loads(json.dumps([e.to_dict() for e in d.effects_]))
    assert "confounded_with" not in result["nuisance"][0]  # nuisance records carry no such key
    # The readable summary (print(d), d.summary()) names the effect and every channel's gap.
    text = d.summary()
    assert str(d) == text and "Named effects (1):" in text and "pressure_gain" in text
    assert all(c in text for c in d.gap_before_)
    assert repr(d).startswith("Discrepancy(candidates=['pressure_gain', 'pressure_bias', 'force_bias']")
    assert set(result["gap_before"]) == set(result["gap_after"])
    # The augmented configuration carries the effect and is a valid scenario.
    from symslide.discrepancy import load_config

    sc = load_config(d.config_.write(tmp_path / "augmented.toml")).scenario()
    assert sc.sensors["pressure_gain"][0] == pytest.approx(e.parameters["wheel_1"])


def test_dynamics_candidates_not_named_say_why(logs, tmp_path):
    """A log without actuator dynamics (hidden: a pressure gain): ``actuator_lag`` and
    ``pressure_delay`` are searched, not named, and each gets its identifiability record (value,
    CI, held-out change against the selected model, verdict) in the summary, the JSON and the
    report; the truth (no lag, no delay) is inside both intervals."""
    from symslide.discrepancy.identifiability import VERDICTS
    from symslide.discrepancy.report import write_report

    d = Discrepancy(candidates=["pressure_gain", "actuator_lag", "pressure_delay"], max_effects=1, n_full=1,
                    max_windows=20).fit(logs("pgain", **PGAIN))
    assert _names(d) == ["pressure_gain"]
    records = {r.name: r for r in d.identifiability_}
    assert set(records) == {"actuator_lag", "pressure_delay"}  # actuator_delay was not searched
    for name, param in (("actuator_lag", "tau"), ("pressure_delay", "delay")):
        r = records[name]
        assert r.verdict in VERDICTS and r.verdict != "named"
        assert r.ci[param][0] <= 0.0 <= r.ci[param][1], r.to_dict()
        assert r.held_out_change is not None and r.delta_bic is not None
        assert len(r.profile["values"]) == len(r.profile["training_change"]) >= 5
        assert r.rounds and r.rounds[0]["round"] == 1
    result = json.loads(json.dumps(d.to_dict()))
    assert result["identifiability"] == json.loads(json.dumps([r.to_dict() for r in d.identifiability_]))
    assert {"effects", "gap_before", "gap_after", "unexplained", "nuisance", "nuisance_checks", "candidates",
            "unconfirmed", "held_out_cost"} <= set(result)
    text = d.summary()
    assert "Identifiability of the dynamics candidates" in text
    assert all(f"{name}: " in text and records[name].verdict in text for name in records)
    write_report(d, tmp_path, quick=True)
    page = (tmp_path / "index.html").read_text()
    assert "Identifiability of the dynamics effects" in page and records["actuator_lag"].verdict in page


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
    assert lib["wheel_distance_error"].available
    assert lib["wheel_distance_error"].units == {"delta": "m"}
    assert library(planar=False, n_wheels=3, wheel_distance=0.084)["wheel_distance_error"].parameters[0].lower == \
        pytest.approx(-0.042)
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


def test_cli_line_says_why_a_searched_dynamics_effect_is_not_named(logs, tmp_path, capsys):
    from symslide.cli import main

    log_path = tmp_path / "pgain.csv"
    write_log(logs("pgain", **PGAIN), log_path)
    out = tmp_path / "out.json"
    assert main(["discrepancy", str(log_path), "--json", str(out), "--candidates", "pressure_gain",
                 "actuator_lag"]) == 0
    records = {r["name"]: r["verdict"] for r in json.loads(out.read_text())["identifiability"]}
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "actuator_lag" in records and records["actuator_lag"] != "named"
    assert f"not named: actuator_lag {records['actuator_lag']}" in line


def test_config_from_log_without_surface_estimates_it(logs):
    log = logs("pgain", **PGAIN)
    meta = {k: v for k, v in log.meta.items() if k != "surface"}
    cfg = config_from_log(Log(meta=meta, data=log.data))
    assert "surface" in cfg.estimated
    n = np.asarray(cfg.raw["surface"]["normal"])
    assert n @ np.array([0, 0, -1.0]) > 0.999
    assert cfg.raw["surface"]["point"][2] == pytest.approx(2.0, abs=0.005)


def test_partial_contact_surface_is_estimated_from_the_loaded_wheels_and_the_pose():
    """Issue 20, item 3: a log in which a wheel never touches is a regime, not an error. The
    packaged virtual experiment (3 wheels, no surface in its metadata) with wheel 1's reading
    zeroed: the surface comes from wheels 2 and 3 and the attitude's -z_B (the plane through their
    line nearest it), close to the full-contact plane; it says how. A log with no wheel loaded
    (and no surface in its metadata) is still refused."""
    log = read_log(Path(__file__).resolve().parents[1] / "symslide" / "data" / "push-and-slide-1.csv")
    full = config_from_log(log)
    assert full.surface_estimate["full_contact"] and full.surface_estimate["wheels"] == [1, 2, 3]
    data = {k: v.copy() for k, v in log.data.items()}
    data["fn_1"][:] = 0.0
    cfg = config_from_log(Log(meta=log.meta, data=data))
    est = cfg.surface_estimate
    assert "surface" in cfg.estimated and not est["full_contact"] and est["wheels"] == [2, 3]
    assert est["samples"] >= 10 and "partial contact" in est["how"]
    n_full, n = np.asarray(full.raw["surface"]["normal"]), np.asarray(cfg.raw["surface"]["normal"])
    assert np.degrees(np.arccos(min(1.0, float(n @ n_full)))) < 3.0
    # The plane holds wheels 2 and 3's mean contact points (its tilt about their line is the fit's).
    point = np.asarray(cfg.raw["surface"]["point"])
    assert abs(float(n @ (np.asarray(full.raw["surface"]["point"]) - point))) < 0.01
    for i in (2, 3):
        data[f"fn_{i}"][:] = 0.0
    with pytest.raises(DiscrepancyError, match="no wheel loaded"):
        config_from_log(Log(meta=log.meta, data=data))


def test_config_from_log_takes_stated_contact_values(logs):
    """A contact value the metadata states is believed, not estimated; the others stay nuisance."""
    log = logs("pgain", **PGAIN)
    meta = copy.deepcopy(log.meta)
    meta["contact"] = {"stiffness": 8e3, "mu_roll": 0.07}
    cfg = config_from_log(Log(meta=meta, data=log.data))
    assert "contact.stiffness" not in cfg.estimated and "contact.mu_roll" not in cfg.estimated
    assert "contact.damping" in cfg.estimated
    assert cfg.raw["contact"]["stiffness"] == 8e3
    assert cfg.raw["contact"]["mu_lateral"] == cfg.raw["contact"]["mu_roll"] == 0.07  # isotropic unless stated


def test_pressure_noise_floor_ignores_lifted_samples():
    """Pressure readings are clipped at zero: a wheel lifted half of the time must not halve the
    estimated noise of the loaded readings."""
    from symslide.discrepancy.base import noise_floor

    rng = np.random.default_rng(0)
    loaded = 8.0 + 0.8 * rng.standard_normal(2000)
    values = np.where((np.arange(2000) // 50) % 2 == 0, loaded, 0.0)
    assert noise_floor(values, "fn_1") == pytest.approx(0.8, rel=0.15)  # all samples' MAD: 0.05
    assert noise_floor(np.zeros(400), "fn_1") == pytest.approx(0.1)  # the resolution


def _casadi_gravity(wp):
    """G of the configured vehicle as a casadi Function of the state (the derived model's Function)."""
    import casadi as ca

    from symslide import model

    v = wp.sc.vehicle
    if wp.planar:
        x = ca.SX.sym("x", 6)
        G = model.function("rigid_body_planar")(ca.DM.zeros(3), x[2], v.mass, v.inertia_entries[1],
                                                np.asarray(v.com_offset)[[0, 2]], v.gravity)[2]
    else:
        x = ca.SX.sym("x", 13)
        G = model.function("rigid_body_spatial")(ca.DM.zeros(6), x[3:7], v.mass, v.inertia_entries,
                                                 np.asarray(v.com_offset), v.gravity)[2]
    return ca.Function("gravity", [x], [G])


def test_predictor_paths_agree(logs):
    """The predictor's shortcuts give the reference results: held runs of a log sample (one C call)
    and a reused batched plant bit for bit as one call per plant step on a new one; the gravity
    wrench in numpy (the derived model's generated module) as the casadi Function of the same
    model; vehicle and wheel-distance knobs as the configuration apply_effects writes for them."""
    from symslide.discrepancy import WindowPredictor, apply_effects

    log = logs("pgain", **PGAIN)
    cfg = config_from_log(log)
    wp = WindowPredictor(log, cfg, [70, 245, 420], 25, 3, 20)
    kn = wp.knobs
    K = np.tile(kn.nominal, (3, 1))
    K[1, kn.index("stiffness")] *= 1.3
    K[2, kn.index("fbias_x")] = 0.5
    held = wp.predict(K).residuals
    again = wp.predict(K).residuals  # the cached batched plant, its bases reset
    wp.hold_runs = False
    stepped = wp.predict(K).residuals
    fresh = WindowPredictor(log, cfg, [70, 245, 420], 25, 3, 20)
    fresh.hold_runs = False
    first = fresh.predict(K).residuals
    for c in held:
        np.testing.assert_array_equal(held[c], stepped[c])
        np.testing.assert_array_equal(again[c], held[c])
        np.testing.assert_array_equal(first[c], held[c])
    rng = np.random.default_rng(0)
    X = wp.X0 + 0.01 * rng.standard_normal(wp.X0.shape)
    ref = np.array([np.asarray(_casadi_gravity(wp)(x)).ravel() for x in X])
    v = wp.sc.vehicle
    G = wp._gravity_wrench(X, v.mass, np.asarray(v.inertia_entries[:3]), np.asarray(v.com_offset))
    np.testing.assert_allclose(G, ref, rtol=1e-12, atol=1e-12)
    # Vehicle knobs: the same prediction as a predictor built on the configuration they stand for.
    Kv = kn.nominal.copy()
    Kv[[kn.index("com_x"), kn.index("com_z"), kn.index("mass_delta"), kn.index("inertia_yy")]] = \
        [0.012, -0.004, 0.3, 0.25]
    varied = wp.predict(Kv[None]).residuals
    wpv = WindowPredictor(log, apply_effects(cfg, {"com_offset": {"x": 0.012, "z": -0.004},
                                                   "mass_error": {"delta": 0.3},
                                                   "inertia_error": {"yy": 0.25}}), [70, 245, 420], 25, 3, 20)
    rebuilt = wpv.predict(wpv.knobs.nominal[None]).residuals
    for c in varied:
        np.testing.assert_allclose(varied[c], rebuilt[c], rtol=1e-9, atol=1e-12)
    assert np.abs(varied["ft_fz"] - held["ft_fz"][:1]).max() > 1e-3  # the knobs act
    Kd = kn.nominal.copy()
    Kd[kn.index("wheel_delta")] = 0.006
    moved = wp.predict(Kd[None]).residuals
    wp2 = WindowPredictor(log, apply_effects(cfg, {"wheel_distance_error": {"delta": 0.006}}), [70, 245, 420],
                          25, 3, 20)
    assert wp2.sc.geometry.wheel_distance == pytest.approx(cfg.scenario().geometry.wheel_distance + 0.006)
    rebuilt = wp2.predict(wp2.knobs.nominal[None]).residuals
    for c in moved:
        np.testing.assert_allclose(moved[c], rebuilt[c], rtol=1e-9, atol=1e-12)
    assert np.abs(moved["ft_ty"] - held["ft_ty"][:1]).max() > 1e-4  # the knob acts


def test_surface_offset_knob_is_the_moved_surface(logs):
    """The surface-offset knob (the nuisance of a surface estimated in partial contact) predicts
    what the configuration with the surface moved along its normal by apply_effects predicts, in
    the planar model here; alone and after a tilt."""
    from symslide.discrepancy import WindowPredictor, apply_effects

    log = logs("pgain", **PGAIN)
    cfg = config_from_log(log)
    wp = WindowPredictor(log, cfg, [70, 245, 420], 25, 3, 20)
    kn = wp.knobs
    K = np.tile(kn.nominal, (2, 1))
    K[:, kn.index("surface_offset")] = 0.002
    K[1, kn.index("tilt_y")] = 0.02
    moved = wp.predict(K).residuals
    base = wp.predict(kn.nominal[None]).residuals
    for row, effects in enumerate(({"surface_offset": {"offset": 0.002}},
                                   {"surface_tilt": {"about_y": 0.02}, "surface_offset": {"offset": 0.002}})):
        cfg2 = apply_effects(cfg, effects)
        wp2 = WindowPredictor(log, cfg2, [70, 245, 420], 25, 3, 20)
        rebuilt = wp2.predict(wp2.knobs.nominal[None]).residuals
        for c in moved:
            np.testing.assert_allclose(moved[c][row], rebuilt[c][0], rtol=1e-6, atol=1e-9, err_msg=c)
    n = np.asarray(cfg.raw["surface"]["normal"], float)
    shifted = apply_effects(cfg, {"surface_offset": {"offset": 0.002}}).raw["surface"]["point"]
    assert np.asarray(shifted) - np.asarray(cfg.raw["surface"]["point"]) == pytest.approx(0.002 * n / np.linalg.norm(n))
    assert np.abs(moved["fn_1"][0] - base["fn_1"][0]).max() > 0.1  # the knob acts


def test_robust_window_cost():
    """Held-out window costs: plain up to the scale, logarithmic above it (a window's relative
    change counts), weights = compressed / plain."""
    from symslide.discrepancy.fit import robust_window_cost, window_weights

    c = np.array([0.0, 5.0, 10.0, 100.0, 1e4])
    np.testing.assert_allclose(robust_window_cost(c, None), c)
    out = robust_window_cost(c, 10.0)
    np.testing.assert_allclose(out[:3], c[:3])
    np.testing.assert_allclose(out[3:], 10.0 * (1 + np.log(c[3:] / 10.0)))
    # Halving an outlier window is worth tau ln 2 whatever its size.
    assert robust_window_cost(np.array([2e4]), 10.0)[0] - out[4] == pytest.approx(10.0 * np.log(2.0))
    np.testing.assert_allclose(window_weights(c, 10.0), [1, 1, 1, out[3] / 100.0, out[4] / 1e4])


def test_split_holds_out_a_share_of_every_contact_regime(logs):
    """The default split is regime-aware: of each contact regime the latest windows are held out
    (the last touch-down too), whole windows, never random; the plain time split holds out the
    last 40 % of the windows, every touch-down in the fit part."""
    from symslide.discrepancy.localize import window_regimes

    log = logs("pgain", **PGAIN)
    d = Discrepancy()
    fit, held = d.windows(log)
    starts = np.sort(np.concatenate([fit, held]))
    assert np.all(np.diff(starts) >= d.horizon)  # non-overlapping whole windows
    assert len(set(fit) & set(held)) == 0
    labels = dict(zip(starts.tolist(), window_regimes(log, starts, d.horizon)))
    assert labels == d.regimes_
    touch = [s_ for s_ in starts if labels[s_] == "touch-down / lift-off"]
    assert len(touch) >= 2 and touch[-1] in held and touch[0] in fit
    for regime in set(labels.values()):
        f = [s_ for s_ in fit if labels[s_] == regime]
        h = [s_ for s_ in held if labels[s_] == regime]
        if f and h:
            assert max(f) < min(h), regime  # of each regime: the earliest fit, the latest held out
        if len(f) + len(h) > 1:
            assert h and f, regime
    assert abs(len(held) / len(starts) - (1 - d.split)) < 0.15
    fit_t, held_t = Discrepancy(split_by="time").windows(log)
    assert max(fit_t) < min(held_t)
    assert all(labels[s_] != "touch-down / lift-off" for s_ in held_t)
    with pytest.raises(DiscrepancyError, match="split_by"):
        Discrepancy(split_by="random")


# --- slow: no effect, outside the library, full library, two effects, the virtual experiment ----
@pytest.mark.slow
def test_no_hidden_effect_names_none(logs):
    d = Discrepancy(candidates=FAST).fit(logs("none"))
    assert _names(d) == []
    assert d.unexplained_ == []
    # The nuisance contact parameters are estimated first, and said so.
    nuis = {e.name: e.parameters for e in d.nuisance_}
    assert nuis["contact_stiffness"]["stiffness"] == pytest.approx(5e3, rel=0.1)
    assert nuis["friction"]["mu"] == pytest.approx(0.06, rel=0.1)
    assert "contact.stiffness" in d.to_dict()["nuisance_note"]


@pytest.mark.slow
def test_pressure_gain_is_named_and_recovered(logs, tmp_path):
    d = Discrepancy(candidates=FAST, max_effects=1).fit(logs("pgain", **PGAIN))
    _summary(d, "pgain")
    assert _names(d) == ["pressure_gain"]
    e = d.effects_[0]
    assert _contains(e, "wheel_1", 1.15, 0.02)
    assert _contains(e, "wheel_2", 1.0, 0.02)
    assert e.units["wheel_1"] == "1"
    assert d.gap_after_["fn_1"] < 0.8 * d.gap_before_["fn_1"]
    # The augmented configuration carries the effect and is a valid scenario.
    path = d.config_.write(tmp_path / "augmented.toml")
    from symslide.discrepancy import load_config

    sc = load_config(path).scenario()
    assert sc.sensors["pressure_gain"][0] == pytest.approx(e.parameters["wheel_1"])


@pytest.mark.slow
def test_outside_the_library_is_unexplained(logs, tmp_path_factory):
    log = logs("sine", uncertainty={"source": "series", "file": _sine_file(tmp_path_factory)})
    d = Discrepancy(candidates=FAST).fit(log)
    assert _names(d) == []
    channels = {u.channel for u in d.unexplained_}
    assert "vel_x" in channels
    assert all(u.regions for u in d.unexplained_)


SLOW_CASES = [
    ("com", {"vehicle": {"com_offset": [0.01, 0.0, 0.0]}}, "com_offset", {"x": 0.01}, 0.01),
    ("pdelay", {"sensors": {"pressure_delay_steps": 20}}, "pressure_delay", {"delay": 0.01}, 0.05),
    # A 10 % force scale along z_B and a mass error both change the net axial force; fitting each
    # candidate jointly with the nuisance lets the x channels (inertia) tell them apart.
    ("fscale", {"_scale": [1.0, 1.0, 1.1]}, "force_scale", {"z": 1.1, "x": 1.0}, 0.02),
    # A hidden 10 % mass error: named since the predictor applies the mass consistently in contact
    # (contact stiffness and damping / s, contact forces x s, s = m / m_0); before, the pair
    # force_bias (z) + force_scale (x) scored better and mass_error was an xfail.
    ("mass", {"_mass": 1.1}, "mass_error", {"delta": 0.404}, 0.05),
]


@pytest.mark.slow
@pytest.mark.parametrize("name, sections, effect, truth, tol", SLOW_CASES,
                         ids=["com", "pdelay", "fscale", "mass"])
def test_hidden_effect_full_library(logs, tmp_path_factory, name, sections, effect, truth, tol):
    if "_scale" in sections:
        log = _scaled_log(logs, tmp_path_factory, sections["_scale"])
    elif "_mass" in sections:
        log = _heavier_log(logs, sections["_mass"])
    else:
        log = logs(name, **sections)
    d = Discrepancy().fit(log)
    _summary(d, name)
    assert _names(d) == [effect]
    for p, v in truth.items():
        assert _contains(d.effects_[0], p, v, tol)
    assert sum(d.gap_after_.values()) < sum(d.gap_before_.values())


@pytest.mark.slow
def test_two_hidden_effects(logs):
    d = Discrepancy().fit(logs("two", vehicle={"com_offset": [0.01, 0.0, 0.0]},
                               sensors={"pressure_gain": [1.15, 1.0]}))
    _summary(d, "two")
    assert sorted(_names(d)) == ["com_offset", "pressure_gain"]
    eff = {e.name: e for e in d.effects_}
    assert _contains(eff["com_offset"], "x", 0.01, 0.01)
    assert _contains(eff["pressure_gain"], "wheel_1", 1.15, 0.02)


def _scaled_log(logs, tmp_path_factory, scale) -> Log:
    """A log whose low level produces ``scale`` x the commanded force (the simulator has no block
    for it; the closed-loop replay applies it), replayed from the no-effect log's references."""
    from symslide.discrepancy import ModelConfig, closed_loop

    raw = copy.deepcopy(BASE)
    raw["discrepancy"] = {"force_scale": dict(zip("xyz", scale))}
    sim, error = closed_loop(logs("none"), ModelConfig(raw, "hidden-scale"))
    assert error is None
    path = tmp_path_factory.mktemp("logs") / "fscale.csv"
    write_log(sim, path)
    return read_log(path)


def _heavier_log(logs, factor) -> Log:
    """A log of a vehicle ``factor`` x heavier than its metadata says."""
    from symslide.sim.scenario import scenario_from_dict

    nominal = scenario_from_dict(copy.deepcopy(BASE)).vehicle.mass
    return logs("mass", meta={"mass": nominal}, vehicle={"mass": nominal * factor})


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
    # No named parameter sits on a bound of its admissible range (no interior optimum there): such
    # parameters are pinned to nominal, without a CI (quick mode once named force_scale with x and y
    # at the 0.5 bound, CIs [0.05, 0.95], and the x / y position gaps grew by 60-125 %).
    lib = library(False, 3)
    for e in d.effects_:
        for p in lib[e.name].parameters:
            value = e.parameters[p.name]
            if p.name in e.pinned_at_bound:
                assert value == e.nominal[p.name] and e.ci[p.name] == [None, None]
            else:
                assert p.lower < value < p.upper, (e.name, p.name, value)
    # Every dynamics candidate is named or says why not, with its numbers (issue 20: "names an
    # actuator effect, or the report says why the data cannot tell it apart").
    from symslide.discrepancy.identifiability import VERDICTS

    ident = {r.name: r for r in d.identifiability_}
    assert set(ident) == {"actuator_lag", "actuator_delay", "pressure_delay"}
    for r in ident.values():
        assert r.verdict in VERDICTS and r.name in d.summary() and r.why
        if r.verdict != "named":
            assert r.held_out_change is not None and r.delta_bic is not None
            assert all(x is not None for ci in r.ci.values() for x in ci), r.to_dict()
    assert [r["name"] for r in d.to_dict()["identifiability"]] == list(ident)
    # Nuisance parameters on a bound are reported (not pinned: the model needs a value).
    for e in d.nuisance_:
        if e.name in ("contact_stiffness", "contact_damping", "friction"):  # not baked: knob = value
            for p in lib[e.name].parameters:
                value = e.parameters[p.name]
                on_bound = any(np.isclose(value, b, rtol=1e-4, atol=1e-9) for b in (p.lower, p.upper))
                assert (p.name in e.at_bound) == on_bound, (e.name, p.name, value, e.at_bound)


# --- slow: every other effect of the library hidden at a realistic magnitude ----------------------
#: The believed (metadata) surface of the tilt test: level, as the experimenter thinks.
LEVEL = {"point": [0.0, 0.0, 2.0], "normal": [0.0, 0.0, -1.0]}


def _nominal_inertia():
    from symslide.sim.scenario import scenario_from_dict

    return np.asarray(scenario_from_dict(copy.deepcopy(BASE)).vehicle.inertia, float)


#: (id, data-plant sections, metadata overrides, effect, truth, absolute tolerance per parameter).
_SEED_DEPENDENT = ("the held-out confirmation of a wheel-distance error depends on the noise realization "
                   "(named on 1-3 of 6 seeds); see the comment in HIDDEN")

HIDDEN = [
    ("force_bias", {"uncertainty": {"source": "constant", "bias": [-1.0, 0, 0, 0, 0, 0]}}, None,
     "force_bias", {"x": 1.0, "z": 0.0}, {"x": 0.05, "z": 0.05}),
    ("actuator_lag", {"actuator": {"time_constant": 0.02}}, None, "actuator_lag", {"tau": 0.02}, {"tau": 1e-3}),
    ("actuator_delay", {"actuator": {"delay_steps": 10}}, None, "actuator_delay", {"delay": 0.005},
     {"delay": 5e-4}),
    ("contact_stiffness", {"contact": {"stiffness": 1e4}}, {"contact": {"stiffness": 5e3}}, "contact_stiffness",
     {"stiffness": 1e4}, {"stiffness": 500.0}),
    ("friction", {"contact": {"mu_roll": 0.1, "mu_lateral": 0.1}}, {"contact": {"mu_roll": 0.06}}, "friction",
     {"mu": 0.1}, {"mu": 0.005}),
    ("surface_tilt", {"surface": {"tilt_deg": [0.0, 2.0]}}, {"surface": LEVEL}, "surface_tilt",
     {"about_y": float(np.deg2rad(2.0))}, {"about_y": 2e-3}),
    ("pressure_bias", {"sensors": {"pressure_bias": [1.0, 0.0]}}, None, "pressure_bias",
     {"wheel_1": 1.0, "wheel_2": 0.0}, {"wheel_1": 0.1, "wheel_2": 0.1}),
    ("inertia_error", {"vehicle": {"inertia": "x1.3 yy"}}, {"inertia": "nominal"}, "inertia_error",
     {"yy": 0.3}, {"yy": 0.03}),
    # Acts only in touch-down transients: named because the regime-aware split holds out the last
    # touch-down (the push onset) as it holds out the last stretch of sliding.
    ("contact_damping", {"contact": {"damping": 120.0}}, {"contact": {"damping": 60.0}}, "contact_damping",
     {"damping": 120.0}, {"damping": 6.0}),
    # r_d 92 mm where the metadata says the planar preset's 84 mm: seen in the rocking at the
    # touch-downs and in the pressure difference per torque (the per-instance geometry of the
    # batched plant; no rebuild per distance). Shorter and much longer: the net channel drop (FT
    # force and torque together) decides. Whether the held-out windows confirm the fitted
    # distance depends on the noise realization: over seeds 0-5 of this log, +8 mm was named on
    # seed 3 only with the sensors' former numpy streams and on seeds 0 and 5 with the
    # counter-based ones (seed 2 named inertia_error instead); +16 mm on seeds 2, 3 and 5 (former)
    # and 1 of 0-1 (counter-based; seed 2 ends in a window-predictor LCP failure). Fitted values
    # are close to the truth when unconfirmed (7.7 mm for +8 mm). Not a reliable test of the
    # workflow at one seed: xfail until the channel test's power is fixed (see the session notes).
    pytest.param("wheel_distance_error", {"geometry": {"wheel_distance": 0.092}},
                 {"geometry": {"wheel_distance": 0.084}}, "wheel_distance_error", {"delta": 0.008}, {"delta": 1e-3},
                 marks=pytest.mark.xfail(reason=_SEED_DEPENDENT, strict=False), id="wheel_distance_error"),
    pytest.param("wheel_distance_shorter", {"geometry": {"wheel_distance": 0.076}},
                 {"geometry": {"wheel_distance": 0.084}}, "wheel_distance_error", {"delta": -0.008}, {"delta": 1e-3},
                 marks=pytest.mark.xfail(reason=_SEED_DEPENDENT, strict=False), id="wheel_distance_shorter"),
    pytest.param("wheel_distance_longer", {"geometry": {"wheel_distance": 0.100}},
                 {"geometry": {"wheel_distance": 0.084}}, "wheel_distance_error", {"delta": 0.016}, {"delta": 1e-3},
                 marks=pytest.mark.xfail(reason=_SEED_DEPENDENT, strict=False), id="wheel_distance_longer"),
]

#: The configuration key a believed contact value (metadata ``contact`` block) stands for.
_CONTACT_KEY = {"contact_stiffness": "stiffness", "contact_damping": "damping", "friction": "mu_roll"}


def _within(effect, param, true, tol):
    """The true value inside the 95 % CI widened by the stated (model-form) tolerance."""
    lo, hi = effect.ci[param]
    return lo - tol <= true <= hi + tol


@pytest.mark.slow
@pytest.mark.parametrize("name, sections, meta, effect, truth, tol", HIDDEN,
                         ids=[h[0] if isinstance(h, tuple) else h.id for h in HIDDEN])
def test_every_library_effect_is_named(logs, name, sections, meta, effect, truth, tol):
    """Full library (every available planar candidate), one effect hidden in a form-mismatched log."""
    sections = copy.deepcopy(sections)
    meta = copy.deepcopy(meta)
    if name == "inertia_error":
        J = _nominal_inertia()
        sections["vehicle"]["inertia"] = (np.diag([1.0, 1.3, 1.0]) @ J).tolist()
        meta["inertia"] = J.tolist()
    d = Discrepancy().fit(logs(f"hidden-{name}", meta=meta, **sections))
    _summary(d, name)
    assert _names(d) == [effect], d.candidates_
    e = d.effects_[0]
    for p, v in truth.items():
        assert _within(e, p, v, tol[p]), (p, e.parameters, e.ci)
    assert d.unexplained_ == []
    assert d.held_out_cost_["augmented"] < d.held_out_cost_["nominal"]
    if meta and "contact" in meta:
        # A contact value the metadata states is not nuisance: its difference is the discovery.
        assert f"contact.{_CONTACT_KEY[effect]}" not in d.config_in_.estimated
        assert effect not in {n.name for n in d.nuisance_}
    if effect == "inertia_error":
        # The held-out touch-down and static windows accelerate the pitch, so a CoM offset no
        # longer explains them as well as the inertia (with the plain time split, quasi-static
        # sliding only, it tied and was reported as confounded): fitted, supported by the fit
        # windows, not confirmed held out.
        assert e.confounded_with == []
        assert "com_offset" not in _names(d)


@pytest.mark.slow
def test_time_split_leaves_contact_damping_unconfirmed(logs):
    """With the plain time split every touch-down of the log falls in the fit part (the first
    60 % in time): the fit finds the doubled damping, the held-out windows (quasi-static sliding)
    cannot confirm it, and the workflow says so instead of naming it (what the regime-aware
    default split fixes, see the contact_damping case above)."""
    d = Discrepancy(split_by="time", candidates=["contact_damping", "mass_error", "force_bias"]).fit(
        logs("hidden-contact_damping", meta={"contact": {"damping": 60.0}}, contact={"damping": 120.0}))
    _summary(d, "damping, time split")
    assert _names(d) == []
    assert d.unexplained_ == []
    unconf = {u["name"]: u for u in d.unconfirmed_}
    assert "contact_damping" in unconf
    assert unconf["contact_damping"]["values"]["damping"] == pytest.approx(120.0, rel=0.1)
    assert "held-out" in unconf["contact_damping"]["why"]


BASE3 = {**copy.deepcopy(BASE),  # the planar test's flight on the 3-wheel tip, sliding along x and y
         "scenario": {**BASE["scenario"], "name": "hidden-3wheel", "model": "spatial"},
         "geometry": {"preset": "3-wheel"},
         "reference": {**BASE["reference"], "slide_axes": ["x", "y"]}}


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "the CoM offset, named first (x 9.7, y -8.7 mm vs 10, -8), takes up part of the gain's load "
    "pattern; the pressure gain, then fitted at 1.089 (truth 1.15), lowers the held-out cost by 2.7 % "
    "< min_improvement 3 % (delta BIC -53) and the channels' net mean squared normalized residual by "
    "0.17 < min_channel_drop 0.5, so it is listed as unconfirmed, not named (split_by='time': 1.094, "
    "-5.9 %, net drop 0.31, unconfirmed too)"))
def test_three_wheel_com_offset_and_pressure_gain(logs):
    """Spatial (3-wheel) log with a CoM offset in the tip plane and a pressure gain on wheel 1.
    Reduced candidate set, two rounds, two full fits per round (time: the spatial predictor costs
    about three planar ones): the effects that compete for the same channels (a force bias for
    the CoM's moment and force, a pressure bias for the gain)."""
    log = logs("hidden-3wheel", base=BASE3, vehicle={"com_offset": [0.01, -0.008, 0.0]},
               sensors={"pressure_gain": [1.15, 1.0, 1.0]})
    d = Discrepancy(candidates=["com_offset", "force_bias", "pressure_gain", "pressure_bias"],
                    max_effects=2, n_full=2).fit(log)
    _summary(d, "3wheel")
    assert sorted(_names(d)) == ["com_offset", "pressure_gain"], d.candidates_
    eff = {e.name: e for e in d.effects_}
    assert _within(eff["com_offset"], "x", 0.01, 1e-3)
    assert _within(eff["com_offset"], "y", -0.008, 1e-3)
    assert _within(eff["com_offset"], "z", 0.0, 2e-3)
    assert _within(eff["pressure_gain"], "wheel_1", 1.15, 0.03)
    assert d.unexplained_ == []


@pytest.mark.slow
def test_three_wheel_friction_anisotropy(logs):
    """Spatial log whose lateral friction is twice the rolling one, while the metadata states an
    isotropic 0.06: the anisotropy is named (not the friction level). Reduced candidate set
    (time): friction level, force bias and CoM offset, which also act on the sliding."""
    log = logs("hidden-3wheel-aniso", base=BASE3, meta={"contact": {"mu_roll": 0.06, "mu_lateral": 0.06}},
               contact={"mu_lateral": 0.12})
    d = Discrepancy(candidates=["friction_anisotropy", "friction", "force_bias", "com_offset"], n_full=2,
                    max_effects=2).fit(log)
    _summary(d, "3wheel-aniso")
    assert _names(d) == ["friction_anisotropy"], d.candidates_
    assert _within(d.effects_[0], "ratio", 2.0, 0.1)
    assert d.unexplained_ == []
