"""``symslide tune``: robust synthesis, Monte Carlo certificate, python-control analysis, report."""

from __future__ import annotations

import html
import time
from pathlib import Path

import numpy as np

from ..output import atomic_write_text, save_figure, write_json
from .certify import MonteCarlo, sample_scenario
from .closed_loop import THETA, SampledLoop
from .robust import RobustTuner
from .sets import UncertaintySets

__all__ = ["tune", "stability_map", "loop_analysis", "write_report"]

BASELINE = {"k_n": 0.5, "tau_max": 5.0, "pressure_filter": 0.0}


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
        th[:, THETA.index("damping")] = 2 * zeta * np.sqrt(stiffness * base.vehicle.mass / base.geometry.n_wheels)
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


def _worst_trace(tuner: RobustTuner, k_n: float, tau_max: float, pressure_filter: float, duration: float) -> dict:
    """Simulate the synthesis's worst model with the tuned gains: e_n and tilt over time."""
    from ..loop.python import simulate

    i = tuner.best_["worst_model"]
    sc = MonteCarlo(tuner.sets, tuner.scenario).base()
    sc = sample_scenario(sc, tuner.samples_, i, k_n, tau_max, pressure_filter, tuner.sets.pressure_noise,
                         seed=0, duration=duration)
    res = simulate(sc, plant="compiled")
    log = res.log
    fn = log.normal_forces(true=True)
    R = log.rotation()
    n = np.asarray(log.meta["surface"]["normal"], float)
    tilt = np.degrees(np.arccos(np.clip(-(R[:, :, 2] @ (n / np.linalg.norm(n))), -1, 1)))
    e_n = np.roll(fn, -1, axis=1) - fn  # edge i -> i+1: f_{i+1} - f_i
    return {"sample": int(i), "t": log.t, "e_n": e_n, "tilt_deg": tilt, "summary": res.summary,
            "error": res.error, "theta": dict(zip(THETA, tuner.samples_.theta[i].tolist()))}


def tune(scenario="paper-3wheel", n_scenarios: int = 1000, mc_runs: int = 60, report_dir=None, quick: bool = False,
         workers=None, scheduler=None, progress: bool = True, seed: int = 0, filters=(0.0, 0.02)) -> dict:
    """Worst-case tuning of k_n, tau_max and the pressure filter, with a Monte Carlo certificate.

    What ``symslide tune`` runs: the worst case over ``n_scenarios`` sampled models of the
    identified uncertainty sets (the sampled closed loop linearized per contact mode; casadi/ipopt
    epigraph), then a certificate in the complementarity simulator against the paper's
    k_n = 0.5, the python-control loop analysis and, optionally, the HTML report.

    Parameters
    ----------
    scenario : str, path-like or Scenario
        The scenario giving the loop's structure (a preset name or a TOML file).
    n_scenarios : int
        Sampled models of the uncertainty sets (>= 10).
    mc_runs : int
        Certificate runs per arm (tuned and paper gains); 0: no certificate.
    report_dir : str or path-like, optional
        Write ``index.html`` and its figures here; the certificate's runs go to
        ``report_dir/monte-carlo`` (default ``.symslide-tune/monte-carlo``).
    quick : bool
        Two sequential passes instead of four, a lighter report.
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

    Returns
    -------
    dict
        The JSON of ``symslide tune --json``: ``k_n``, ``tau_max``, ``pressure_filter``,
        ``worst_case_margin`` (N), ``stability_margin``, ``scenarios``, ``models_holding``,
        ``synthesis``, ``uncertainty_sets``, ``loop_analysis``, ``total_seconds`` and, with
        ``mc_runs > 0``, ``monte_carlo`` (violation rates and Clopper-Pearson intervals).

    Examples
    --------
    >>> import symslide as ss
    >>> out = ss.tune("paper-3wheel", n_scenarios=10, mc_runs=0, quick=True, progress=False)
    >>> out["scenarios"], bool(0 < out["k_n"] < 1), "monte_carlo" in out
    (10, True, False)
    """
    t0 = time.perf_counter()
    sets = UncertaintySets.identified()
    tuner = RobustTuner(sets=sets, scenario=scenario, n_scenarios=n_scenarios, seed=seed, progress=progress,
                        filters=filters, sequential_passes=2 if quick else 4)
    tuner.fit()
    synth = tuner.to_dict()
    out = {k: synth[k] for k in ("k_n", "tau_max", "worst_case_margin", "stability_margin", "scenarios", "epsilon",
                                 "beta", "seconds")}
    out["pressure_filter"] = synth["pressure_filter"]
    out["models_holding"] = synth["models_holding"]  # share of sampled models whose worst case holds
    out["synthesis"] = synth
    out["uncertainty_sets"] = sets.to_dict()
    tuned = {"k_n": tuner.k_n_, "tau_max": tuner.tau_max_, "pressure_filter": tuner.pressure_filter_}
    out["loop_analysis"] = {"tuned": loop_analysis(tuner, tuner.k_n_, tuner.pressure_filter_),
                            "paper": loop_analysis(tuner, BASELINE["k_n"], 0.0)}
    mc = None
    if mc_runs > 0:
        work = Path(report_dir or ".symslide-tune") / "monte-carlo"
        mc = MonteCarlo(sets, scenario, runs=mc_runs, workers=workers, scheduler=scheduler, progress=progress,
                        backend="campaign" if scheduler is not None else "compiled")
        cert = mc.certify(tuned, BASELINE, work)
        a, b = cert["arms"]["tuned"], cert["arms"]["baseline"]
        better = [name for name, v in b["by_stiffness"].items()
                  if v["violation_rate"] is not None and a["by_stiffness"][name]["violation_rate"] is not None
                  and v["violation_rate"] < a["by_stiffness"][name]["violation_rate"]]
        out["monte_carlo"] = {"runs": cert["runs"], "violation_rate": a["violation_rate"], "ci": a["ci"],
                              "baseline_k_n": BASELINE["k_n"], "baseline_violation_rate": b["violation_rate"],
                              "baseline_ci": b["ci"], "seconds": cert["seconds"], "by_stiffness": {
                                  "tuned": a["by_stiffness"], "baseline": b["by_stiffness"]},
                              "baseline_better_in": better,
                              "tuned_counts": {k: a[k] for k in ("tipovers", "unstable", "errors")},
                              "baseline_counts": {k: b[k] for k in ("tipovers", "unstable", "errors")}}
    out["total_seconds"] = time.perf_counter() - t0
    if report_dir is not None:
        write_report(Path(report_dir), out, tuner, quick=quick)
    return out


