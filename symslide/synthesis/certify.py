"""Monte Carlo certificate of tuned gains in the complementarity-contact simulator, against a baseline.

Fresh samples of the uncertainty sets (a seed the synthesis did not use), each a full closed-loop
run of the nonlinear plant with mode switching (compliant contact, or rigid in the share the set
gives it; a fresh draw of the set's low-level wrench model, or the identified series replayed as
the paper's simulations do; 10 % pressure noise; an initial contact angle to recover from, then
push and slide), once per arm (tuned gains, baselines) on the same sample.
A violation is any tip-over after full contact was first reached, an unstable run, or a run that
never reached full contact. With ``backend="compiled"`` (the default) every run of an arm is an
instance of one batch of the compiled closed loop (:func:`symslide.loop.simulate_batch`: no
compiler call per sample); ``backend="campaign"`` sends them through ``symslide.campaign``
(resumable, local pool or Dask).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..campaign import CampaignRun, run_campaign
from ..sim.scenario import Scenario, load_scenario
from .closed_loop import THETA, LoopParameters
from .sets import UncertaintySets

__all__ = ["MonteCarlo", "clopper_pearson", "violated", "cause", "CAUSES", "DISTURBANCES", "sample_scenario",
           "tally"]

#: Why a run violates, in the order a run is assigned to one (the first that applies).
CAUSES = ("error", "no_full_contact", "unstable", "tipover_sliding")
#: The gains an arm sets besides k_n, tau_max and the pressure filter (the extended law's).
LAW_KEYS = ("k_n_recovery", "k_rate", "k_In", "mu_hat", "slide_speed_eps", "hysteresis")


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> list[float]:
    """Exact binomial confidence interval of a rate k / n."""
    from scipy.stats import beta

    if n == 0:
        return [0.0, 1.0]
    a = (1 - confidence) / 2
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a, k + 1, n - k))
    return [lo, hi]


def violated(row: dict) -> bool:
    """Tip-over after full contact, instability, no full contact, or a run that ended in error."""
    if row.get("status") != "ok":
        return True
    return bool(row.get("tipover") or row.get("unstable") or not row.get("full_contact_reached"))


def cause(row: dict) -> str | None:
    """Return the cause of a violation (one of :data:`CAUSES`), or None for a run that holds.

    error: the run ended in an error; no_full_contact: full contact was never reached (recovery
    failed; the simulator's summary also flags such a run unstable); unstable: it diverged after
    full contact; tipover_sliding: a tip-over after full contact was first reached (while pushing
    and sliding).
    """
    if row.get("status") != "ok":
        return "error"
    if not row.get("full_contact_reached"):
        return "no_full_contact"
    if row.get("unstable"):
        return "unstable"
    if row.get("tipover"):
        return "tipover_sliding"
    return None


def tally(bad: np.ndarray, confidence: float = 0.95) -> dict:
    """Count runs, violations, rate and the Clopper-Pearson interval of a boolean array of violations."""
    n, k = int(bad.size), int(np.sum(bad))
    return {"runs": n, "violations": k, "violation_rate": k / n if n else None,
            "ci": clopper_pearson(k, n, confidence)}


def sample_scenario(sc: Scenario, samples, i: int, k_n: float, tau_max: float, pressure_filter: float,
                    pressure_noise: float = 0.10, seed: int = 0, duration: float | None = None,
                    law: dict | None = None, uncertainty: dict | None = None) -> Scenario:
    """Return the simulator scenario of sampled model i with the given gains.

    ``law``: further ``[controller]`` entries (the extended law's gains, :data:`LAW_KEYS`);
    ``uncertainty``: ``[uncertainty]`` entries (default: the scenario's own).
    """
    col = {k: j for j, k in enumerate(THETA)}
    th = samples.theta[i]
    J = np.diag([th[col["J_xx"]], th[col["J_yy"]], th[col["J_zz"]]]).tolist()
    return sc.replace(
        scenario={"seed": int(seed), "duration": float(duration or sc.duration)},
        contact={"mode": "rigid" if samples.rigid[i] else "compliant", "stiffness": float(th[col["stiffness"]]),
                 "damping": float(th[col["damping"]]), "mu_roll": float(th[col["mu_roll"]]),
                 "mu_lateral": float(th[col["mu_lateral"]])},
        vehicle={"mass": float(th[col["mass"]]), "inertia": J,
                 "com_offset": [float(th[col[k]]) for k in ("com_x", "com_y", "com_z")]},
        actuator={"time_constant": float(th[col["actuator_lag"]])},
        sensors={"pressure_delay_steps": int(samples.pressure_delay_steps[i]),
                 "pressure_gain": float(th[col["pressure_gain"]]), "pressure_bias": float(th[col["pressure_bias"]]),
                 "pressure_time_constant": float(pressure_filter), "pressure_noise": float(pressure_noise)},
        reference={"push_force": float(th[col["push_force"]]), "a_max": float(samples.a_max[i]),
                   "attitude_error_deg": [float(a) for a in samples.contact_angle_deg[i]]},
        controller={"k_n": float(k_n), "tau_max": float(tau_max), **(law or {})}, uncertainty=uncertainty or {})


#: Where a certificate's low-level wrench comes from (:attr:`MonteCarlo.disturbance`).
DISTURBANCES = ("model", "replay")


@dataclass
class MonteCarlo:
    """Certificate runs: ``runs`` fresh samples, tuned gains and baseline side by side.

    ``disturbance``: ``"model"`` draws the set's low-level wrench model afresh in every run
    (:meth:`~symslide.synthesis.sets.UncertaintySets.scenario_uncertainty`: what the synthesis
    ranges over); ``"replay"`` keeps the scenario's own, for the paper's presets the identified
    series replayed from the push start, the same in every run (its white torque noise included).
    """

    sets: UncertaintySets
    scenario: str | Scenario = "paper-3wheel"
    runs: int = 60
    seed: int = 1000  # the synthesis samples with its own seed; these are fresh
    duration: float = 9.0
    plant: str = "compiled"
    workers: int | None = None
    scheduler: object = None
    progress: bool = True
    backend: str = "compiled"
    disturbance: str = "model"

    def __post_init__(self):
        if self.disturbance not in DISTURBANCES:
            raise ValueError(f"MonteCarlo.disturbance: one of {list(DISTURBANCES)}, got {self.disturbance!r}")

    def base(self) -> Scenario:
        """Return the scenario the samples vary: the given one with one reference cycle."""
        sc = load_scenario(self.scenario) if isinstance(self.scenario, str) else self.scenario
        return sc.replace(reference={"cycles": 1})

    def scenarios(self, k_n: float, tau_max: float, pressure_filter: float, runs: int | None = None,
                  law: dict | None = None) -> list[Scenario]:
        """Return the simulator scenarios of ``runs`` (default ``self.runs``) sampled models with these gains."""
        runs = self.runs if runs is None else int(runs)
        sc = self.base()
        samples = self.sets.sample(runs, LoopParameters.from_scenario(sc), seed=self.seed)
        self.samples_ = samples
        unc = self.sets.scenario_uncertainty() if self.disturbance == "model" else None
        return [sample_scenario(sc, samples, i, k_n, tau_max, pressure_filter, self.sets.pressure_noise,
                                seed=self.seed + i, duration=self.duration, law=law, uncertainty=unc)
                for i in range(runs)]

    def verdicts(self, gains: dict, runs: int | None = None) -> dict:
        """Run one arm on the compiled closed loop: sample, simulate as one batch, judge.

        ``runs`` (default ``self.runs``) fresh samples with ``gains`` (k_n, tau_max,
        pressure_filter).

        Returns the rows (as :func:`symslide.campaign.run_one` makes them), the violation
        count and rate and the seconds from sampling to verdicts.
        """
        from ..campaign import result_row
        from ..loop import simulate_batch

        t0 = time.perf_counter()
        law = {k: gains[k] for k in LAW_KEYS if k in gains}
        scenarios = self.scenarios(gains["k_n"], gains["tau_max"], gains.get("pressure_filter", 0.0), runs, law)
        results = simulate_batch(scenarios, duration=self.duration, progress=self.progress)
        rows = [result_row(CampaignRun.from_scenario(sc, params={"sample": i}, plant="compiled", index=i), sc, res)
                for i, (sc, res) in enumerate(zip(scenarios, results))]
        bad = [violated(r) for r in rows]
        return {"rows": rows, "violations": int(sum(bad)), "violation_rate": float(np.mean(bad)),
                "seconds": time.perf_counter() - t0}

    def certify(self, arms: dict[str, dict], out_dir=None) -> dict:
        """Run every arm on the same fresh samples and judge each: rate, cause, stiffness bin.

        ``arms``: name -> gains (k_n, tau_max, pressure_filter and any of :data:`LAW_KEYS`).
        Each arm's violations with their Clopper-Pearson intervals, split by cause
        (:data:`CAUSES`) and by contact-stiffness bin (three log-spaced compliant bins, rigid).
        """
        t0 = time.perf_counter()
        rows: list[dict[str, Any]] = []
        labels: list[str] = []
        if self.backend == "compiled":
            for name, g in arms.items():
                for r in self.verdicts(g)["rows"]:
                    r["params"]["arm"] = name
                    r["index"] = len(rows)
                    rows.append(r)
                    labels.append(name)
        else:
            runs = []
            for name, g in arms.items():
                law = {k: g[k] for k in LAW_KEYS if k in g}
                for i, sc in enumerate(self.scenarios(g["k_n"], g["tau_max"], g.get("pressure_filter", 0.0),
                                                      law=law)):
                    runs.append(CampaignRun.from_scenario(sc, params={"arm": name, "sample": i}, plant=self.plant))
                    labels.append(name)
            result = run_campaign(runs, out_dir, scheduler=self.scheduler, workers=self.workers,
                                  progress=self.progress, name="monte-carlo")
            rows = sorted(result.rows, key=lambda r: r["index"])
        report: dict[str, Any] = {"runs": self.runs, "seconds": time.perf_counter() - t0, "arms": {}}
        for name in arms:
            mine = [r for r, lab in zip(rows, labels) if lab == name]
            report["arms"][name] = {**arms[name], **self.judge(mine)}
        report["rows"] = rows
        return report

    def judge(self, rows: list[dict]) -> dict:
        """Violations of one arm's rows (in sample order): overall, per cause, per stiffness bin."""
        stiffness = self.samples_.theta[:, THETA.index("stiffness")]
        rigid = self.samples_.rigid
        causes = np.array([cause(r) or "" for r in rows])
        bad = causes != ""
        bins = {}
        edges = np.geomspace(self.sets.stiffness[0], self.sets.stiffness[1], 4)
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (stiffness >= lo) & (stiffness <= hi) & ~rigid
            bins[f"{lo:.0f}-{hi:.0f} N/m"] = tally(bad[sel])
        bins["rigid"] = tally(bad[rigid])
        per_cause = {c: tally(causes == c) for c in CAUSES}
        return {**tally(bad), "per_cause": per_cause, "per_stiffness_bin": bins,
                "by_stiffness": bins,  # the earlier name, kept for the JSON's shape
                "tipovers": int(sum(bool(r.get("tipover")) for r in rows)),
                "unstable": int(sum(bool(r.get("unstable")) for r in rows)),
                "errors": int(sum(r.get("status") != "ok" for r in rows)),
                "min_fn_margin": [r.get("min_fn_margin") for r in rows]}
