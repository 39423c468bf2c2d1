"""The discrepancy workflow's acceptance corpus on MuJoCo logs (issue 20, item 1): the cases and a runner.

Every log is made here, closed loop in MuJoCo (:func:`symslide.sim.mujoco_peer.corpus_scenario`:
soft contact, the impedance baseline, three wheels pushing 10 N on a ceiling board and sliding
along x for 10 s, 10 % pressure noise), with one library effect hidden at two magnitudes, or two
effects together, and nothing else. What the experimenter knows goes into the metadata: the
nominal vehicle, geometry and surface; the board (stiffness, damping, friction) is left out and
fitted as nuisance, except in the contact cases, where the metadata states a board and the truth
differs from it. Each case is fitted with the *whole* library, as ``symslide discrepancy`` does.

How each effect is hidden (truth -> the parameter the workflow should report):

- ``com_offset``, ``mass_error``, ``inertia_error``, ``wheel_distance_error``: the simulated
  vehicle or geometry differs from the one in the metadata;
- ``actuator_lag``, ``actuator_delay``: MuJoCo's low level lags or delays the command
  (``actuator.time_constant``, ``actuator.delay_steps`` at the 1 kHz plant);
- ``force_bias``: a constant ``uncertainty`` wrench, which the low level subtracts
  (bias b -> ``force_bias`` -b);
- ``force_scale``: the logged command is the produced one divided by the scale (the low level
  has no scale block; the log is what a miscalibrated thrust map would record);
- ``pressure_gain``, ``pressure_bias``, ``pressure_delay``: the pressure sensors (``sensors``);
- ``surface_tilt``: the board is tilted and the metadata says level;
- ``contact_stiffness``, ``contact_damping``, ``friction``: the metadata states a board that
  differs from the simulated one in that value.

``friction_anisotropy`` cannot be hidden: the MuJoCo peer's friction is isotropic
(:mod:`symslide.sim.mujoco_peer`); the symslide-plant corpus covers it (``tests/test_discrepancy.py``).

A case passes when the named effects are exactly the hidden ones and every stated parameter is
within 30 % of the truth or its 95 % CI covers it (absolute tolerances where the truth is 0 or an
angle). Run it all (about 30 logs, 2 processes)::

    python tests/mujoco_corpus.py --json corpus.json --workers 2
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: The board of the corpus scenario (truth), as the contact cases' metadata states it.
BOARD = {"mode": "compliant", "stiffness": 1500.0, "damping": 30.0, "mu_roll": 0.06, "mu_lateral": 0.06}
LEVEL = {"point": [0.0, 0.0, 2.0], "normal": [0.0, 0.0, -1.0]}
NOMINAL_MASS = 4.04
NOMINAL_INERTIA = [[0.0784, 0.0, 0.0], [0.0, 0.0818, 0.0], [0.0, 0.0, 0.1534]]
NOMINAL_WHEEL_DISTANCE = 0.084


@dataclass(frozen=True)
class Case:
    """One corpus log: what is hidden and what the workflow should name.

    ``sections`` change the corpus scenario (the truth), ``meta`` replaces metadata entries (what
    the experimenter believes), ``command_scale`` divides the logged command per body force axis
    (a hidden force scale), ``truth`` maps each hidden effect to its parameters' true values.
    """

    name: str
    seed: int
    truth: dict[str, dict[str, float]]
    sections: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    command_scale: tuple[float, float, float] | None = None


def _scaled_inertia(axis: int, factor: float) -> list[list[float]]:
    J = np.array(NOMINAL_INERTIA)
    J[axis, axis] *= factor
    return J.tolist()


def _board(**changed: float) -> dict[str, Any]:
    return {**BOARD, **changed}


def _cases() -> list[Case]:
    deg = np.deg2rad
    single = [
        Case("com_x10", 1, {"com_offset": {"x": 0.01}}, {"vehicle": {"com_offset": [0.01, 0.0, 0.0]}}),
        Case("com_y20", 2, {"com_offset": {"y": -0.02}}, {"vehicle": {"com_offset": [0.0, -0.02, 0.0]}}),
        Case("mass_up10", 1, {"mass_error": {"delta": 0.404}}, {"vehicle": {"mass": 4.444}}),
        Case("mass_down15", 2, {"mass_error": {"delta": -0.606}}, {"vehicle": {"mass": 3.434}}),
        Case("inertia_yy30", 1, {"inertia_error": {"yy": 0.3}}, {"vehicle": {"inertia": _scaled_inertia(1, 1.3)}}),
        Case("inertia_yy60", 2, {"inertia_error": {"yy": 0.6}}, {"vehicle": {"inertia": _scaled_inertia(1, 1.6)}}),
        Case("wheels_long8", 1, {"wheel_distance_error": {"delta": 0.008}}, {"geometry": {"wheel_distance": 0.092}}),
        Case("wheels_short12", 2, {"wheel_distance_error": {"delta": -0.012}},
             {"geometry": {"wheel_distance": 0.072}}),
        Case("lag20", 2, {"actuator_lag": {"tau": 0.02}}, {"actuator": {"time_constant": 0.02}}),
        Case("lag50", 1, {"actuator_lag": {"tau": 0.05}}, {"actuator": {"time_constant": 0.05}}),
        Case("delay10", 1, {"actuator_delay": {"delay": 0.010}}, {"actuator": {"delay_steps": 10}}),
        Case("delay25", 2, {"actuator_delay": {"delay": 0.025}}, {"actuator": {"delay_steps": 25}}),
        Case("fbias_x1", 1, {"force_bias": {"x": 1.0}},
             {"uncertainty": {"source": "constant", "bias": [-1.0, 0, 0, 0, 0, 0]}}),
        Case("fbias_z2", 2, {"force_bias": {"z": -2.0}},
             {"uncertainty": {"source": "constant", "bias": [0, 0, 2.0, 0, 0, 0]}}),
        Case("fscale_z110", 1, {"force_scale": {"z": 1.1}}, command_scale=(1.0, 1.0, 1.1)),
        Case("fscale_x80", 2, {"force_scale": {"x": 0.8}}, command_scale=(0.8, 1.0, 1.0)),
        Case("pgain_1_115", 1, {"pressure_gain": {"wheel_1": 1.15}}, {"sensors": {"pressure_gain": [1.15, 1.0, 1.0]}}),
        Case("pgain_2_80", 2, {"pressure_gain": {"wheel_2": 0.8}}, {"sensors": {"pressure_gain": [1.0, 0.8, 1.0]}}),
        Case("pbias_1_1", 1, {"pressure_bias": {"wheel_1": 1.0}}, {"sensors": {"pressure_bias": [1.0, 0.0, 0.0]}}),
        Case("pbias_3_m2", 2, {"pressure_bias": {"wheel_3": -2.0}}, {"sensors": {"pressure_bias": [0.0, 0.0, -2.0]}}),
        Case("pdelay8", 1, {"pressure_delay": {"delay": 0.008}}, {"sensors": {"pressure_delay_steps": 8}}),
        Case("pdelay15", 2, {"pressure_delay": {"delay": 0.015}}, {"sensors": {"pressure_delay_steps": 15}}),
        Case("tilt_x4", 2, {"surface_tilt": {"about_x": float(deg(4.0))}},
             {"surface": {"height": 2.0, "tilt_deg": [4.0, 0.0]}}),
        Case("tilt_y2", 1, {"surface_tilt": {"about_y": float(deg(2.0))}},
             {"surface": {"height": 2.0, "tilt_deg": [0.0, 2.0]}}),
        Case("stiffness_half", 1, {"contact_stiffness": {"stiffness": 1500.0}},
             meta={"contact": _board(stiffness=3000.0)}),
        Case("stiffness_double", 2, {"contact_stiffness": {"stiffness": 3000.0}},
             {"contact": {"stiffness": 3000.0}}, meta={"contact": _board()}),
        Case("damping_half", 1, {"contact_damping": {"damping": 30.0}}, meta={"contact": _board(damping=60.0)}),
        Case("damping_triple", 2, {"contact_damping": {"damping": 90.0}},
             {"contact": {"damping": 90.0}}, meta={"contact": _board()}),
        Case("friction_up", 1, {"friction": {"mu": 0.06}}, meta={"contact": _board(mu_roll=0.04, mu_lateral=0.04)}),
        Case("friction_down", 2, {"friction": {"mu": 0.03}},
             {"contact": {"mu_roll": 0.03, "mu_lateral": 0.03}}, meta={"contact": _board()}),
    ]
    pairs = [
        Case("pair_lag_com", 1, {"actuator_lag": {"tau": 0.03}, "com_offset": {"x": 0.01}},
             {"actuator": {"time_constant": 0.03}, "vehicle": {"com_offset": [0.01, 0.0, 0.0]}}),
        Case("pair_pgain_mass", 2, {"pressure_gain": {"wheel_1": 1.15}, "mass_error": {"delta": 0.404}},
             {"sensors": {"pressure_gain": [1.15, 1.0, 1.0]}, "vehicle": {"mass": 4.444}}),
        Case("pair_tilt_pbias", 1, {"surface_tilt": {"about_y": float(deg(2.0))}, "pressure_bias": {"wheel_2": 1.0}},
             {"surface": {"height": 2.0, "tilt_deg": [0.0, 2.0]}, "sensors": {"pressure_bias": [0.0, 1.0, 0.0]}}),
    ]
    noise = [Case(f"noise_s{seed}", seed, {}) for seed in range(10)]
    return single + pairs + noise


CASES: dict[str, Case] = {c.name: c for c in _cases()}

#: Absolute tolerances where 30 % of the truth means nothing (a truth of 0) or is too strict.
ABSOLUTE = {"about_x": np.deg2rad(1.0), "about_y": np.deg2rad(1.0), "x": 0.002, "y": 0.002, "z": 0.002}


def make_log(case: Case, folder: Path):
    """Simulate ``case`` in MuJoCo and return its log as read back from ``folder`` (CSV)."""
    from symslide.io import read_log, write_log
    from symslide.loop.python import simulate
    from symslide.sim.mujoco_peer import corpus_scenario
    from symslide.sim.scenario import scenario_from_dict

    result = simulate(scenario_from_dict(corpus_scenario(case.seed, **copy.deepcopy(case.sections))), plant="mujoco")
    if result.error is not None:
        raise RuntimeError(f"corpus case {case.name}: the MuJoCo run failed: {result.error}")
    log = result.log
    log.meta.pop("contact", None)
    log.meta.update({"surface": LEVEL, "mass": NOMINAL_MASS, "inertia": NOMINAL_INERTIA})
    log.meta["geometry"] = {**log.meta["geometry"], "wheel_distance": NOMINAL_WHEEL_DISTANCE}
    log.meta.update(copy.deepcopy(case.meta))
    if case.command_scale is not None:
        for axis, s in zip("xyz", case.command_scale):
            log.data[f"cmd_f{axis}"] = log.data[f"cmd_f{axis}"] / s
    path = folder / f"{case.name}.csv"
    write_log(log, path)
    return read_log(path)


def within(truth: float, value: float, ci: tuple[float, float], parameter: str, rel: float = 0.3) -> bool:
    """True where ``value`` is within ``rel`` of ``truth`` (or of the absolute tolerance) or ``ci`` covers it."""
    tol = max(rel * abs(truth), ABSOLUTE.get(parameter, 0.0))
    return abs(value - truth) <= tol or ci[0] <= truth <= ci[1]


def assess(case: Case, d) -> dict[str, Any]:
    """Compare the fitted ``Discrepancy`` with the case's truth: the record the runner writes."""
    effects = {e.name: e for e in d.effects_}
    params = {}
    for name, truth in case.truth.items():
        e = effects.get(name)
        for p, v in truth.items():
            fitted = None if e is None else e.parameters.get(p)
            ci = None if e is None else e.ci.get(p)
            ok = fitted is not None and ci is not None and within(v, fitted, tuple(ci), p)
            params[f"{name}.{p}"] = {"truth": v, "fitted": fitted, "ci": list(ci) if ci else None, "ok": bool(ok)}
    named_ok = set(effects) == set(case.truth)
    gap_b, gap_a = d.gap_before_, d.gap_after_
    return {"case": case.name, "hidden": sorted(case.truth), "named": [e.name for e in d.effects_],
            "named_ok": named_ok, "parameters": params,
            "ok": named_ok and all(p["ok"] for p in params.values()),
            "held_out_cost": dict(d.held_out_cost_),
            "unexplained": [u.channel for u in d.unexplained_],
            "nuisance_checks": {f"{c.effect}.{c.parameter}": c.status for c in d.nuisance_checks_},
            # Detectability: the null model's held-out gap over the noise floor, worst channel
            # (about 1 and below: the hidden effect leaves the held-out windows at their noise).
            "held_out_gap_floor_before": max(d.localization_before_["overall"].values()),
            # Channels the null model predicts to within half their noise floor may move by any
            # fraction of that noise; "no channel more than 10 % worse" is read on the others.
            "worst_channel_change_above_half_floor": max(
                (gap_a[c] / gap_b[c] - 1.0 for c in gap_b if gap_b[c] > 0
                 and max(d.localization_before_["overall"][c], d.localization_after_["overall"][c]) >= 0.5),
                default=0.0),
            "worst_channel_change": max((gap_a[c] / gap_b[c] - 1.0 for c in gap_b if gap_b[c] > 0), default=0.0),
            "best_channel_shrink": max((gap_b[c] / gap_a[c] for c in gap_b if gap_a[c] > 0), default=1.0)}


