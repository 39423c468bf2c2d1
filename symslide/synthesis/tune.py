"""``symslide tune``: robust synthesis, Monte Carlo certificate, python-control analysis, report."""

from __future__ import annotations

import html
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..output import atomic_write_text, save_figure, write_json
from ..sim.contact import damping_for_ratio
from .certify import MonteCarlo, sample_scenario
from .closed_loop import THETA, SampledLoop
from .robust import RobustTuner
from .sets import UncertaintySets

__all__ = ["tune", "stability_map", "loop_analysis", "write_report", "identified_sets", "uncertainty_sets",
           "static_requirement", "budget_terms", "extended_gains", "choose_rate_gain", "certificate"]

BASELINE = {"k_n": 0.5, "tau_max": 5.0, "pressure_filter": 0.0}
#: Share of the stress set's certificate runs with rigid contact.
STRESS_RIGID_FRACTION = 0.25


def stability_map(tuner: RobustTuner, pressure_filter: float, stiffness=None, gains=None,
                  damping_ratios=(0.1, 1.0)) -> dict:
    """Spectral radius of the nominal sampled loop over (contact stiffness, k_n), per damping ratio."""
    stiffness = np.geomspace(1e3, 1e5, 21) if stiffness is None else np.asarray(stiffness, float)
    gains = np.linspace(0.0, 0.6, 61) if gains is None else np.asarray(gains, float)
    base = tuner.base()
    from dataclasses import replace

    loop = SampledLoop(replace(base, pressure_filter=pressure_filter))
    out = {"stiffness": stiffness.tolist(), "k_n": gains.tolist(), "rho": {}}
    for zeta in damping_ratios:
        th = np.tile(base.theta(), (len(stiffness), 1))
        th[:, THETA.index("stiffness")] = stiffness
        th[:, THETA.index("damping")] = damping_for_ratio(stiffness, zeta, base.vehicle.mass, base.geometry.n_wheels)
        th[:, THETA.index("pressure_filter")] = pressure_filter if pressure_filter > 0 else 1.0
        lins = loop.linearize(th, k_n=0.02)
        rho = np.array([[lin.spectral_radius(k) for k in gains] for lin in lins])
        out["rho"][f"{zeta:g}"] = rho.tolist()
    return out


def loop_analysis(tuner: RobustTuner, k_n: float, pressure_filter: float) -> dict:
    """Analyse the nominal linearized loop at k_n with python-control.

    Closed-loop poles with their damping, and the gain margin of the normal-force loop (the
    factor on k_n to the first instability, both ways).
    """
    from dataclasses import replace

    import control

    base = replace(tuner.base(), pressure_filter=pressure_filter)
    lin = SampledLoop(base).linearize(k_n=k_n)[0]
    dt = 1.0 / base.rate_hz
    m = lin.A.shape[0]
    closed = control.ss(lin.at(k_n), np.zeros((m, 1)), np.zeros((1, m)), 0, dt)
    poles = np.asarray(closed.poles())
    with np.errstate(all="ignore"):  # damp() takes logs of the zero poles of the unused states
        wn, zeta, _ = control.damp(closed, doprint=False)
    fast = np.abs(poles) > 1e-9
    worst = int(np.argmin(np.where(fast, zeta, np.inf)))
    factors = np.linspace(0.0, 10.0, 1001)
    stable = np.array([np.max(np.abs(np.linalg.eigvals(lin.at(g * k_n)))) < 1.0 for g in factors])
    above = factors[(factors > 1) & ~stable]
    below = factors[(factors < 1) & ~stable]
    return {"poles_abs_max": float(np.max(np.abs(poles))), "poles": [[float(p.real), float(p.imag)] for p in poles],
            "least_damped": {"zeta": float(zeta[worst]), "wn_rad_s": float(wn[worst])},
            "gain_margin": float(above[0]) if above.size else None,
            "lower_gain_margin": float(below[-1]) if below.size else None,
            "note": "nominal model (the scenario's contact and lag); gain margin: factor on k_n to instability "
                    "(None: none up to 10x)"}


def _worst_trace(tuner: RobustTuner, k_n: float, tau_max: float, pressure_filter: float, duration: float,
                 law: dict | None = None) -> dict:
    """Simulate the synthesis's worst model with the tuned gains (and ``law``'s): e_n and tilt over time.

    The low-level wrench is drawn from the set's model, as in the certificate.
    """
    from ..loop.python import simulate

    i = tuner.best_["worst_model"]
    sc = MonteCarlo(tuner.sets, tuner.scenario).base()
    sc = sample_scenario(sc, tuner.samples_, i, k_n, tau_max, pressure_filter, tuner.sets.pressure_noise,
                         seed=0, duration=duration, law=law, uncertainty=tuner.sets.scenario_uncertainty())
    res = simulate(sc, plant="compiled")
    log = res.log
    fn = log.normal_forces(true=True)
    R = log.rotation()
    n = np.asarray(log.meta["surface"]["normal"], float)
    tilt = np.degrees(np.arccos(np.clip(-(R[:, :, 2] @ (n / np.linalg.norm(n))), -1, 1)))
    e_n = np.roll(fn, -1, axis=1) - fn  # edge i -> i+1: f_{i+1} - f_i
    return {"sample": int(i), "t": log.t, "e_n": e_n, "tilt_deg": tilt, "summary": res.summary,
            "error": res.error, "theta": dict(zip(THETA, tuner.samples_.theta[i].tolist()))}


_IDENTIFIED_CACHE: dict[str, Any] = {}