# --- the report --------------------------------------------------------------------------------
def _fig_stability(path: Path, smap: dict, k_tuned: float, rigid_bound: float) -> None:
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
        ax.set_xscale("log")
        ax.set_xlabel("contact stiffness per wheel (N/m)")
        ax.set_title(f"damping ratio {z}", fontsize=9)
    np.atleast_1d(axes)[0].set_ylabel("k_n")
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="upper right")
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


def write_report(out: Path, payload: dict, tuner: RobustTuner, quick: bool = False) -> Path:
    """DIR/index.html with the sets, gains, margins, stability region, worst case, Monte Carlo, loop analysis."""
    from ..report.html import CSS

    out.mkdir(parents=True, exist_ok=True)
    smap = stability_map(tuner, tuner.pressure_filter_, stiffness=np.geomspace(1e3, 1e5, 9 if quick else 21),
                         gains=np.linspace(0, 0.6, 31 if quick else 61))
    pts = tuner.base().geometry.contact_points
    rigid = float(np.linalg.norm(pts[0, :2]) / np.sqrt(3))
    _fig_stability(out / "stability-region.png", smap, tuner.k_n_, rigid)
    _fig_margins(out / "margins.png", tuner)
    trace = _worst_trace(tuner, tuner.k_n_, tuner.tau_max_, tuner.pressure_filter_, duration=9.0)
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
    if "monte_carlo" in payload:
        m = payload["monte_carlo"]
        parts.append("<h2>Monte Carlo certificate</h2>")
        parts.append(f"<p>{m['runs']} fresh samples per arm, {m['seconds']:.0f} s.</p>")
        rows = [("tuned", _fmt(m["violation_rate"]), _fmt(m["ci"])),
                ("paper k_n = 0.5, tau_max = 5", _fmt(m["baseline_violation_rate"]), _fmt(m["baseline_ci"]))]
        parts.append(_table(rows, ["gains", "violation rate", "95 % interval (Clopper-Pearson)"]))
        bins = m["by_stiffness"]
        parts.append(_table([(b, bins["tuned"][b]["runs"], _fmt(bins["tuned"][b]["violation_rate"]),
                              _fmt(bins["baseline"][b]["violation_rate"])) for b in bins["tuned"]],
                            ["contact", "runs", "tuned", "k_n = 0.5"]))
        if m["baseline_better_in"]:
            parts.append(f"<p class='failed'>k_n = 0.5 has the lower violation rate in: "
                         f"{', '.join(m['baseline_better_in'])}.</p>")
    la = payload["loop_analysis"]
    parts.append("<h2>Linearized loop (python-control)</h2>")
    parts.append(_table([(name, _fmt(v["poles_abs_max"]), _fmt(v["least_damped"]["zeta"]),
                          _fmt(v["least_damped"]["wn_rad_s"]), _fmt(v["gain_margin"])) for name, v in la.items()],
                        ["gains", "max |pole|", "least damping ratio", "its frequency (rad/s)",
                         "gain margin (factor on k_n)"]))
    parts.append("<h2>Uncertainty sets</h2>")
    parts.append(_table(rows_sets, ["set", "value", "source"]))
    parts.append("</body></html>")
    path = out / "index.html"
    atomic_write_text(path, "\n".join(parts))
    return path