def run_case(name: str, logs: str | None = None) -> dict[str, Any]:
    """Make the case's log (kept in ``logs`` if given) and fit it with the whole library; never
    raises (errors are recorded)."""
    import warnings

    from symslide.discrepancy import Discrepancy

    case = CASES[name]
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            log = make_log(case, Path(logs or tmp))
            t_sim = time.perf_counter() - t0
            d = Discrepancy().fit(log)
        record = assess(case, d)
        record["summary"] = d.summary()
        record["candidates"] = d.to_dict()["candidates"]
        record["seconds"] = {"simulate": round(t_sim, 1), "fit": round(time.perf_counter() - t0 - t_sim, 1)}
    except Exception as exc:  # the runner reports every case; the error is the result
        record = {"case": name, "hidden": sorted(case.truth), "ok": False, "error": f"{type(exc).__name__}: {exc}"}
    return record


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="PATH", help="write the records here")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--only", nargs="+", metavar="CASE", choices=sorted(CASES), help="run only these cases")
    parser.add_argument("--logs", metavar="DIR", help="keep the logs in this folder")
    args = parser.parse_args(argv)
    names = args.only or list(CASES)
    if args.logs:
        Path(args.logs).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    records = []
    with ProcessPoolExecutor(args.workers) as pool:
        for record in pool.map(run_case, names, [args.logs] * len(names)):
            records.append(record)
            if args.json:  # after every case: a long run interrupted keeps what it did
                Path(args.json).write_text(json.dumps({"cases": records}, indent=1))
            params = "; ".join(f"{k} {_number(v['fitted'])} (truth {v['truth']:.4g}{'' if v['ok'] else ', OFF'})"
                               for k, v in record.get("parameters", {}).items())
            print(f"{record['case']:18s} {'ok  ' if record['ok'] else 'FAIL'} named {record.get('named')} "
                  f"{params} {record.get('error', '')} {record.get('seconds', '')}", flush=True)
    passed = sum(r["ok"] for r in records)
    print(f"{passed}/{len(records)} cases pass in {time.perf_counter() - t0:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"cases": records, "passed": passed, "total": len(records)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