def identified_sets(log=None):
    """``identify_sets`` of ``log`` (default: the embedded virtual experiment), cached per content hash.

    In memory and on disk (``identified/<hash>.json`` beside the kernel cache): the key is the
    log's columns and the package's Python sources (the contact sets come from the discrepancy
    workflow's nuisance fit on the replay, so a change anywhere in the estimator, the replay or
    the plant is not served a stale answer); the contact fit is most of tune's fixed cost.
    """
    import hashlib
    import json
    from dataclasses import asdict

    from .. import data
    from ..model.compiled import cache_dir
    from .identified import IdentifiedRange, IdentifiedSets, identify_sets

    log = data.virtual_experiment() if log is None else log
    h = hashlib.sha256()
    package = Path(__file__).resolve().parents[1]
    for source in sorted(package.rglob("*.py")):
        h.update(str(source.relative_to(package)).encode())
        h.update(source.read_bytes())
    for name in sorted(log.data):
        h.update(name.encode())
        h.update(np.ascontiguousarray(log.data[name]).tobytes())
    key = h.hexdigest()
    path = cache_dir().parent / "identified" / f"{key[:32]}.json"
    if key not in _IDENTIFIED_CACHE and path.is_file():
        d = json.loads(path.read_text())
        ranges = {k: IdentifiedRange(**{**r, "ci": tuple(r["ci"])}) for k, r in d.pop("ranges").items()}
        _IDENTIFIED_CACHE[key] = IdentifiedSets(ranges=ranges, **d)
    if key not in _IDENTIFIED_CACHE:
        ident = identify_sets(log)
        ident.log = str(log.path) if log.path is not None else ident.log
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(asdict(ident), default=float))
        _IDENTIFIED_CACHE[key] = ident
    return _IDENTIFIED_CACHE[key]


def uncertainty_sets(ident, which: str) -> UncertaintySets:
    """Return the ``identified`` or ``stress`` :class:`UncertaintySets` of identified ranges ``ident``.

    Both take the wrench and the push shortfall from the log; ``stress`` replaces friction and
    contact by DESIGN.md's assumed ranges (:data:`~symslide.synthesis.identified.STRESS`) and adds
    rigid contact (:data:`STRESS_RIGID_FRACTION` of its certificate runs), which no identified
    stiffness range holds.
    """
    from .identified import STRESS, STRESS_SOURCE

    short = ident.ranges["push_shortfall"]
    ranges = ident.overrides() if which == "identified" else dict(STRESS)
    # Rigid contact is a stiffness beyond any identified range: it belongs to the stress set only.
    rigid = 0.0 if which == "identified" else STRESS_RIGID_FRACTION
    sets = UncertaintySets.identified(push_shortfall=(short.lo, short.hi), rigid_fraction=rigid, **ranges)
    sets.sources["push_shortfall"] = short.source
    lo, hi = sets.stiffness
    sets.sources["rigid_fraction"] = (f"none: rigid contact lies outside the identified stiffness [{lo:.0f}, {hi:.0f}] "
                                      "N/m (it is in the stress set)" if which == "identified"
                                      else f"assumption: {rigid:.0%} of the stress set's runs")
    for name in ranges:
        sets.sources[name] = ident.ranges[name].source if which == "identified" else STRESS_SOURCE
    if "mu" in ranges:
        sets.sources["mu"] += "; sampled isotropic (mu_roll = mu_lateral: the 120 deg layout slides on their mean)"
    return sets


def static_requirement(base, sets: UncertaintySets) -> dict:
    """Evaluate the friction couple's static bound, mu < 0.5 (r_d / h) (1 - 3 delta_F / F), on the true push F.

    Each sliding state sits M / (1.5 r_d) from the even share F / 3 (M = h mu F); holding delta_F
    over a reversal needs 2 M / (1.5 r_d) < F / 3 - delta_F. With the set's largest friction and
    smallest true push: the largest mu it allows, and the r_d / h or the push that would make the
    set's mu feasible.
    """
    r_d = float(np.linalg.norm(base.geometry.contact_points[0, :2]))
    h = float(base.geometry.tip_height)
    dF = float(base.gains.delta_F)
    short = sets.push_shortfall[1] if sets.push_shortfall is not None else sets.wrench_bias[2]
    F = sets.push_force[0] - short
    mu = sets.mu[1]
    need = 1 - 2 * mu * h / r_d
    return {"r_d": r_d, "h": h, "delta_F": dF, "true_push": F, "reference_push": sets.push_force[0],
            "mu_set_max": mu, "mu_allowed": 0.5 * r_d / h * (1 - 3 * dF / F),
            "mu_allowed_at_reference": 0.5 * r_d / h * (1 - 3 * dF / sets.push_force[0]),
            "r_d_over_h_needed": 2 * mu / (1 - 3 * dF / F), "r_d_over_h": r_d / h,
            "true_push_needed": 3 * dF / need if need > 0 else None,
            "feasible": bool(mu < 0.5 * r_d / h * (1 - 3 * dF / F))}


def budget_terms(synth: dict) -> dict:
    """Return the worst model's margin term by term, named for the JSON (N)."""
    b = synth["margin_budget"]
    at = b["at_k_n"]
    return {"model": b["model"], "wheel": at["wheel"], "k_n": at["k_n"], "equilibrium": at["f_star"],
            "reversal": at["slide_reversal"], "noise_3sigma": at["noise"], "of_it_pressure": at["noise_pressure"],
            "box": at["box"], "delta_F": at["delta_F"], "margin": at["margin"]}


def _fit(sets: UncertaintySets, mu_hat: float, **kw) -> tuple[RobustTuner, dict]:
    tuner = RobustTuner(sets=sets, mu_hat=mu_hat, **kw).fit()
    return tuner, tuner.to_dict()


def _comparison(job: tuple[UncertaintySets, float, dict]) -> dict:
    """Run one comparison synthesis (in a worker process): its JSON."""
    sets, mu_hat, kw = job
    return _fit(sets, mu_hat, **kw)[1]


