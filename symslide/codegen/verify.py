"""Prove the generated C controller: differential test against the Python reference, and closed loops in both plants."""

from __future__ import annotations

import shutil
import tempfile
import time

import numpy as np

from . import generator, layout
from .layout import MEASUREMENTS, OUTPUTS, SUPPORTED_WHEELS

__all__ = ["CLOSED_LOOP_SCENARIOS", "CLOSED_LOOP_DURATION", "EXTENDED_SCENARIOS", "EXTENDED_GAINS", "STATE_TOLERANCE",
           "DIFF_TOLERANCE", "adversarial_cases", "param_sets", "compare_outputs", "differential", "closed_loop",
           "verify"]

#: The paper's scenarios (Table "Testing Scenarios", the recovery tests, the 3-wheel test).
CLOSED_LOOP_SCENARIOS = ("paper-a", "paper-b", "paper-c", "paper-d", "paper-recovery-0", "paper-recovery-10",
                         "paper-recovery-20", "paper-3wheel")
#: Simulated seconds per closed-loop run in ``--verify`` (the presets run 14-22 s; ``--full`` runs them whole):
#: approach, touchdown, push and the first slide segments, where modes switch.
CLOSED_LOOP_DURATION = 8.0
#: The extended law's closed loops (issue 16): these scenarios again with every new term on.
EXTENDED_SCENARIOS = ("paper-3wheel",)
EXTENDED_GAINS = {"mu_hat": 0.05, "k_rate": 1.0, "k_In": 0.5, "hysteresis": 0.5, "k_n_recovery": 0.8}
STATE_TOLERANCE = 1e-9
DIFF_TOLERANCE = 1e-12
_STATE_COLUMNS = ("pos_x", "pos_y", "pos_z", "quat_w", "quat_x", "quat_y", "quat_z", "vel_x", "vel_y", "vel_z",
                  "omega_x", "omega_y", "omega_z")


def param_sets(n_wheels: int, rng: np.random.Generator) -> list[tuple[str, dict]]:
    """Parameter sets of the differential test: defaults, random gains and margins, tight saturation.

    The random set also turns on every term of the extended law with random gains.
    """
    base = layout.default_params(n_wheels)
    rand = {k: v.copy() for k, v in base.items()}
    for key in ("k_p", "k_d", "k_R", "k_w"):
        rand[key] = rng.uniform(0.0, 40.0, 3)
    rand["k_f"], rand["k_I"] = rng.uniform(0, 2, 1), rng.uniform(0, 5, 1)
    rand["k_n"] = rng.uniform(0.0, 3.0, layout.MAX_WHEELS)
    # The extended law (issue 16): every new term on.
    rand.update(k_n_recovery=rng.uniform(0.0, 3.0, layout.MAX_WHEELS), k_rate=rng.uniform(0.1, 3.0, 1),
                k_In=rng.uniform(0.1, 5.0, 1), mu_hat=rng.uniform(0.02, 0.3, 1),
                slide_speed_eps=rng.uniform(0.005, 0.1, 1), hysteresis=rng.uniform(0.1, 1.0, 1))
    rand["tau_max"] = rng.uniform(0.2, 10.0, 3)
    rand["delta_F"] = rng.uniform(0.0, 3.0, 1)
    rand["dt"] = 1.0 / rng.uniform(20.0, 1000.0, 1)  # as the Python block computes it from its rate
    tight = {k: v.copy() for k, v in base.items()}
    tight.update(force_max=np.array([20.0]), tau_max=np.array([0.3, 0.3, 0.3]), position_max=np.array([5.0]),
                 velocity_max=np.array([2.0]), pressure_max=np.array([50.0]), quaternion_max=np.array([1.0]))
    return [("defaults", base), ("random", rand), ("tight-limits", tight)]


