"""Nuisance fits of the discrepancy workflow checked against direct estimates (issue 20, item 4).

The logs are symslide's own plant on the ``ceiling-push-3wheel`` scenario (three wheels, a
level ceiling, 10 s) with the board's stiffness, damping and friction left out of the metadata
(nuisance). The scenario's actuator has a 20 ms first-order lag: a nuisance-only fit on it
absorbs the lag (1500 N/m fitted as about 985 N/m, mu 0.06 as 0.09, with tight intervals), which
is what the checks must flag; the full fit with ``actuator_lag`` names the lag and recovers the
board. Without the lag the nuisance-only fit recovers the board at 1500 and 3000 N/m.
"""

from __future__ import annotations

import functools
import tomllib
import warnings

import numpy as np
import pytest

from symslide.discrepancy import Discrepancy
from symslide.discrepancy.checks import (
    REL_TOL,
    DirectEstimate,
    NuisanceWarning,
    check_nuisance,
    direct_estimates,
    static_stiffness,
)
from symslide.discrepancy.results import Effect
from symslide.io import read_log, write_log
from symslide.io.log import Log, LogError

SCENARIO = "symslide/sim/scenarios/ceiling-push-3wheel.toml"
MU = 0.06
DAMPING = 30.0


def _ceiling_log(tmp_path_factory, stiffness: float, time_constant: float) -> Log:
    from pathlib import Path

    from symslide.loop.python import simulate
    from symslide.sim.scenario import scenario_from_dict

    root = Path(__file__).resolve().parents[1]
    raw = tomllib.loads((root / SCENARIO).read_text())
    raw["contact"].update(stiffness=stiffness, damping=DAMPING, mu_roll=MU, mu_lateral=MU)
    raw["actuator"]["time_constant"] = time_constant
    raw["scenario"]["duration"] = 10.0
    result = simulate(scenario_from_dict(raw), plant="compiled")
    assert result.error is None
    result.log.meta.pop("contact", None)  # the board is unknown: nuisance
    path = tmp_path_factory.mktemp("ceiling") / f"k{int(stiffness)}-tau{time_constant}.csv"
    write_log(result.log, path)
    return read_log(path)


@pytest.fixture(scope="module")
def ceiling(tmp_path_factory):
    """The ceiling logs by (stiffness, actuator time constant), each simulated once per module."""
    @functools.cache
    def log_of(stiffness: float, time_constant: float = 0.0) -> Log:
        return _ceiling_log(tmp_path_factory, stiffness, time_constant)

    return log_of


def _effect(name: str, param: str, value: float, ci: list, at_bound: bool = False) -> Effect:
    return Effect(name=name, parameters={param: value}, units={param: "1"}, ci={param: ci}, nominal={param: 0.0},
                  pinned=[], pinned_at_bound={}, at_bound={param: value} if at_bound else {}, identifiability={},
                  fit={})


def test_check_statuses():
    """Disjoint intervals more than REL_TOL apart disagree; overlapping or close ones agree; a bound wins."""
    direct = {"friction.mu": DirectEstimate(0.040, (0.039, 0.041), 100, "FT ratio"),
              "contact_stiffness.stiffness": "the surface was estimated from the log"}
    far = _effect("friction", "mu", 0.0188, [0.0119, 0.0256])  # the virtual experiment's nuisance fit
    close = _effect("friction", "mu", 0.040 * (1 + REL_TOL / 2), [0.0419, 0.0421])  # disjoint but 5 % apart
    overlapping = _effect("friction", "mu", 0.030, [0.020, 0.0395])
    bound = _effect("friction", "mu", 1.0, [0.9, 1.1], at_bound=True)
    stiff = _effect("contact_stiffness", "stiffness", 2347.0, [1491.0, 3694.0])
    status = [c.status for c in check_nuisance([far, close, overlapping, bound, stiff], direct)]
    assert status == ["disagrees", "agrees", "agrees", "at_bound", "no direct estimate"]
    checks = check_nuisance([far, stiff], direct)
    assert [c.ok for c in checks] == [False, True]
    assert checks[0].to_dict()["direct_ci"] == [0.039, 0.041]
    assert "surface was estimated" in checks[1].note