def _fit_beside(sets: UncertaintySets, mu_hat: float, main: dict,
                comparisons: list[tuple[UncertaintySets, float, dict]]) -> tuple[RobustTuner, dict, list[dict]]:
    """Run the main synthesis here while the comparisons run one after another in a worker process.

    A synthesis is one core's work: on two cores the comparisons take no wall time beyond the
    main one's; on one core they run here, after it.
    """
    from concurrent.futures import ProcessPoolExecutor

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if cores < 2:
        tuner, synth = _fit(sets, mu_hat, **main)
        return tuner, synth, [_comparison(job) for job in comparisons]
    with ProcessPoolExecutor(max_workers=1) as pool:
        futures = [pool.submit(_comparison, job) for job in comparisons]
        tuner, synth = _fit(sets, mu_hat, **main)
        return tuner, synth, [f.result() for f in futures]


RATE_GRID = (0.0, 1.0, 3.0)  # N m s/rad: the extended law's tilt-rate gains tried


def choose_rate_gain(sets: UncertaintySets, mu_hat: float, scenario, n_scenarios: int, seed: int,
                     progress: bool) -> dict:
    """Choose the extended law's k_rate by the worst-case margin, on models of their own seed.

    The sampled loop linearizes the rate term, so each k_rate of :data:`RATE_GRID` gets one pass
    of the synthesis on ``n_scenarios`` models drawn with ``seed`` (not the synthesis's, not the
    certificate's); the largest worst-case margin wins (to 1 mN), ties to the smaller gain.
    """
    grid = []
    for k_rate in RATE_GRID:
        _, syn = _fit(sets, mu_hat, law={"k_rate": k_rate}, scenario=scenario, n_scenarios=n_scenarios, seed=seed,
                      filters=(0.0,), sequential_passes=1, progress=progress)
        grid.append({"k_rate": k_rate, "worst_case_margin": syn["worst_case_margin"],
                     "median_margin": syn["median_margin"], "k_n": syn["k_n"], "models": n_scenarios})
    best = max(grid, key=lambda r: (round(r["worst_case_margin"], 3), -r["k_rate"]))
    return {"k_rate": best["k_rate"], "grid": grid, "seed": seed,
            "rule": f"k_rate in {list(RATE_GRID)} N m s/rad: the largest worst-case margin of one synthesis pass on "
                    f"{n_scenarios} models (seed {seed}), ties to the smaller gain"}


def _summary(synth: dict) -> dict:
    keys = ("k_n", "tau_max", "pressure_filter", "worst_case_margin", "median_margin", "models_holding",
            "models_holding_count", "stable_gain", "objective", "discarded", "law", "seconds")
    return {**{k: synth[k] for k in keys}, "budget": budget_terms(synth)}


HYSTERESIS_GRID = (0.0, 0.25, 0.5)  # N: the bands around delta_F tried


def extended_gains(sets: UncertaintySets, scenario, tuned: dict, runs: int, seed: int, progress: bool) -> dict:
    """Choose the extended law's hysteresis on a Monte Carlo pre-run (its own seed).

    The band only changes when the mode flips, which the linearization (one contact mode) cannot
    see, so each band of :data:`HYSTERESIS_GRID` is scored by the violation count of ``runs``
    samples drawn with ``seed`` (never the certificate's); ties go to the smaller band. The rest
    (k_n, tau_max, filter, mu_hat, k_rate) as tuned.
    """
    mc = MonteCarlo(sets, scenario, runs=runs, seed=seed, progress=progress)
    grid = []
    for band in HYSTERESIS_GRID:
        v = mc.verdicts({**tuned, "hysteresis": band})
        grid.append({"hysteresis": band, "violations": v["violations"], "runs": runs})
    best = min(grid, key=lambda r: (r["violations"], r["hysteresis"]))
    return {"gains": {**tuned, "hysteresis": best["hysteresis"]}, "grid": grid, "seed": seed,
            "rule": f"hysteresis in {list(HYSTERESIS_GRID)} N: fewest violations on a pre-run of {runs} samples "
                    f"(seed {seed}, not the certificate's), ties to the smaller band"}


def _compliant(bins: dict) -> dict:
    """Pool the compliant bins (the identified stiffness set; rigid contact lies outside it)."""
    from .certify import clopper_pearson

    runs = sum(v["runs"] for b, v in bins.items() if b != "rigid")
    bad = sum(v["violations"] for b, v in bins.items() if b != "rigid")
    return {"runs": runs, "violations": bad, "violation_rate": bad / runs if runs else None,
            "ci": clopper_pearson(bad, runs)}


#: How the certificate on the identified set draws the low-level wrench (for the JSON and report).
DISTURBANCE_NOTE = ("each run draws the identified wrench model afresh (seeded per run): the bias on every axis, "
                    "AR(1) noise on the axes correlated one controller period apart (f_x, f_y, f_z, tau_z); tau_x "
                    "and tau_y (phi < 0) are the FT sensor's noise in F_meas - F_est, not a wrench (a wrench the "
                    "rotors make passes through their lag); replayed_series applies the identified series as "
                    "recorded, as the paper's simulations do")


CERTIFICATE_KEYS = ("runs", "violations", "violation_rate", "ci", "per_cause", "per_stiffness_bin")


def _arms_json(cert: dict, arms: dict) -> dict:
    return {name: {**{k: a[k] for k in CERTIFICATE_KEYS}, "gains": dict(arms[name]),
                   "compliant": _compliant(a["per_stiffness_bin"])} for name, a in cert["arms"].items()}


