"""Scenarios as data, and the closed loop that runs them."""

import numpy as np
import pytest

from symslide.control import Controller, ControlOutput
from symslide.io import read_log, write_log
from symslide.loop.python import simulate
from symslide.sim import contact as contact_module
from symslide.sim.lcp import LCPError
from symslide.sim.scenario import PRESET_NAMES, ScenarioError, load_scenario, scenario_from_dict


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_every_preset_loads(name):
    sc = load_scenario(name)
    assert sc.duration > sc.reference.slide_end - 1e-9
    assert sc.geometry.n_wheels == (2 if sc.model == "planar" else 3)


def test_paper_cases_follow_the_table():
    a, b, c, d = (load_scenario(f"paper-{k}") for k in "abcd")
    assert b.reference.a_max == 5 * a.reference.a_max and d.reference.a_max == 5 * c.reference.a_max
    assert c.reference.push_force == 0.5 * a.reference.push_force
    assert load_scenario("paper-recovery-20").reference.attitude_error_deg == (0.0, 20.0)


@pytest.mark.parametrize("raw, message", [
    ({"contact": {"stifness": 1e4}}, "contact.stifness: unknown key"),
    ({"vehicle": {"mass": -1.0}}, "vehicle.mass"),
    ({"contact": {"mu_roll": -0.1}}, "contact.mu_roll"),
    ({"surface": {"normal": [0, 0, 0]}}, "surface.normal"),
    ({"contact": {"stiffness": [1e4, 1e4]}}, "contact.stiffness: 2 values for 3 wheels"),
    ({"scenario": {"model": "planar"}, "geometry": {"preset": "3-wheel"}}, "planar model needs 2 wheels"),
    ({"geometry": {"wheel_angles_deg": [90, 210, 330], "n_wheels": 4}}, "geometry.n_wheels"),
    ({"scenario": {"dt": 0.01}}, "scenario.dt"),
    ({"controller": {"name": "pid"}}, "controller.name"),
    ({"controller": {"rate_hz": 300.0}}, "controller.rate_hz"),
    ({"reference": {"slide_axes": ["z"]}}, "reference.slide_axes"),
    ({"sensor": {}}, "unknown section"),
    ({"uncertainty": {"source": "constant", "axes": "some"}}, "uncertainty.axes"),
    ({"vehicle": {"gravity": 0.0}}, "vehicle.gravity: must be > 0"),
    ({"actuator": {"torque_limit": [5.0, 5.0, 5.0]}}, "actuator.torque_limit: expected a number"),
    ({"actuator": {"force_limit": [50.0]}}, "actuator.force_limit: expected a number"),
    ({"sensors": {"observer_gain": [30.0, 30.0]}}, "sensors.observer_gain: expected a number"),
])
def test_bad_scenarios_name_the_key(raw, message):
    with pytest.raises(ScenarioError, match=message):
        scenario_from_dict(raw, source="bad.toml")