@pytest.mark.slow
def test_direct_estimates_recover_the_board(ceiling):
    """Static penetration and the FT ratio recover the simulated board at 1500 and 3000 N/m."""
    for k in (1500.0, 3000.0):
        log = ceiling(k)
        est = direct_estimates(log, log.meta["surface"])
        stiff, mu = est["contact_stiffness.stiffness"], est["friction.mu"]
        assert isinstance(stiff, DirectEstimate) and isinstance(mu, DirectEstimate), est
        assert stiff.value == pytest.approx(k, rel=0.03), stiff
        assert stiff.ci[0] < stiff.value < stiff.ci[1]
        assert mu.value == pytest.approx(MU, rel=0.03), mu
    assert "not observable" in direct_estimates(log, None)["contact_stiffness.stiffness"]


@pytest.mark.slow
def test_static_stiffness_needs_static_contact(ceiling):
    log = ceiling(1500.0)
    surface = log.meta["surface"]
    far = np.asarray(surface["point"]) - 0.05 * np.asarray(surface["normal"])  # 5 cm beyond the wheels
    with pytest.raises(LogError, match="static samples with every wheel loaded"):
        static_stiffness(log, far, surface["normal"])


@pytest.mark.slow
@pytest.mark.parametrize("k", [1500.0, 3000.0])
def test_nuisance_only_fit_recovers_the_board(ceiling, k):
    """Without a hidden effect the nuisance fit recovers stiffness, damping and friction (CI or 20 %)
    and every check passes."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", NuisanceWarning)
        d = Discrepancy(candidates=[], max_effects=0, max_windows=40).fit(ceiling(k))
    fitted = {e.name: e for e in d.nuisance_}
    for name, param, truth in (("contact_stiffness", "stiffness", k), ("contact_damping", "damping", DAMPING),
                               ("friction", "mu", MU)):
        e = fitted[name]
        lo, hi = e.ci[param]
        assert lo <= truth <= hi or e.parameters[param] == pytest.approx(truth, rel=0.2), (name, e.parameters, e.ci)
    status = {f"{c.effect}.{c.parameter}": c.status for c in d.nuisance_checks_}
    assert status == {"contact_stiffness.stiffness": "agrees", "contact_damping.damping": "no direct estimate",
                      "friction.mu": "agrees"}
    assert [c["status"] for c in d.to_dict()["nuisance_checks"]] == list(status.values())


@pytest.mark.slow
def test_missing_lag_is_flagged_and_then_found(ceiling):
    """A 20 ms actuator lag the null model lacks: the nuisance-only fit takes it up (stiffness and
    friction off by a third, tight intervals) and both checks say so; fitted with ``actuator_lag``
    the lag is named and the board recovered."""
    log = ceiling(1500.0, 0.02)
    with pytest.warns(NuisanceWarning, match="disagrees"):
        alone = Discrepancy(candidates=[], max_effects=0, max_windows=40).fit(log)
    status = {f"{c.effect}.{c.parameter}": c.status for c in alone.nuisance_checks_}
    assert status["contact_stiffness.stiffness"] == "disagrees" and status["friction.mu"] == "disagrees", status
    assert "DISAGREES" in alone.summary()
    with warnings.catch_warnings():
        warnings.simplefilter("error", NuisanceWarning)
        d = Discrepancy(candidates=["actuator_lag"], max_effects=1, max_windows=40).fit(log)
    assert [e.name for e in d.effects_] == ["actuator_lag"]
    assert d.effects_[0].parameters["tau"] == pytest.approx(0.02, rel=0.1)
    fitted = {e.name: e.parameters for e in d.nuisance_}
    assert fitted["contact_stiffness"]["stiffness"] == pytest.approx(1500.0, rel=0.2)
    assert fitted["friction"]["mu"] == pytest.approx(MU, rel=0.2)
    assert all(c.ok for c in d.nuisance_checks_), d.nuisance_checks_