def certificate(sets: UncertaintySets, scenario, arms: dict, runs: int, seed: int, work: Path,
                stress: UncertaintySets | None = None, **kw) -> dict:
    """Run the certificate per arm on fresh samples, in the JSON's shape (the earlier keys kept).

    On ``sets`` (the identified set) every arm, each run drawing the set's low-level wrench model
    afresh. Beside it, for the extended law and k_n = 0.5 on the same seed: the identified set
    with the identified series replayed instead (``replayed_series``: the paper's simulation
    practice, its white torque noise applied as a wrench) and, with ``stress``, the stress set
    with rigid contact (``stress``), each reported whatever it shows.
    """
    mc = MonteCarlo(sets, scenario, runs=runs, seed=1000 + seed, **kw)
    cert = mc.certify(arms, work)
    out_arms = _arms_json(cert, arms)
    pair = {k: arms[k] for k in ("extended_tuned", "paper_k_n_0.5")}
    beside = {"replayed_series": (sets, "replay")} | ({"stress": (stress, "model")} if stress is not None else {})
    extra = {}
    for name, (s, disturbance) in beside.items():
        side = MonteCarlo(s, scenario, runs=runs, seed=1000 + seed, disturbance=disturbance, **kw)
        run = side.certify(pair, work / name)
        extra[name] = {"sets": "stress" if s is stress else "identified", "disturbance": disturbance,
                       "seconds": run["seconds"], "arms": _arms_json(run, pair)}
    ext, base = cert["arms"]["extended_tuned"], cert["arms"]["paper_k_n_0.5"]
    # The must-show's comparison: bins where either arm has violations and the extended law is not below.
    not_below = [name for name, v in base["per_stiffness_bin"].items()
                 if (v["violations"] or ext["per_stiffness_bin"][name]["violations"])
                 and ext["per_stiffness_bin"][name]["violations"] >= v["violations"]]
    better = [name for name, v in base["per_stiffness_bin"].items()
              if v["violation_rate"] is not None and ext["per_stiffness_bin"][name]["violation_rate"] is not None
              and v["violation_rate"] < ext["per_stiffness_bin"][name]["violation_rate"]]
    return {"runs": cert["runs"], "violation_rate": ext["violation_rate"], "ci": ext["ci"],
            "baseline_k_n": BASELINE["k_n"], "baseline_violation_rate": base["violation_rate"],
            "baseline_ci": base["ci"], "seconds": cert["seconds"],
            "by_stiffness": {"tuned": ext["per_stiffness_bin"], "baseline": base["per_stiffness_bin"]},
            "baseline_better_in": better, "extended_not_below_baseline_in": not_below, "arms": out_arms,
            "tuned_counts": {k: ext[k] for k in ("tipovers", "unstable", "errors")},
            "baseline_counts": {k: base[k] for k in ("tipovers", "unstable", "errors")},
            "disturbance": DISTURBANCE_NOTE, **extra}


