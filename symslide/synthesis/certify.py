"""Monte Carlo certificate of tuned gains in the complementarity-contact simulator, against a baseline.

Fresh samples of the uncertainty sets (a seed the synthesis did not use), each a full closed-loop
run of the nonlinear plant with mode switching (rigid or compliant contact, the identified
low-level uncertainty replayed, 10 % pressure noise, an initial contact angle to recover from,
then push and slide), once with the tuned gains and once with the baseline on the same sample.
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

__all__ = ["MonteCarlo", "clopper_pearson", "violated", "sample_scenario"]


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


def sample_scenario(sc: Scenario, samples, i: int, k_n: float, tau_max: float, pressure_filter: float,
                    pressure_noise: float = 0.10, seed: int = 0, duration: float | None = None) -> Scenario:
    """Return the simulator scenario of sampled model i with the given gains."""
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
        controller={"k_n": float(k_n), "tau_max": float(tau_max)})


@dataclass
class MonteCarlo:
    """Certificate runs: ``runs`` fresh samples, tuned gains and baseline side by side."""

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

    def base(self) -> Scenario:
        """Return the scenario the samples vary: the given one with one reference cycle."""
        sc = load_scenario(self.scenario) if isinstance(self.scenario, str) else self.scenario
        return sc.replace(reference={"cycles": 1})

    def scenarios(self, k_n: float, tau_max: float, pressure_filter: float, runs: int | None = None) -> list[Scenario]:
        """Return the simulator scenarios of ``runs`` (default ``self.runs``) sampled models with these gains."""
        runs = self.runs if runs is None else int(runs)
        sc = self.base()
        samples = self.sets.sample(runs, LoopParameters.from_scenario(sc), seed=self.seed)
        self.samples_ = samples
        return [sample_scenario(sc, samples, i, k_n, tau_max, pressure_filter, self.sets.pressure_noise,
                                seed=self.seed + i, duration=self.duration) for i in range(runs)]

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
        scenarios = self.scenarios(gains["k_n"], gains["tau_max"], gains.get("pressure_filter", 0.0), runs)
        results = simulate_batch(scenarios, duration=self.duration, progress=self.progress)
        rows = [result_row(CampaignRun.from_scenario(sc, params={"sample": i}, plant="compiled", index=i), sc, res)
                for i, (sc, res) in enumerate(zip(scenarios, results))]
        bad = [violated(r) for r in rows]
        return {"rows": rows, "violations": int(sum(bad)), "violation_rate": float(np.mean(bad)),
                "seconds": time.perf_counter() - t0}

    def certify(self, tuned: dict, baseline: dict, out_dir) -> dict:
        """Run both arms; ``tuned``/``baseline``: dicts with k_n, tau_max, pressure_filter."""
        t0 = time.perf_counter()
        arms = {"tuned": tuned, "baseline": baseline}
        if self.backend == "compiled":
            rows: list[dict[str, Any]] = []
            labels: list[str] = []
            for name, g in arms.items():
                arm = self.verdicts(g)["rows"]
                for r in arm:
                    r["params"]["arm"] = name
                    r["index"] = len(rows)
                    rows.append(r)
                    labels.append(name)
        else:
            runs, labels = [], []
            for name, g in arms.items():
                for i, sc in enumerate(self.scenarios(g["k_n"], g["tau_max"], g.get("pressure_filter", 0.0))):
                    runs.append(CampaignRun.from_scenario(sc, params={"arm": name, "sample": i}, plant=self.plant))
                    labels.append(name)
            result = run_campaign(runs, out_dir, scheduler=self.scheduler, workers=self.workers,
                                  progress=self.progress, name="monte-carlo")
            rows = sorted(result.rows, key=lambda r: r["index"])
        stiffness = self.samples_.theta[:, THETA.index("stiffness")]
        rigid = self.samples_.rigid
        report: dict[str, Any] = {"runs": self.runs, "seconds": time.perf_counter() - t0, "arms": {}}
        for name in arms:
            mine = [r for r, lab in zip(rows, labels) if lab == name]
            bad = np.array([violated(r) for r in mine])
            bins = {}
            edges = np.geomspace(self.sets.stiffness[0], self.sets.stiffness[1], 4)
            for lo, hi in zip(edges[:-1], edges[1:]):
                sel = (stiffness >= lo) & (stiffness <= hi) & ~rigid
                bins[f"{lo:.0f}-{hi:.0f} N/m"] = {
                    "runs": int(sel.sum()), "violation_rate": float(bad[sel].mean()) if sel.any() else None,
                    "ci": clopper_pearson(int(bad[sel].sum()), int(sel.sum()))}
            bins["rigid"] = {
                "runs": int(rigid.sum()), "violation_rate": float(bad[rigid].mean()) if rigid.any() else None,
                "ci": clopper_pearson(int(bad[rigid].sum()), int(rigid.sum()))}
            report["arms"][name] = {
                **arms[name], "violations": int(bad.sum()), "violation_rate": float(bad.mean()),
                "ci": clopper_pearson(int(bad.sum()), len(bad)), "by_stiffness": bins,
                "tipovers": int(sum(bool(r.get("tipover")) for r in mine)),
                "unstable": int(sum(bool(r.get("unstable")) for r in mine)),
                "errors": int(sum(r.get("status") != "ok" for r in mine)),
                "min_fn_margin": [r.get("min_fn_margin") for r in mine]}
        report["rows"] = rows
        return report