def test_bad_toml_file_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[scenario\nname = 1\n")
    with pytest.raises(ScenarioError, match="broken.toml: not valid TOML"):
        load_scenario(path)


def test_closed_loop_writes_a_valid_log_with_ground_truth(tmp_path):
    sc = load_scenario("paper-a").replace(uncertainty={"source": "none"})
    result = simulate(sc, duration=3.0)
    assert result.error is None
    log = result.log
    assert log.n_samples == 300 and log.meta["sample_rate_hz"] == 100.0
    for col in ("fn_1", "true_fn_2", "true_gap_1", "est_fz", "ft_fz", "ref_fz", "contact_mask"):
        assert log.has(col)
    s = result.summary
    assert s["full_contact_reached"] and s["complementarity_residual_max"] < 1e-9
    # Pushing with the reference force once in contact: the true normal forces carry it.
    late = log.t > 2.5
    np.testing.assert_allclose(log.normal_forces(true=True)[late].sum(axis=1).mean(), 15.0, rtol=0.1)
    path = write_log(log, tmp_path / "run.csv")
    again = read_log(path)
    np.testing.assert_array_equal(again["true_fn_1"], log["true_fn_1"])


class _Counting(Controller):
    name = "counting"
    rate_hz = 50.0

    def __init__(self):
        self.calls = 0
        self.reset()

    def _law(self, meas, fault):
        self.calls += 1
        weight = 4.04 * 9.81
        return ControlOutput(wrench=np.array([0, 0, weight, 0, 0, 0.0]), mode=0, contact_mask=0)


def test_controller_runs_at_its_rate_with_zero_order_hold():
    sc = load_scenario("paper-a")
    ctrl = _Counting()
    result = simulate(sc, controller=ctrl, duration=0.5)
    assert ctrl.calls == 25
    assert result.log.n_samples == 25 and result.log.meta["sample_rate_hz"] == 50.0


def test_solver_failure_is_reported_with_step_and_data(monkeypatch):
    sc = load_scenario("paper-a")
    calls = {"n": 0}
    real = contact_module.solve_lcp

    def failing(M, q, **kw):
        calls["n"] += 1
        if calls["n"] > 5:
            raise LCPError("injected failure", M, q)
        return real(M, q, **kw)

    monkeypatch.setattr(contact_module, "solve_lcp", failing)
    result = simulate(sc, duration=3.0)
    assert result.error is not None and "injected failure" in result.error
    assert "step" in result.error and "M =" in result.error and "q =" in result.error
    assert result.summary["unstable"] and result.log.n_samples > 0


def test_injected_uncertainty_shows_up_in_the_true_push():
    """f_Z^sim = f_Z - F_unc,z: the force loop regulates the estimate, so the true push is short
    by the injected axial error (the paper's Sec. Simulator Setup)."""
    from symslide.loop.python import build_loop

    sc = load_scenario("paper-a").replace(uncertainty={"source": "constant", "bias": [0, 0, 2.0, 0, 0, 0]})
    result = simulate(sc, duration=3.0)
    late = result.log.t > 2.5
    push = result.log.normal_forces(true=True)[late].sum(axis=1).mean()
    np.testing.assert_allclose(push, 15.0 - 2.0, rtol=0.05)
    assert build_loop(sc).lowlevel.uncertainty(1.0)[2] == 2.0


def test_identified_uncertainty_replays_from_the_push_and_scales():
    from symslide.loop.python import build_loop

    sc = load_scenario("paper-d")
    base = build_loop(sc).lowlevel.uncertainty
    tripled = build_loop(sc.replace(uncertainty={"scale": 3.0})).lowlevel.uncertainty
    for t in (0.5, 2.5, 4.0, 9.0):
        np.testing.assert_allclose(tripled(t), 3.0 * base(t))
    # Zero before the push starts, the identified (planar-masked) values after it.
    np.testing.assert_array_equal(base(1.0), 0.0)
    assert np.any(base(3.0) != 0) and base(3.0)[1] == 0 and base(3.0)[3] == 0
    with pytest.raises(ScenarioError, match="uncertainty.kind"):
        scenario_from_dict({"uncertainty": {"source": "identified", "kind": "gaussian"}})
    with pytest.raises(ScenarioError, match="uncertainty.scale"):
        scenario_from_dict({"uncertainty": {"scale": -1}})


@pytest.mark.parametrize("name", ["paper-a", "ceiling-push-3wheel"])
def test_compiled_plant_reproduces_the_closed_loop(name):
    sc = load_scenario(name)
    python = simulate(sc, duration=2.5).log
    compiled = simulate(sc, plant="compiled", duration=2.5).log
    for col in ("pos_x", "pos_z", "quat_y", "true_fn_1", "true_fn_2", "cmd_fz", "cmd_ty"):
        np.testing.assert_allclose(compiled[col], python[col], rtol=1e-6, atol=1e-6, err_msg=col)