def adversarial_cases(params: dict, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(measurements (count, flat), state (count, flat ``layout.STATE``)): random and adversarial families, mixed.

    The state: a random force integral and e_n integrals, random previous contact flags.

    Families: nominal flight and contact; pressures on the contact margin (delta_F and its
    neighbouring doubles, 0); large pressure differences that drive the torque into
    saturation; NaN and infinities in random elements (whole quaternions too); huge values
    (1e300, 1e20, the plausibility limits and their neighbours); zero quaternions.
    """
    n = int(params["n_wheels"][0])
    sl = layout.offsets(MEASUREMENTS)
    dF = float(params["delta_F"][0])
    M = np.zeros((count, layout.flat_size(MEASUREMENTS)))

    def unit_quat(k):
        q = rng.normal(size=(k, 4))
        if n == 2:  # the planar model reads a rotation about y
            th = rng.normal(size=k) * 0.5
            q = np.column_stack([np.cos(th / 2), np.zeros(k), -np.sin(th / 2), np.zeros(k)])
        return q / np.linalg.norm(q, axis=1, keepdims=True)

    M[:, sl["position"]] = rng.normal(size=(count, 3)) * [1.0, 1.0, 2.0]
    M[:, sl["quaternion"]] = unit_quat(count)
    M[:, sl["velocity"]] = rng.normal(size=(count, 3))
    M[:, sl["omega"]] = rng.normal(size=(count, 3))
    M[:, sl["est_wrench"]] = rng.normal(size=(count, 6)) * 10.0
    M[:, sl["pressure"].start:sl["pressure"].start + n] = rng.uniform(0.0, 10.0, (count, n))
    M[:, sl["ref_position"]] = M[:, sl["position"]] + rng.normal(size=(count, 3)) * 0.2
    near = rng.random(count) < 0.5
    M[:, sl["ref_quaternion"]] = np.where(near[:, None], M[:, sl["quaternion"]], unit_quat(count))
    M[:, sl["ref_velocity"]] = rng.normal(size=(count, 3)) * 0.5
    M[:, sl["ref_acceleration"]] = rng.normal(size=(count, 3)) * 0.5
    M[:, sl["ref_force"]] = np.where(rng.random((count, 1)) < 0.2, 0.0, rng.uniform(0.0, 20.0, (count, 1)))
    integral = np.zeros((count, layout.flat_size(layout.STATE)))
    st = layout.offsets(layout.STATE)
    integral[:, 0] = rng.normal(size=count) * 3.0
    integral[:, st["integral_n"]] = rng.normal(size=(count, layout.MAX_WHEELS)) * 0.5
    integral[:, st["contact_prev"]] = rng.integers(0, 2, (count, layout.MAX_WHEELS))

    family = rng.integers(0, 6, count)
    pstart = sl["pressure"].start
    # 1: pressures on the contact margin
    idx = np.flatnonzero(family == 1)
    choices = np.array([dF, np.nextafter(dF, -np.inf), np.nextafter(dF, np.inf), 0.0, 2 * dF + 1.0])
    M[idx, pstart:pstart + n] = choices[rng.integers(0, len(choices), (len(idx), n))]
    # 2: torque saturation: large pressure differences, some exactly balanced
    idx = np.flatnonzero(family == 2)
    M[idx, pstart:pstart + n] = rng.uniform(0.0, 60.0, (len(idx), n))
    bal = idx[rng.random(len(idx)) < 0.2]
    M[bal, pstart:pstart + n] = M[bal, pstart:pstart + 1]
    # 3: NaN / inf in random elements
    idx = np.flatnonzero(family == 3)
    used = np.concatenate([np.arange(sl[f.name].start, sl[f.name].start + (n if f.name == "pressure" else f.size))
                           for f in MEASUREMENTS])
    specials = np.array([np.nan, np.inf, -np.inf])
    for k in idx:
        cols = rng.choice(used, size=rng.integers(1, 4), replace=False)
        M[k, cols] = specials[rng.integers(0, 3, len(cols))]
        if rng.random() < 0.2:
            M[k, sl["quaternion"] if rng.random() < 0.5 else sl["ref_quaternion"]] = np.nan
    # 4: huge values and the plausibility limits
    idx = np.flatnonzero(family == 4)
    for k in idx:
        cols = rng.choice(used, size=rng.integers(1, 4), replace=False)
        for c in cols:
            f = next(f for f in MEASUREMENTS if sl[f.name].start <= c < sl[f.name].stop)
            lim = float(params[f.limit][0])
            M[k, c] = rng.choice([1e300, -1e300, 1e20, -1e20, lim, -lim, np.nextafter(lim, np.inf),
                                  np.nextafter(-lim, -np.inf), np.nextafter(lim, 0.0)])
    # 5: zero quaternions (finite: passed through) and free flight
    idx = np.flatnonzero(family == 5)
    half = idx[: len(idx) // 2]
    M[half, sl["quaternion"]] = 0.0
    M[idx[len(idx) // 2:], pstart:pstart + n] = 0.0
    return M, integral


def compare_outputs(a: np.ndarray, b: np.ndarray) -> dict:
    """Max abs difference of the real outputs where both are finite, and discrete mismatches."""
    sl = layout.offsets(OUTPUTS)
    real = [sl["wrench"], sl["e_n"], sl["integral"], sl["integral_n"]]
    x, y = np.concatenate([a[:, s] for s in real], axis=1), np.concatenate([b[:, s] for s in real], axis=1)
    both = np.isfinite(x) & np.isfinite(y)
    err = float(np.max(np.abs(x[both] - y[both]), initial=0.0))
    finite_mismatch = int(np.count_nonzero(np.isfinite(x) != np.isfinite(y)))
    discrete = [sl[k] for k in ("mode", "contact_mask", "fault", "beta")]
    mism = int(np.count_nonzero(np.any(np.concatenate([a[:, s] != b[:, s] for s in discrete], axis=1), axis=1)))
    return {"max_abs_error": err, "mode_mismatches": mism + finite_mismatch}


def differential(cases_per_set: int = 8000, python_cases_per_set: int = 300, seed: int = 0,
                 wheels=SUPPORTED_WHEELS, library=None) -> dict:
    """C against the Python reference on random and adversarial inputs.

    For every wheel count and parameter set (:func:`param_sets`): ``cases_per_set`` cases through
    the C step and the batched reference (:func:`symslide.codegen.reference.reference_step_many`),
    and the first ``python_cases_per_set`` of them also through the closed loop's Python block
    (``NormalForceController``). Returns the issue's ``differential`` object plus details.
    """
    from ..control import Gains, NormalForceController
    from .bindings import load_library
    from .reference import python_controller_step, reference_step_many

    lib = library or load_library()
    rng = np.random.default_rng(seed)
    total, worst, mism, details = 0, 0.0, 0, []
    families = {"fault_cases": 0, "range_cases": 0, "saturated_torque": 0}
    for n in wheels:
        for label, params in param_sets(n, rng):
            meas, integral = adversarial_cases(params, cases_per_set, rng)
            state = lib.new_state()
            lib.init(state, params)
            c_out = lib.step_many(state, meas, integral)
            ref = reference_step_many(params, meas, integral)
            cmp = compare_outputs(c_out, ref)
            sl = layout.offsets(OUTPUTS)
            fault = c_out[:, sl["fault"]][:, 0].astype(int)
            families["fault_cases"] += int(np.count_nonzero(fault & 1))
            families["range_cases"] += int(np.count_nonzero(fault & 2))
            tau = np.abs(c_out[:, sl["wrench"]][:, 3:])
            families["saturated_torque"] += int(np.count_nonzero(np.any(tau == params["tau_max"], axis=1)))
            # The closed loop's own Python block, on a subset (it steps one case at a time).
            geometry = layout._default_geometry(n)
            g = params
            planes = 1 if n == 2 else n
            gains = Gains(k_p=tuple(g["k_p"]), k_d=tuple(g["k_d"]), k_R=tuple(g["k_R"]), k_w=tuple(g["k_w"]),
                          k_f=float(g["k_f"][0]), k_I=float(g["k_I"][0]),
                          k_n=tuple(g["k_n"][:planes]), tau_max=tuple(g["tau_max"]),
                          delta_F=float(g["delta_F"][0]), k_n_recovery=tuple(g["k_n_recovery"][:planes]),
                          k_rate=float(g["k_rate"][0]), k_In=float(g["k_In"][0]), mu_hat=float(g["mu_hat"][0]),
                          slide_speed_eps=float(g["slide_speed_eps"][0]), hysteresis=float(g["hysteresis"][0]))
            py = NormalForceController(geometry, gains=gains, rate_hz=1.0 / float(g["dt"][0]))
            k = min(python_cases_per_set, cases_per_set)
            py_out = python_controller_step(py, params, meas[:k], integral[:k])
            cmp_py = compare_outputs(c_out[:k], py_out)
            details.append({"wheels": n, "params": label, "cases": cases_per_set, **cmp,
                            "python_block_cases": k, "python_block_max_abs_error": cmp_py["max_abs_error"],
                            "python_block_mode_mismatches": cmp_py["mode_mismatches"]})
            total += cases_per_set
            worst = max(worst, cmp["max_abs_error"], cmp_py["max_abs_error"])
            mism += cmp["mode_mismatches"] + cmp_py["mode_mismatches"]
    return {"cases": total, "max_abs_error": worst, "mode_mismatches": mism, "tolerance": DIFF_TOLERANCE,
            "coverage": families, "per_set": details}


def _state_matrix(log) -> np.ndarray:
    return np.column_stack([np.asarray(log.data[c], dtype=float) for c in _STATE_COLUMNS])


def _outcome(summary: dict) -> tuple:
    return (summary.get("full_contact_reached"), summary.get("tipover"), summary.get("detached"),
            summary.get("unstable"), str(summary.get("tipover_intervals")), summary.get("error"))


def closed_loop(scenario: str, plant: str, duration: float | None = CLOSED_LOOP_DURATION, library=None,
                directory=None, gains: dict | None = None) -> dict:
    """One scenario with the Python controller and with the C controller (same seed, same plant).

    ``library`` (a loaded :class:`~symslide.codegen.bindings.ControllerLibrary`) or ``directory``
    (a generated folder) selects the C; default: generated in memory from the current model.
    ``gains`` overrides keys of the scenario's ``[controller]`` table (the run is labelled so).
    """
    from ..loop.python import simulate
    from ..sim.scenario import load_scenario
    from .bindings import GeneratedController, load_library

    sc = load_scenario(scenario)
    if gains:
        sc = sc.replace(controller=gains)
        scenario = f"{scenario} (extended law)"
    if duration is not None:
        duration = min(duration, sc.duration)
    py = simulate(sc, "normal-force", plant=plant, duration=duration)
    c_ctrl = GeneratedController(sc.geometry, sc.vehicle, sc.gains, sc.controller_rate_hz,
                                 library=library or load_library(directory))
    c = simulate(sc, c_ctrl, plant=plant, duration=duration)
    a, b = _state_matrix(py.log), _state_matrix(c.log)
    if a.shape != b.shape:
        diff = float("inf")
    else:
        diff = float(np.max(np.abs(a - b), initial=0.0))
    cmd = ("cmd_fx", "cmd_fy", "cmd_fz", "cmd_tx", "cmd_ty", "cmd_tz")
    cmd_diff = float("inf") if a.shape != b.shape else float(max(
        np.max(np.abs(np.asarray(py.log.data[k]) - np.asarray(c.log.data[k]))) for k in cmd))
    same = _outcome(py.summary) == _outcome(c.summary)
    return {"scenario": scenario, "plant": plant, "max_abs_state_diff": diff, "same_outcome": bool(same),
            "duration": duration if duration is not None else sc.duration, "samples": int(len(a)),
            "max_abs_command_diff": cmd_diff, "tipover": bool(py.summary.get("tipover")),
            "python_error": py.error, "c_error": c.error}


def verify(scenarios=CLOSED_LOOP_SCENARIOS, plants=("symslide", "mujoco"),
           duration: float | None = CLOSED_LOOP_DURATION, cases_per_set: int = 8000, seed: int = 0,
           directory=None, progress=None, jobs: int = 1, extended=EXTENDED_SCENARIOS) -> dict:
    """Return the issue's verification: differential plus closed loops; ``passed`` when all hold.

    Parameters
    ----------
    scenarios : sequence of str
        Scenario presets or TOML files.
    plants : sequence of str
        ``symslide`` (the complementarity-contact simulator), ``compiled``, ``mujoco``.
    duration : float or None
        Simulated seconds per run (None: each scenario's own duration).
    cases_per_set : int
        Differential cases per wheel count and parameter set (3 sets x 5 wheel counts).
    directory : path, optional
        Verify the C in this generated folder instead of a fresh in-memory generation.
    progress : callable, optional
        Called with a short message after each part.
    jobs : int
        Closed-loop runs in parallel processes (each pair of runs stays in one process).
    extended : sequence of str
        Scenarios run once more per plant with the extended law on (:data:`EXTENDED_GAINS`).
    """
    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    scratch = None
    if directory is None:  # one generation for every run (the workers load this very C)
        scratch = tempfile.mkdtemp(prefix="symslide-verify-")
        generator.write(scratch)
        directory = scratch
    try:
        runs: list[tuple[str, str, dict | None]] = [(name, plant, None) for plant in plants for name in scenarios]
        runs += [(name, plant, EXTENDED_GAINS) for plant in plants for name in extended]
        return _verify(runs, duration, cases_per_set, seed, directory, say, jobs, t0)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def _verify(runs, duration, cases_per_set, seed, directory, say, jobs, t0) -> dict:
    from .bindings import load_library

    lib = load_library(directory)
    diff = differential(cases_per_set=cases_per_set, seed=seed, library=lib)
    say(f"differential: {diff['cases']} cases, max abs error {diff['max_abs_error']:.3g}, "
        f"{diff['mode_mismatches']} mismatches ({time.perf_counter() - t0:.0f} s)")
    loops = []

    def report(r):
        loops.append(r)
        say(f"closed loop {r['scenario']} ({r['plant']}): max state diff {r['max_abs_state_diff']:.3g}, "
            f"same outcome {r['same_outcome']} ({time.perf_counter() - t0:.0f} s)")

    if jobs > 1 and len(runs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(closed_loop, name, plant, duration, None, directory, gains)
                       for name, plant, gains in runs]
            for f in futures:
                report(f.result())
    else:
        for name, plant, gains in runs:
            report(closed_loop(name, plant, duration, library=lib, gains=gains))
    passed = (diff["cases"] >= 100_000 and diff["max_abs_error"] <= DIFF_TOLERANCE and diff["mode_mismatches"] == 0
              and all(r["max_abs_state_diff"] <= STATE_TOLERANCE and r["same_outcome"] for r in loops))
    return {
        "differential": {"cases": diff["cases"], "max_abs_error": diff["max_abs_error"],
                         "mode_mismatches": diff["mode_mismatches"]},
        "closed_loop": [{k: r[k] for k in ("scenario", "plant", "max_abs_state_diff", "same_outcome")} for r in loops],
        "passed": bool(passed),
        "details": {
            "source_hash": lib.source_hash, "library": str(lib.path), "seconds": time.perf_counter() - t0,
            "differential": diff, "closed_loop": loops, "state_tolerance": STATE_TOLERANCE,
            "closed_loop_note": ("each run is cut to the first "
                                 f"{duration:g} s of the scenario (approach, touchdown, push, first slides) to keep "
                                 "--verify short; --full runs every scenario to its end") if duration is not None
            else "every scenario run to its end",
        },
    }