def tune(scenario="paper-3wheel", n_scenarios: int = 1000, mc_runs: int = 500, report_dir=None, quick: bool = False,
         workers=None, scheduler=None, progress: bool = True, seed: int = 0, filters=(0.0, 0.02),
         log=None) -> dict:
    """Worst-case tuning of k_n, tau_max and the pressure filter, with a Monte Carlo certificate.

    What ``symslide tune`` runs: the uncertainty sets identified from ``log``
    (:func:`identified_sets`), the worst case over ``n_scenarios`` sampled models of them (the
    sampled closed loop linearized per contact mode; casadi/ipopt epigraph) for the extended law
    (couple feedforward, mu_hat = the identified friction) and for the paper's law, the same for
    the ``stress`` set (DESIGN.md's assumed ranges), then a certificate in the compiled closed
    loop per arm (paper law at k_n = 0.5, paper law tuned, extended law tuned), the python-control
    loop analysis and, optionally, the HTML report.

    Parameters
    ----------
    scenario : str, path-like or Scenario
        The scenario giving the loop's structure (a preset name or a TOML file).
    n_scenarios : int
        Sampled models of the uncertainty sets (>= 10).
    mc_runs : int
        Certificate runs per arm; 0: no certificate.
    report_dir : str or path-like, optional
        Write ``index.html`` and its figures here; the certificate's runs go to
        ``report_dir/monte-carlo`` (default ``.symslide-tune/monte-carlo``).
    quick : bool
        Two sequential passes instead of four, a lighter report and pre-run.
    workers : int, optional
        Local pool size for the certificate.
    scheduler : str, optional
        Dask scheduler address for the certificate.
    progress : bool
        Progress output.
    seed : int
        Seed of the sampled models and the certificate.
    filters : sequence of float
        Pressure-filter time constants (s) tried.
    log : Log, optional
        The log the sets are identified from (default: the embedded virtual experiment).

    Returns
    -------
    dict
        The JSON of ``symslide tune --json``: ``k_n``, ``tau_max``, ``pressure_filter``,
        ``worst_case_margin`` (N), ``stability_margin``, ``scenarios``, ``models_holding``, ``law``,
        ``sets``, ``budget``, ``discarded``, ``laws`` (every set and law), ``static_requirement``,
        ``synthesis``, ``uncertainty_sets``, ``loop_analysis``, ``seconds`` and, with
        ``mc_runs > 0``, ``monte_carlo`` (per arm, cause and stiffness bin, Clopper-Pearson).

    Examples
    --------
    >>> import symslide as ss
    >>> out = ss.tune("paper-3wheel", n_scenarios=10, mc_runs=0, quick=True, progress=False)
    >>> out["scenarios"], bool(0 < out["k_n"] < 1), "monte_carlo" in out, out["law"]["name"]
    (10, True, False, 'extended')
    """
    t0 = time.perf_counter()
    ident = identified_sets(log)
    mu_hat = float(ident.ranges["mu"].estimate)
    sets = uncertainty_sets(ident, "identified")
    stress = uncertainty_sets(ident, "stress")
    common = dict(scenario=scenario, n_scenarios=n_scenarios, seed=seed, progress=progress)
    rate = choose_rate_gain(sets, mu_hat, scenario, max(10, n_scenarios // 10), 30000 + seed, progress)
    law = {"k_rate": rate["k_rate"]}
    # The comparisons, beside the main synthesis: no pressure filter (the paper's law has none), one
    # pass (optimized on the loop linearized at k_n = 0.02, its margins linearized at its answer).
    side = dict(filters=(0.0,), sequential_passes=1, **{**common, "progress": False})
    tuner, synth, (paper_synth, stress_synth) = _fit_beside(
        sets, mu_hat, dict(law=law, filters=filters, sequential_passes=2 if quick else 4, **common),
        [(sets, 0.0, side), (stress, mu_hat, {**side, "law": law})])
    paper = RobustTuner(sets=sets, mu_hat=0.0, scenario=scenario)  # the paper law's loop, for its analysis
    out = {k: synth[k] for k in ("k_n", "tau_max", "worst_case_margin", "stability_margin", "scenarios", "epsilon",
                                 "beta", "models_holding", "models_holding_count", "law", "discarded")}
    out["pressure_filter"] = synth["pressure_filter"]
    out["rate_gain_choice"] = rate
    out["budget"] = budget_terms(synth)
    out["sets"] = {**ident.sets()["identified"]}
    out["stress_sets"] = ident.sets()["stress"]
    out["laws"] = {"identified/extended": _summary(synth), "identified/paper": _summary(paper_synth),
                   "stress/extended": _summary(stress_synth)}
    out["static_requirement"] = {"identified": static_requirement(tuner.base(), sets),
                                 "stress": static_requirement(tuner.base(), stress)}
    out["friction_mapping"] = ("measured effective sliding friction mu -> isotropic mu_roll = mu_lateral = mu "
                               "(the 120 deg layout slides on (mu_roll + mu_lateral) / 2)")
    out["synthesis"] = synth
    out["uncertainty_sets"] = sets.to_dict()
    out["log"] = ident.log
    out["loop_analysis"] = {"tuned": loop_analysis(tuner, tuner.k_n_, tuner.pressure_filter_),
                            "paper": loop_analysis(paper, BASELINE["k_n"], 0.0)}
    out["seconds"] = time.perf_counter() - t0  # everything but the certificate
    if mc_runs > 0:
        t1 = time.perf_counter()
        tuned = {"k_n": tuner.k_n_, "tau_max": tuner.tau_max_, "pressure_filter": tuner.pressure_filter_,
                 "mu_hat": mu_hat, **law}
        ext = extended_gains(sets, scenario, tuned, 10 if quick else 100, 50000 + seed, progress)
        arms = {"paper_k_n_0.5": dict(BASELINE),
                "paper_tuned": {k: paper_synth[k] for k in ("k_n", "tau_max", "pressure_filter")},
                "extended_tuned": ext["gains"]}
        work = Path(report_dir or ".symslide-tune") / "monte-carlo"
        out["monte_carlo"] = certificate(sets, scenario, arms, mc_runs, seed, work, stress=stress, workers=workers,
                                         scheduler=scheduler, progress=progress,
                                         backend="campaign" if scheduler is not None else "compiled")
        out["monte_carlo"]["extended_choice"] = ext
        out["monte_carlo"]["total_seconds"] = time.perf_counter() - t1
    out["total_seconds"] = time.perf_counter() - t0
    if report_dir is not None:
        write_report(Path(report_dir), out, tuner, quick=quick)
    return out


# --- the report --------------------------------------------------------------------------------
def _fig_stability(path: Path, smap: dict, k_tuned: float, rigid_bound: float, paper_point=None,
                   identified=(None, None)) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    zetas = list(smap["rho"])
    fig, axes = plt.subplots(1, len(zetas), figsize=(4.2 * len(zetas), 3.4), sharey=True)
    k = np.asarray(smap["stiffness"])
    g = np.asarray(smap["k_n"])
    for ax, z in zip(np.atleast_1d(axes), zetas):
        rho = np.asarray(smap["rho"][z]).T
        im = ax.pcolormesh(k, g, np.minimum(rho, 1.5), shading="auto", cmap="viridis", vmin=0.9, vmax=1.5)
        ax.contour(k, g, rho, levels=[1.0], colors="w", linewidths=1.5)
        ax.axhline(0.5, color="tab:red", ls="--", lw=1.2, label="paper k_n = 0.5")
        ax.axhline(k_tuned, color="tab:orange", lw=1.5, label=f"tuned k_n = {k_tuned:.3f}")
        ax.axhline(rigid_bound, color="w", ls=":", lw=1.0, label="rigid limit r_d/sqrt(3)")
        if paper_point is not None:
            ax.plot(*paper_point, marker="*", ms=12, color="tab:red", mec="w", ls="none",
                    label="paper's point (scenario stiffness, k_n = 0.5)")
        if identified[0] is not None:
            ax.axvspan(identified[0], identified[1], color="w", alpha=0.15, label="identified stiffness set")
        ax.set_xscale("log")
        ax.set_xlabel("contact stiffness per wheel (N/m)")
        ax.set_title(f"damping ratio {z}", fontsize=9)
    np.atleast_1d(axes)[0].set_ylabel("k_n")
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="upper center", ncol=3, bbox_to_anchor=(0.45, -0.04))
    fig.colorbar(im, ax=axes, label="spectral radius (white: 1)")
    save_figure(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _fig_worst(path: Path, trace: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 4), sharex=True)
    for j in range(trace["e_n"].shape[1]):
        a1.plot(trace["t"], trace["e_n"][:, j], lw=0.8, label=f"edge {j + 1}-{(j + 1) % trace['e_n'].shape[1] + 1}")
    a1.set_ylabel("e_n (N)")
    a1.legend(fontsize=7, ncol=3)
    a2.plot(trace["t"], trace["tilt_deg"], color="k", lw=0.8)
    a2.set_ylabel("beta (deg)")
    a2.set_xlabel("t (s)")
    save_figure(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _fig_margins(path: Path, tuner: RobustTuner) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    best = tuner.best_
    margin = best["final"]["margin"]
    L = best["linear_models"]
    stiffness = tuner.samples_.theta[L.index, THETA.index("stiffness")]
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.scatter(stiffness, margin, s=6, c=tuner.samples_.theta[L.index, THETA.index("mu_lateral")], cmap="plasma")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("contact stiffness per wheel (N/m)")
    ax.set_ylabel("worst-case margin (N)")
    ax.set_title("per sampled model at the tuned gains (colour: friction)", fontsize=9)
    save_figure(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _table(rows, header) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(v):
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def _law_sections(payload: dict) -> list[str]:
    """Render the margin two ways for every set and law, the worst model's budget, the static requirement."""
    rows = []
    for name, v in payload.get("laws", {}).items():
        d, b = v["discarded"], v["budget"]
        rows.append((name, _fmt(v["k_n"]), _fmt(v["tau_max"]), _fmt(v["worst_case_margin"]),
                     f"{v['models_holding_count']} / {d['N']}", f"k = {d['k']}: eps {d['epsilon']:.4f}",
                     _fmt(b["equilibrium"]), _fmt(b["reversal"]), _fmt(b["noise_3sigma"]), _fmt(b["delta_F"]),
                     _fmt(b["margin"])))
    parts = ["<h2>The margin two ways, per set and law</h2>",
             "<p>Worst case over the sampled models (lowest wheel-force bound minus delta_F), and the "
             "scenario statement with the k models that do not hold discarded (Campi &amp; Garatti 2011, "
             "sampling and discarding, beta = C(k+d-1, k) sum_{i&lt;k+d} C(N, i) eps^i (1-eps)^(N-i), "
             f"d = 3, beta = {payload['discarded']['beta']:g}: with confidence 1 - beta a fresh model violates "
             "with probability at most eps; indicative, the program is not convex in k_n). The worst model's "
             "budget term by term, in N. The extended law's reversal is what the feedforward h mu_hat f_d leaves of "
             "the couple (amplitude h |mu (f_d - shortfall) - mu_hat f_d|); the sampled loop linearizes the "
             "feedforward about v = 0 and the rate gain; the hysteresis (mode flips) and the integral on e_n "
             "are not in the linearization.</p>",
             _table(rows, ["set / law", "k_n", "tau_max", "worst-case margin (N)", "models holding",
                           "discarded: eps", "equilibrium", "reversal", "noise 3 sigma", "delta_F", "margin"])]
    rate = payload.get("rate_gain_choice")
    if rate:
        parts.append(f"<p>Rate gain: {html.escape(rate['rule'])}; chosen k_rate = {_fmt(rate['k_rate'])}.</p>")
        parts.append(_table([(_fmt(g["k_rate"]), _fmt(g["k_n"]), _fmt(g["worst_case_margin"]),
                              _fmt(g["median_margin"])) for g in rate["grid"]],
                            ["k_rate", "k_n", "worst-case margin (N)", "median model's margin (N)"]))
    srows = [(name, _fmt(r["true_push"]), _fmt(r["mu_set_max"]), _fmt(r["mu_allowed"]), _fmt(r["r_d_over_h"]),
              _fmt(r["r_d_over_h_needed"]), _fmt(r["true_push_needed"]), "yes" if r["feasible"] else "no")
             for name, r in payload.get("static_requirement", {}).items()]
    parts += ["<h3>Static requirement of the paper's law</h3><p>mu &lt; 0.5 (r_d / h) (1 - 3 delta_F / F) on "
              "the true push F = f_d - shortfall (the set's smallest), and what would make the set's largest mu "
              "feasible.</p>",
              _table(srows, ["set", "true push F (N)", "set's mu max", "mu allowed", "r_d / h", "r_d / h needed",
                             "true push needed (N)", "feasible"])]
    return parts


def _set_sections(payload: dict) -> list[str]:
    """Render the identified ranges (estimate, interval, set, source, checks) and the stress ranges."""
    rows = [(name, _fmt(r.get("estimate")), _fmt(r.get("ci")), f"[{_fmt(r['lo'])}, {_fmt(r['hi'])}]",
             r["source"] + "".join(f" CHECK: {c}" for c in r.get("checks", [])))
            for name, r in payload.get("sets", {}).items()]
    stress = [(name, f"[{_fmt(r['lo'])}, {_fmt(r['hi'])}]", r["source"])
              for name, r in payload.get("stress_sets", {}).items()]
    return [f"<h3>Identified from {html.escape(str(payload.get('log', '')))}</h3>",
            _table(rows, ["range", "estimate", "95 % interval", "set", "source"]),
            f"<p>{html.escape(payload.get('friction_mapping', ''))}.</p>",
            "<h3>Stress set (assumed ranges, run beside)</h3>", _table(stress, ["range", "set", "source"])]


def _certificate_sections(m: dict | None) -> list[str]:
    """Render the certificate per arm, per cause and per contact-stiffness bin, with Clopper-Pearson intervals."""
    if not m:
        return []
    arms = m["arms"]
    cell = _cell

    causes = list(next(iter(arms.values()))["per_cause"])
    bins = list(next(iter(arms.values()))["per_stiffness_bin"])
    parts = ["<h2>Monte Carlo certificate (compiled closed loop)</h2>",
             f"<p>{m['runs']} fresh samples per arm (the same samples in every arm), {m['seconds']:.0f} s; the "
             f"extended arm's choice: {html.escape(m.get('extended_choice', {}).get('rule', ''))}. Each cell: "
             "violations / runs [95 % Clopper-Pearson interval].</p>",
             _table([(name, ", ".join(f"{k} {_fmt(v)}" for k, v in a["gains"].items()), cell(a), cell(a["compliant"]),
                      *(cell(a["per_cause"][c]) for c in causes))
                     for name, a in arms.items()], ["arm", "gains", "all", "compliant only", *causes]),
             _table([(b, *(cell(a["per_stiffness_bin"][b]) for a in arms.values())) for b in bins],
                    ["contact", *arms])]
    grid = m.get("extended_choice", {}).get("grid", [])
    if grid:
        parts.append(_table([(g["hysteresis"], f"{g['violations']}/{g['runs']}") for g in grid],
                            ["hysteresis (N)", "pre-run violations"]))
    if m["baseline_better_in"]:
        parts.append(f"<p class='failed'>k_n = 0.5 has the lower violation rate than the extended law in: "
                     f"{', '.join(m['baseline_better_in'])}.</p>")
    if m.get("extended_not_below_baseline_in"):
        parts.append(f"<p class='failed'>The extended law is not below k_n = 0.5 in: "
                     f"{', '.join(m['extended_not_below_baseline_in'])}.</p>")
    upper = arms["extended_tuned"]["ci"][1]
    parts.append(f"<p class='{'meta' if upper <= 0.05 else 'failed'}'>Extended law on the identified set: upper "
                 f"95 % bound {upper:.3f} (target 0.05). The low-level wrench: {html.escape(m['disturbance'])}.</p>")
    return parts + _beside_sections(m, causes)


def _beside_sections(m: dict, causes: list) -> list[str]:
    """Render the runs beside the certificate: the replayed identified series, the stress set with rigid contact."""
    titles = {"replayed_series": "Identified set, the identified series replayed as recorded",
              "stress": f"Stress set (DESIGN.md's assumed ranges, rigid contact in {STRESS_RIGID_FRACTION:.0%})"}
    parts = []
    for key, title in titles.items():
        side = m.get(key)
        if not side:
            continue
        arms = side["arms"]
        bins = list(next(iter(arms.values()))["per_stiffness_bin"])
        parts += [f"<h3>Beside the certificate: {html.escape(title)}</h3>",
                  f"<p>The same seed, {m['runs']} runs per arm, {side['seconds']:.0f} s; reported whatever it "
                  "shows.</p>",
                  _table([(name, _cell(a), *(_cell(a["per_cause"][c]) for c in causes)) for name, a in arms.items()],
                         ["arm", "all", *causes]),
                  _table([(b, *(_cell(a["per_stiffness_bin"][b]) for a in arms.values())) for b in bins],
                         ["contact", *arms])]
    return parts


def _cell(t: dict) -> str:
    return f"{t['violations']}/{t['runs']} [{_fmt(t['ci'][0])}, {_fmt(t['ci'][1])}]"


def write_report(out: Path, payload: dict, tuner: RobustTuner, quick: bool = False) -> Path:
    """DIR/index.html with the sets, gains, margins, stability region, worst case, Monte Carlo, loop analysis."""
    from ..report.html import CSS

    out.mkdir(parents=True, exist_ok=True)
    smap = stability_map(tuner, tuner.pressure_filter_, stiffness=np.geomspace(1e3, 1e5, 9 if quick else 21),
                         gains=np.linspace(0, 0.6, 31 if quick else 61))
    pts = tuner.base().geometry.contact_points
    rigid = float(np.linalg.norm(pts[0, :2]) / np.sqrt(3))
    stiff = payload.get("sets", {}).get("stiffness", {})
    _fig_stability(out / "stability-region.png", smap, tuner.k_n_, rigid,
                   paper_point=(float(tuner.base().theta()[THETA.index("stiffness")]), BASELINE["k_n"]),
                   identified=(stiff.get("lo"), stiff.get("hi")))
    _fig_margins(out / "margins.png", tuner)
    ext = payload.get("monte_carlo", {}).get("extended_choice", {}).get("gains", {})
    law = {k: ext[k] for k in ("mu_hat", "k_rate", "hysteresis") if k in ext} or {"mu_hat": tuner.mu_hat,
                                                                                    **tuner.law}
    trace = _worst_trace(tuner, tuner.k_n_, tuner.tau_max_, tuner.pressure_filter_, duration=9.0, law=law)
    _fig_worst(out / "worst-case.png", trace)
    payload["worst_case_run"] = {"sample": trace["sample"], "summary": trace["summary"], "error": trace["error"],
                                 "theta": trace["theta"]}
    write_json(out / "stability-map.json", smap, indent=None)
    sets = payload["uncertainty_sets"]
    rows_sets = [(k, _fmt(v["value"]), v["source"]) for k, v in sets.items() if k not in ("wrench_ar_cov",)]
    s = payload["synthesis"]
    cand = [(f"{float(tf):g} s", _fmt(c["k_n"]), _fmt(c["tau_max"]), _fmt(c["worst_case_margin"]),
             _fmt(c.get("median_margin")), _fmt(c["stable_gain"]), c.get("models_without_full_contact", 0),
             f"{c.get('passes', 1)} (at k_n = {_fmt(c.get('linearized_at'))})") for tf, c in s["candidates"].items()]
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>symslide gain synthesis</title>"
             f"<style>{CSS}</style></head><body>",
             "<h1>Gain synthesis: k_n, torque limit, pressure filter</h1>",
             f"<p class='meta'>{s['scenarios']} sampled models, synthesis {s['seconds']:.1f} s; "
             "regenerate with <code>symslide tune --report DIR --json OUT</code></p>",
             *_law_sections(payload),
             "<h2>Chosen gains and margins</h2>",
             _table([("k_n", _fmt(payload["k_n"]), "shared by the three planes"),
                     ("tau_max", _fmt(payload["tau_max"]), "N m; platform limit 5 N m"),
                     ("pressure filter", _fmt(payload["pressure_filter"]), "s (0: none)"),
                     ("worst-case margin", _fmt(payload["worst_case_margin"]),
                      "N: min over models of (lowest wheel-force bound - delta_F)"),
                     ("objective", payload["synthesis"].get("objective", "worst case"),
                      "what decided the gains"),
                     ("median model's margin", _fmt(payload["synthesis"].get("median_margin")),
                      "N: the median over models of their worst-case margin"),
                     ("stability margin", _fmt(payload["stability_margin"]),
                      "gain factor to the first sampled model's instability"),
                     ("scenario bound", f"epsilon {payload['epsilon']}, beta {payload['beta']:.3g}",
                      "Campi-Garatti, 3 decision variables (indicative: non-convex in k_n)")],
                    ["quantity", "value", "meaning"]),
             "<h3>Pressure-filter candidates</h3>",
             _table(cand, ["filter", "k_n", "tau_max", "worst-case margin (N)", "median model's margin (N)",
                           "stable up to k_n", "models without full contact", "passes (last linearization)"]),
             "<p>Every candidate gets one pass on the loop linearized at k_n = 0.02; only the best is "
             "re-linearized at its answer and refined, so a losing candidate's margins are first order in "
             "its gain's change.</p>"]
    if payload["worst_case_margin"] < 0:
        wc = s.get("worst_case_design") or {}
        parts.append("<p class='failed'>The worst-case margin is negative: no gain in the admissible range keeps "
                     "every sampled model's worst-case wheel force above delta_F. The figure below shows which "
                     "models decide it (stiff contact limits k_n; high friction makes the sliding couple large).</p>")
        if s.get("objective", "").startswith("median"):
            parts.append(f"<p>The worst-case optimum (k_n = {_fmt(wc.get('k_n'))}, worst-case margin "
                         f"{_fmt(wc.get('t'))} N) is decided by models no admissible gain holds; the gains above "
                         f"maximize the median model's worst-case margin instead ({_fmt(s.get('median_margin'))} N), "
                         "the worst case at them is reported as it is.</p>")
    b = s.get("margin_budget")
    if b:
        cols = ("f_star", "slide_reversal", "noise", "noise_pressure", "box", "delta_F", "margin")
        parts.append(f"<h3>Where the margin goes</h3><p>The lowest wheel's worst-case force of the worst sampled "
                     f"model (model {b['model']}), in N: its equilibrium force under the static bias, minus the "
                     "friction reversal (the couple h F_fric flipping sign when the slide reverses; lateral loads "
                     "tip the vehicle only through friction, so it is bounded by mu F h), minus 3 sigma of the "
                     "noise (pressure readings and the identified wrench noise together; pressure alone in its own "
                     "column), minus the worst-case box, minus delta_F; at the chosen gain and at the two ends "
                     "of the admissible range, which bounds what any gain could change. "
                     f"{100 * b['models_holding']:.1f} % of the sampled models hold their worst case at the "
                     "chosen gain.</p>")
        parts.append(_table([(name, _fmt(b[name]["k_n"]), b[name]["wheel"], *(_fmt(b[name][c]) for c in cols))
                             for name in ("at_k_n", "k_low", "k_high")],
                            ["gain", "k_n", "wheel", "equilibrium", "friction reversal", "noise (3 sigma)",
                             "of it pressure", "box", "delta_F", "margin"]))
    parts += ["<figure><img src='margins.png'><figcaption>Worst-case margin of each sampled model at the "
              "tuned gains.</figcaption></figure>",
              "<h2>Stability region</h2><figure><img src='stability-region.png'><figcaption>Spectral radius "
              "of the nominal sampled loop (100 Hz, delays and lag of the scenario) over contact stiffness and "
              "k_n; the white contour is the stability boundary.</figcaption></figure>"]
    parts.append("<h2>Worst case found</h2>")
    parts.append(_table([(k, _fmt(v)) for k, v in trace["theta"].items()], ["parameter", "value"]))
    summ = trace["summary"]
    parts.append(f"<p>Simulated with the tuned gains (complementarity-contact plant): tip-over "
                 f"{summ.get('tipover')}, unstable {summ.get('unstable')}, "
                 f"max |e_n| {_fmt(summ.get('max_abs_en'))} N.</p>")
    parts.append("<figure><img src='worst-case.png'><figcaption>e_n and beta of the worst sampled model."
                 "</figcaption></figure>")
    parts += _certificate_sections(payload.get("monte_carlo"))
    la = payload["loop_analysis"]
    parts.append("<h2>Linearized loop (python-control)</h2>")
    parts.append(_table([(name, _fmt(v["poles_abs_max"]), _fmt(v["least_damped"]["zeta"]),
                          _fmt(v["least_damped"]["wn_rad_s"]), _fmt(v["gain_margin"])) for name, v in la.items()],
                        ["gains", "max |pole|", "least damping ratio", "its frequency (rad/s)",
                         "gain margin (factor on k_n)"]))
    parts.append("<h2>Uncertainty sets</h2>")
    parts += _set_sections(payload)
    parts.append("<h3>Every range the sampled models use</h3>")
    parts.append(_table(rows_sets, ["set", "value", "source"]))
    parts.append("</body></html>")
    path = out / "index.html"
    atomic_write_text(path, "\n".join(parts))
    return path
