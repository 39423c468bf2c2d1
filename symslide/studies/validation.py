"""The paper's validation studies: robustness (cases a-d), tip-over recovery, the three-wheel test."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..output import save_figure
from ..sim.contact import damping_for_ratio
from ..sim.contact import damping_ratio as contact_damping_ratio
from ..sim.scenario import load_scenario
from .paper_style import paper_level_runs, paper_level_summary, recovery_figure, traces_figure
from .phase import (
    AXIAL_SCALES,
    PAPER_AXIAL_SCALE,
    axial_variant,
    paper_table_blockers,
    paper_table_region,
    phase_curves,
    phase_figure,
    scale_variant,
    seed_runs,
    stiffness_map,
    stiffness_variant,
)
from .simruns import Run, RunResult, quick_version, run_batch
from .statics import stiffness_boundaries, theory_boundaries
from .verdicts import case_verdicts, decisions, explain_blockers, ordering, stiffness_decisions

__all__ = ["ROBUSTNESS", "RECOVERY", "THREE_WHEEL", "robustness", "recovery", "three_wheel",
           "PAPER_OUTCOMES", "APPROACHES", "parameter_analysis", "summarize_analysis", "analysis_runs",
           "analysis_figure", "loop_margins", "damping_ratio", "friction_thresholds", "ANALYSIS_FULL",
           "ANALYSIS_QUICK", "BASELINE", "outcome_probabilities", "probabilities_figure"]

CASES = ("a", "b", "c", "d")
APPROACHES = ("impedance", "impedance_2rd", "normal_force")
# The paper's Figs. "Force difference error" and "Contact conditions": tip-over (and instability).
PAPER_OUTCOMES = {
    "impedance": {c: True for c in CASES},
    "impedance_2rd": {"a": False, "b": False, "c": True, "d": True},
    "normal_force": {c: False for c in CASES},
}
COLORS = {"impedance": "tab:red", "impedance_2rd": "tab:orange", "normal_force": "tab:blue"}
LABELS = {"impedance": "impedance, $r_d$", "impedance_2rd": "impedance, $2r_d$", "normal_force": "normal-force, $r_d$"}


def _peer_available() -> bool:
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return False
    return True


def _scenario(name: str, quick: bool, uncertainty: dict | None):
    sc = load_scenario(name)
    if uncertainty is not None:
        sc = sc.replace(uncertainty=uncertainty)
    return quick_version(sc) if quick else sc


def _command(name: str, out_dir: Path, quick: bool) -> str:
    return f"symslide study {name} --out {out_dir}" + (" --quick" if quick else "")


def _outcome(r: RunResult) -> dict:
    s = r.summary
    return {"tipover": bool(s["tipover"]), "unstable": bool(s["unstable"]),
            "max_abs_en": s["max_abs_en"], "full_contact_reached": s["full_contact_reached"],
            "first_full_contact_t": s["first_full_contact_t"], "error": s["error"]}


def _figure(rows, path: Path, ylabel: str, title: str, step: bool = False) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 1, figsize=(8, 1.9 * len(rows) + 0.6), sharex=True, squeeze=False)
    for ax, (label, lines) in zip(axes[:, 0], rows):
        for name, t, y, color in lines:
            (ax.step if step else ax.plot)(t, y, color=color, lw=0.9, label=name, **({"where": "post"} if step else {}))
        ax.set_ylabel(ylabel)
        ax.set_title(label, loc="left", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, ncol=3, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path.name


# --- robustness: which parameter decides the outcome table ---------------------------------

#: The parameters the analysis varies, one at a time from the presets' values (the baseline).
#: Contact stiffness keeps the presets' damping ratio (see :func:`damping_ratio`); "rigid" is the
#: rigid contact mode. Uncertainty scale multiplies the identified lateral and torque axes (the
#: axial error stays as identified: once it exceeds the push every approach loses contact alike).
BASELINE = {"contact_stiffness": 1e3, "mu": 0.05, "uncertainty_scale": 1.0}
#: (parameter, values, cases) of the full analysis; the baseline values are not rerun.
ANALYSIS_FULL = (
    ("contact_stiffness", (3e3, 1e4, 1e5, "rigid"), CASES),
    ("mu", (0.02, 0.1, 0.2), CASES),
    ("uncertainty_scale", (2.0, 4.0), CASES),
    ("uncertainty_scale", (8.0,), ("d",)),
)
#: The --quick analysis: twelve short runs, case (d) (where the paper expects the most
#: failures) and case (a) (where it expects impedance at 2 r_d to hold).
ANALYSIS_QUICK = (
    ("contact_stiffness", (1e4, "rigid"), ("d",)),
    ("uncertainty_scale", (4.0,), ("d",)),
    ("contact_stiffness", (1e4,), ("a",)),
)


def damping_ratio(sc) -> float:
    """Return the contact's damping ratio, each wheel carrying its share of the mass: c / (2 sqrt(k m / n))."""
    n = sc.geometry.n_wheels
    k = float(sc.contact.per_wheel("stiffness", n).mean())
    c = float(sc.contact.per_wheel("damping", n).mean())
    return float(contact_damping_ratio(c, k, sc.vehicle.mass, n))


def _value_key(value) -> str:
    return value if isinstance(value, str) else f"{value:g}"


def _variant(sc, parameter: str, value, zeta: float):
    """``sc`` with one parameter set to ``value``."""
    if parameter == "contact_stiffness":
        return stiffness_variant(sc, value, zeta)
    if parameter == "mu":
        return sc.replace(contact={"mu_roll": float(value), "mu_lateral": float(value)})
    if parameter == "uncertainty_scale":
        return scale_variant(sc, float(value))
    raise ValueError(f"parameter: expected one of {sorted(BASELINE)}, got {parameter!r}")


def _approach_runs(sc, params: dict):
    """Build the three approaches on one scenario as campaign runs."""
    from ..campaign import CampaignRun

    wide = sc.replace(geometry={"wheel_distance": 2 * sc.geometry.wheel_distance})
    return [CampaignRun.from_scenario(s, params={**params, "approach": a}, controller=ctrl, plant="compiled")
            for a, s, ctrl in (("impedance", sc, "impedance"), ("impedance_2rd", wide, "impedance"),
                               ("normal_force", sc, "normal-force"))]


def analysis_runs(quick: bool = False, uncertainty: dict | None = None, grid=None, baseline: bool | None = None):
    """Build the campaign runs of the parameter analysis (labels in ``params``); also the damping ratio.

    ``grid``: (parameter, values, cases) triples, default :data:`ANALYSIS_QUICK` or
    :data:`ANALYSIS_FULL`; ``baseline``: also run the presets through the compiled plant (default:
    full runs only; quick runs take the baseline from the study's own cases).
    """
    grid = (ANALYSIS_QUICK if quick else ANALYSIS_FULL) if grid is None else grid
    baseline = (not quick) if baseline is None else baseline
    zeta = damping_ratio(load_scenario("paper-a"))
    runs = []
    if baseline:
        for case in CASES:
            runs += _approach_runs(_scenario(f"paper-{case}", quick, uncertainty),
                                   {"parameter": "baseline", "value": "preset", "case": case})
    for parameter, values, cases in grid:
        for value in values:
            for case in cases:
                sc = _variant(_scenario(f"paper-{case}", quick, uncertainty), parameter, value, zeta)
                runs += _approach_runs(sc, {"parameter": parameter, "value": _value_key(value), "case": case})
    return runs, zeta


def _row_outcome(row: dict) -> dict:
    return {"tipover": bool(row["tipover"]), "unstable": bool(row["unstable"]), "max_abs_en": row["max_abs_en"],
            "full_contact_reached": row["full_contact_reached"], "first_full_contact_t": row["first_full_contact_t"],
            "tipover_seconds": row.get("tipover_seconds"), "min_fn_margin": row.get("min_fn_margin"),
            "error": row["error"]}


def _score(table: dict) -> dict:
    """Paper agreement of one outcome table (case -> approach -> outcome).

    ``matches``: failed (tip-over or unstable) exactly where the paper reports a tip-over;
    ``tipover_matches``: the tip-over flag alone, as the study's ``agrees_with_paper``.
    """
    pairs = [(c, a) for c in table for a in table[c]]
    fail = {f"{c}/{a}": bool(table[c][a]["tipover"] or table[c][a]["unstable"]) for c, a in pairs}
    n = len(pairs)
    m = sum(fail[f"{c}/{a}"] == PAPER_OUTCOMES[a][c] for c, a in pairs)
    mt = sum(bool(table[c][a]["tipover"]) == PAPER_OUTCOMES[a][c] for c, a in pairs)
    return {"matches": m, "tipover_matches": mt, "compared": n,
            "agreement": f"{m} of {n}" + ("" if n == 12 else f" (cases {''.join(sorted(table))} only)"),
            "mismatched": sorted(k for k, v in fail.items() if v != PAPER_OUTCOMES[k.split('/')[1]][k.split('/')[0]])}


def loop_margins(stiffness_values, zeta: float, k_n: float = 0.5) -> dict:
    """Why contact stiffness decides the normal-force outcome, from the linearized sampled loop.

    SampledLoop is the spatial (>= 3 wheels) loop, so the spectral radius is that of the paper's
    three-wheel loop at the same per-wheel stiffness and damping ratio (the planar loop has the
    same structure: a torque k_n e_n that redistributes the normal forces through the contact).
    The rigid limit of the planar loop follows from statics: a torque step dtau changes
    e_n = f1 - f2 by dtau * de_n/dtau at once, so the per-sample loop gain is k_n |de_n/dtau|.
    """
    from ..stability import static_normal_forces
    from ..synthesis.closed_loop import LoopParameters, SampledLoop

    out: dict = {"k_n": k_n, "damping_ratio": zeta}
    sc3 = load_scenario("paper-3wheel")
    loop = SampledLoop(LoopParameters.from_scenario(sc3))
    m, n = sc3.vehicle.mass, sc3.geometry.n_wheels
    ks = [float(k) for k in stiffness_values if k != "rigid"]
    thetas = np.stack([LoopParameters.from_scenario(sc3, stiffness=k, damping=damping_for_ratio(k, zeta, m, n)).theta()
                       for k in ks])
    lins = loop.linearize(thetas, k_n=k_n, strict=False)
    out["three_wheel_spectral_radius"] = {f"{k:g}": (None if lin is None else lin.spectral_radius(k_n))
                                          for k, lin in zip(ks, lins)}

    def rho(k: float) -> float:
        th = LoopParameters.from_scenario(sc3, stiffness=k, damping=damping_for_ratio(k, zeta, m, n)).theta()
        lin = loop.linearize(th[None], k_n=k_n, strict=False)[0]
        return np.inf if lin is None else lin.spectral_radius(k_n)

    lo, hi = np.log10(1e3), np.log10(1e6)  # bisection in log k for the radius crossing 1
    if rho(10 ** lo) < 1.0 <= rho(10 ** hi):
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if rho(10 ** mid) < 1.0 else (lo, mid)
        out["three_wheel_critical_stiffness"] = 10 ** hi
    else:
        out["three_wheel_critical_stiffness"] = None
    planar = load_scenario("paper-a")
    gains = {}
    for label, factor in (("r_d", 1.0), ("2r_d", 2.0)):
        geo = planar.geometry.scaled(wheel_distance=factor)
        f0 = static_normal_forces(geo, np.array([[0.0, 0.0, 7.5]]), np.zeros((1, 3)))
        f1 = static_normal_forces(geo, np.array([[0.0, 0.0, 7.5]]), np.array([[0.0, 1e-3, 0.0]]))
        de_dtau = abs(((f1[0, 0] - f1[0, 1]) - (f0[0, 0] - f0[0, 1])) / 1e-3)
        gains[label] = {"de_n_dtau_per_m": de_dtau, "rigid_loop_gain": k_n * de_dtau,
                        "k_n_bound_rigid": 1.0 / de_dtau}
    out["planar_rigid_limit"] = gains
    out["notes"] = ("three_wheel_spectral_radius: max |eig| of the exact ZOH linearization of the sampled "
                    "paper-3wheel loop (SampledLoop.linearize) at k_n, per-wheel stiffness k and damping "
                    "2 zeta sqrt(k m / n); > 1 is an unstable full-contact equilibrium; "
                    "three_wheel_critical_stiffness: where it crosses 1 (bisection in log k). planar_rigid_limit: "
                    "statics of the planar end-effector (stability.static_normal_forces); rigid_loop_gain > 1 "
                    "means the torque k_n e_n over-corrects e_n within one sample when the contact is rigid")
    return out


OUTCOME_COLORS = {"holds": "#b7e1b0", "tipover": "#f4a582", "unstable": "#8c6bb1", "missing": "#e0e0e0"}


def _cell(outcome: dict | None) -> str:
    if outcome is None:
        return "missing"
    return "unstable" if outcome["unstable"] else "tipover" if outcome["tipover"] else "holds"


def summarize_analysis(rows, baseline_cases: dict, zeta: float, margins: dict | None = None,
                       baseline_source: str = "the study's cases") -> dict:
    """Summarize the parameter analysis from campaign rows (``params``: parameter, value, case, approach).

    ``baseline_cases`` (case -> approach -> outcome) is every parameter's preset level; rows with
    parameter "baseline" (the presets through the campaign's plant) are compared with it.
    """
    zeta = float(zeta)
    tables: dict[str, dict[str, dict]] = {}
    compiled_baseline: dict = {}
    failed = []
    for row in rows:
        p = row["params"]
        if row["status"] == "failed":  # an exception, not an outcome: left out (a grey cell), listed
            failed.append({**p, "error": str(row["error"]).splitlines()[0] if row["error"] else None})
            continue
        target = compiled_baseline if p["parameter"] == "baseline" else \
            tables.setdefault(p["parameter"], {}).setdefault(p["value"], {})
        target.setdefault(p["case"], {})[p["approach"]] = _row_outcome(row)
    parameters = {}
    for parameter, levels in tables.items():
        base_key = _value_key(BASELINE[parameter])
        cases_run = sorted({c for lv in levels.values() for c in lv})
        ordered = {base_key: {c: baseline_cases[c] for c in CASES}}
        ordered.update(levels)
        keys = sorted(ordered, key=lambda k: (k == "rigid", float(k) if k != "rigid" else 0.0))
        out_levels, flips = {}, []
        for key in keys:
            table = {c: ordered[key][c] for c in CASES if c in ordered[key]}
            out_levels[key] = {"cases": table, **_score(table), "baseline": key == base_key}
            if key == base_key:
                continue
            for c in table:
                for a in table[c]:
                    before, after = _cell(baseline_cases[c][a]), _cell(table[c][a])
                    if before != after:
                        flips.append({"value": key, "case": c, "approach": a, "from": before, "to": after,
                                      "paper": "tipover" if PAPER_OUTCOMES[a][c] else "holds",
                                      "towards_paper": (after != "holds") == PAPER_OUTCOMES[a][c]})
        entry: dict = {"values": keys, "baseline_value": base_key, "cases_run": cases_run, "levels": out_levels,
                       "flips": flips}
        if parameter == "contact_stiffness":
            entry["damping_ratio"] = zeta
            entry["damping"] = {k: (None if k == "rigid" else _damping(float(k), zeta)) for k in keys}
        parameters[parameter] = entry
    same = None
    if compiled_baseline:
        same = {c: {a: _cell(compiled_baseline[c][a]) == _cell(baseline_cases[c][a]) for a in compiled_baseline[c]}
                for c in compiled_baseline}
    out = {"baseline": {**BASELINE, "damping": 40.0, "damping_ratio": zeta, "source": baseline_source,
                        "agreement": _score(baseline_cases)},
           "parameters": parameters,
           "compiled_baseline_agrees_with_cases": same,
           "compiled_baseline": compiled_baseline or None,
           "failed_runs": failed,
           "loop": margins}
    out["friction_threshold"] = friction_thresholds()
    out["finding"] = _finding(out)
    return out


def _damping(k: float, zeta: float) -> float:
    sc = load_scenario("paper-a")
    return float(damping_for_ratio(k, zeta, sc.vehicle.mass, sc.geometry.n_wheels))


def friction_thresholds() -> dict:
    """Compute the static friction coefficient at which the sliding couple mu F h unloads a wheel, per case.

    Both wheels pressed, f1 + f2 = F and (f1 - f2) r = mu F h; a wheel drops below delta_F when
    mu = (r / h) (1 - 2 delta_F / F). No controller torque, no dynamics: an order of magnitude.
    """
    out = {}
    for case in CASES:
        sc = load_scenario(f"paper-{case}")
        r, h, F, d = (sc.geometry.wheel_distance, sc.geometry.tip_height, sc.reference.push_force,
                      sc.gains.delta_F)
        out[case] = {"push_force": F, "r_d": r, "h": h,
                     "mu_r_d": r / h * (1 - 2 * d / F), "mu_2r_d": 2 * r / h * (1 - 2 * d / F)}
    return out


def _flip_text(flips) -> str:
    return "; ".join(f"{f['case']}/{f['approach']} {f['from']} -> {f['to']} at {f['value']}"
                     f"{' (towards the paper)' if f['towards_paper'] else ' (away from the paper)'}" for f in flips)


def _finding(pa: dict) -> list[str]:
    """Write the textual finding from the numbers (nothing here is fixed in advance)."""
    lines = []
    b = pa["baseline"]["agreement"]
    lines.append(f"baseline (k = 1e3 N/m, c = 40 N s/m, zeta = {pa['baseline']['damping_ratio']:.3f}, mu = 0.05, "
                 f"identified uncertainty x1): {b['matches']} of {b['compared']} outcomes as in the paper; "
                 f"mismatched: {', '.join(b['mismatched']) or 'none'}")
    best = []
    for name, entry in pa["parameters"].items():
        lv = entry["levels"]
        counts = ", ".join(f"{k}: {v['agreement']}" for k, v in lv.items())
        lines.append(f"{name}: agreement per value {counts}. Flips from the baseline: "
                     f"{_flip_text(entry['flips']) or 'none'}")
        full = [(v["matches"], k) for k, v in lv.items() if v["compared"] == 12 and not v["baseline"]]
        if full:
            m, k = max(full)
            best.append((m, name, k))
    loop = pa.get("loop")
    stiff = pa["parameters"].get("contact_stiffness")
    if loop and stiff:
        rho = ", ".join(f"k = {k}: {v:.3f}" for k, v in loop["three_wheel_spectral_radius"].items() if v is not None)
        if loop.get("three_wheel_critical_stiffness"):
            rho += f" (radius 1 at k = {loop['three_wheel_critical_stiffness']:.3g} N/m)"
        rl = loop["planar_rigid_limit"]["r_d"]
        nf_fail = [f for f in stiff["flips"] if f["approach"] == "normal_force" and f["to"] != "holds"]
        lines.append(
            f"why stiffness: the normal-force loop tau = k_n e_n with k_n = {loop['k_n']} redistributes the "
            f"wheel forces through the contact; spectral radius of the linearized sampled loop (3-wheel "
            f"SampledLoop, same zeta) {rho}; in the rigid limit a torque step moves e_n by "
            f"{rl['de_n_dtau_per_m']:.2f} N per N m at once (planar statics), a per-sample loop gain of "
            f"{rl['rigid_loop_gain']:.2f} (stable only for k_n < {rl['k_n_bound_rigid']:.3f} N m/N). "
            + ("The simulated normal-force runs fail at: " + ", ".join(f"{f['case']}@{f['value']}" for f in nf_fail)
               + ", consistent with the loop losing stability as the contact stiffens: the paper's gain "
               "is admissible only for soft contact." if nf_fail else
               "The simulated normal-force runs hold at every swept stiffness."))
    mu = pa["parameters"].get("mu")
    if mu:
        th = pa["friction_threshold"]
        lines.append(
            "why friction: sliding friction at the tip gives the couple mu F h about the CoM, balanced "
            "statically by the split e_n = mu F h / r_d; a wheel unloads at mu* = (r_d / h)(1 - 2 delta_F / F): "
            + ", ".join(f"{c}: {v['mu_r_d']:.2f} (2r_d: {v['mu_2r_d']:.2f})" for c, v in th.items())
            + " (statics, before dynamics and the controllers' own torque); flips: "
            + (_flip_text(mu["flips"]) or "none"))
    if best:
        m, name, k = max(best)
        lines.append(f"best single-parameter change: {name} = {k} with {m} of 12 (baseline "
                     f"{b['matches']} of 12); no single parameter value in this sweep reproduces all 12"
                     if m < 12 else f"{name} = {k} reproduces all 12 outcomes")
    return lines


PARAMETER_LABELS = {"contact_stiffness": "contact stiffness k [N/m] (zeta kept)", "mu": "friction mu",
                    "uncertainty_scale": "uncertainty scale (lateral, torque)"}


def analysis_figure(pa: dict, path: Path) -> str:
    """Draw the outcome matrix per parameter value.

    Rows case/approach, columns values; colour = outcome, text = max |e_n| and whether the outcome
    is the paper's; the agreement count under each column.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    params = list(pa["parameters"].items())
    widths = [max(2, len(e["values"])) for _, e in params]
    cases_run = sorted({c for _, e in params for c in e["cases_run"]})
    rows = [(c, a) for c in cases_run for a in APPROACHES]  # the same rows in every panel
    n_rows = len(rows)
    fig, axes = plt.subplots(1, len(params), figsize=(1.3 * sum(widths) + 2.2, 0.42 * n_rows + 2.2),
                             gridspec_kw={"width_ratios": widths}, squeeze=False)
    colors = {k: matplotlib.colors.to_rgb(v) for k, v in OUTCOME_COLORS.items()}
    for i, (ax, (name, entry)) in enumerate(zip(axes[0], params)):
        img = np.ones((len(rows), len(entry["values"]), 3))
        for j, key in enumerate(entry["values"]):
            table = entry["levels"][key]["cases"]
            for r, (c, a) in enumerate(rows):
                o = table.get(c, {}).get(a)
                cell = _cell(o)
                img[r, j] = colors[cell]
                if o is None:
                    continue
                ok = (cell != "holds") == PAPER_OUTCOMES[a][c]
                en = o["max_abs_en"]
                ax.text(j, r, f"{'-' if en is None else f'{en:.1f}'}\n{'✓' if ok else '✗'}", ha="center",
                        va="center", fontsize=7, color="black" if cell != "unstable" else "white")
        ax.imshow(img, aspect="auto", interpolation="nearest")
        ax.set_xticks(range(len(entry["values"])))
        ax.set_xticklabels([f"{k}{' *' if k == entry['baseline_value'] else ''}\n"
                            f"{entry['levels'][k]['matches']}/{entry['levels'][k]['compared']}"
                            for k in entry["values"]], fontsize=8)
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels([f"({c}) {LABELS[a]}" for c, a in rows] if i == 0 else [], fontsize=8)
        ax.set_title(PARAMETER_LABELS.get(name, name), fontsize=9)
        for r in range(len(APPROACHES), len(rows), len(APPROACHES)):
            ax.axhline(r - 0.5, color="k", lw=0.8)
    fig.legend(handles=[Patch(color=OUTCOME_COLORS[k], label=k) for k in ("holds", "tipover", "unstable")],
               loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle("Robustness outcome per parameter value, the others at the presets (* = preset)\n"
                 "cell: max |e_n| [N] and ✓/✗ = the paper's outcome or not; under each value: matches / compared",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path.name


def parameter_analysis(out_dir: Path, cases: dict, *, quick: bool = False, uncertainty: dict | None = None,
                       grid=None, baseline: bool | None = None, workers: int | None = None,
                       progress: bool = True, reuse_stale: bool = False) -> dict:
    """Vary contact stiffness, friction and uncertainty level one at a time; which decides the table.

    Runs through the campaign machinery (compiled plant, resumable in
    ``out_dir/parameter-analysis``); ``cases`` is the study's own outcome table (the baseline).
    """
    import os
    import time

    from ..campaign import run_campaign

    grid = (ANALYSIS_QUICK if quick else ANALYSIS_FULL) if grid is None else grid
    runs, zeta = analysis_runs(quick, uncertainty, grid, baseline)
    t0 = time.perf_counter()
    res = run_campaign(runs, Path(out_dir) / "parameter-analysis", workers=workers or min(2, os.cpu_count() or 1),
                       progress=progress, name="robustness-parameter-analysis", reuse_stale=reuse_stale)
    # The loop's spectral radius is cheap (milliseconds): always the three decades.
    stiff = sorted({1e3, 1e4, 1e5} | {float(v) for p, vals, _ in grid if p == "contact_stiffness"
                                       for v in vals if v != "rigid"})
    pa = summarize_analysis(res.rows, cases, zeta, loop_margins(stiff, zeta),
                            baseline_source="the study's cases (plant 'symslide')")
    pa["runs"] = {"n": len(runs), "computed": res.summary["computed"], "reused": res.summary["reused"],
                  "failed": res.summary["failed"], "stale": res.summary.get("stale"), "plant": "compiled",
                  "campaign_dir": str(res.out_dir),
                  "wall_seconds": time.perf_counter() - t0, "quick": quick}
    return pa


def outcome_probabilities(scenarios: dict, seeds: int, progress: bool = False) -> dict:
    """Estimate P(tip-over), P(unstable) and |e_n| over ``seeds`` seeds per case and approach.

    The seed is the sensor-noise realization; on the compiled closed loop: ``scenarios`` maps
    (case, approach) to (scenario, controller).
    """
    from ..campaign import wilson_interval

    out: dict = {}
    for (case, approach), rows in seed_runs(scenarios, seeds, progress).items():
        tip = sum(bool(r["tipover"]) for r in rows)
        unstable = sum(bool(r["unstable"]) for r in rows)
        en = [r["max_abs_en"] for r in rows if r["max_abs_en"] is not None]
        out.setdefault(case, {})[approach] = {
            "runs": seeds, "tipovers": tip, "p_tipover": tip / seeds, "p_tipover_ci95": wilson_interval(tip, seeds),
            "unstable": unstable, "p_unstable": unstable / seeds, "p_unstable_ci95": wilson_interval(unstable, seeds),
            "worst_abs_en": max(en) if en else None, "median_abs_en": float(np.median(en)) if en else None,
            "paper_tipover": PAPER_OUTCOMES[approach][case]}
    return out


def probabilities_figure(probs: dict, path: Path) -> str:
    """P(tip-over) per case and approach with 95 % intervals; the paper's outcome marked."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    width = 0.26
    for j, a in enumerate(APPROACHES):
        x = np.arange(len(CASES)) + (j - 1) * width
        p = np.array([probs[c][a]["p_tipover"] for c in CASES])
        ci = np.array([probs[c][a]["p_tipover_ci95"] for c in CASES])
        # Wilson bounds can sit a rounding error inside p at p = 0 or 1: no negative bar lengths.
        bars = np.clip([p - ci[:, 0], ci[:, 1] - p], 0.0, None)
        ax.errorbar(x, p, yerr=bars, fmt="o", color=COLORS[a], ecolor=COLORS[a], capsize=4, lw=1.2, ms=7,
                    label=LABELS[a])
        paper = [1.0 if PAPER_OUTCOMES[a][c] else 0.0 for c in CASES]
        ax.scatter(x, paper, marker="_", s=300, color="k", zorder=3, label="paper" if j == 0 else None)
    n = probs[CASES[0]][APPROACHES[0]]["runs"]
    ax.set_xticks(np.arange(len(CASES)), [f"case ({c})" for c in CASES])
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("P(tip-over)")
    ax.set_title(f"Tip-over probability over {n} seeds (sensor noise), 95 % Wilson intervals; black bars: the paper",
                 fontsize=10)
    ax.legend(fontsize=8, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    ax.grid(axis="y", alpha=0.3)
    save_figure(fig, path, bbox_inches="tight")
    plt.close(fig)
    return path.name


def _robustness_notes(seeds: int, zeta: float, quick: bool) -> list[str]:
    """Explain the robustness study's keys (the page's notes)."""
    return [f"phase: per case and approach, P(failure: tip-over or unstable) over {seeds} seeds (p_tipover and "
                      "p_unstable apart) against the uncertainty scale s "
                      "(lateral and torque axes; grid 0.5-8 refined by bisection in log s at P = 1/2: curve, s50, "
                      "s50_ci from the grid points' 95 % Wilson intervals) and stiffness_map over (contact stiffness "
                      f"1e3-1e5 N/m and rigid, damping ratio {zeta:.2f}) x s, {10 if quick else 20} seeds a point; "
                      "phase[case][approach].axial: the same against the identified axial force error's scale "
                      "(lateral and torque as identified; the paper's level, axial error about the push, is about 4)",
                      "paper_table_region: the map's points where all twelve cells of the paper's table hold "
                      "(P(failure) > 1/2 where the paper tips or is unstable, < 1/2 elsewhere)",
                      f"probabilities: each case and approach over {seeds} seeds (the sensor-noise realization; "
                      "the replayed uncertainty series is the same in every run), compiled closed loop, with 95 % "
                      "Wilson intervals; 'cases' is the single run on the scenario's own seed",
                      "tip-over: some wheel below delta_F = 1 N while another is in contact, after full "
                      "contact was first held for 0.1 s (true normal forces)",
                      "unstable: solver failure, non-finite state, tilt beyond 45 deg or detached at the end",
                      "uncertainty_scale_sweep_case_d: case (d) with the identified lateral and torque "
                      "uncertainty multiplied by the scale (axial error as identified; scales > 1 from the "
                      "parameter analysis, compiled plant); first_failing_uncertainty_scale_case_d: the smallest "
                      "scale with a tip-over or instability (null: none in the sweep)",
                      "parameter_analysis: contact stiffness (damping at the presets' damping ratio; 'rigid' the "
                      "rigid contact mode), friction mu (rolling and lateral) and the uncertainty scale, each "
                      "varied alone from the presets, all three approaches, through the campaign machinery "
                      "(compiled plant); matches: failed (tip-over or unstable) exactly where the paper reports "
                      "a tip-over; figure robustness-parameters.png"] + [
        "theory (phase[case][approach].theory): static onsets of the derived planar model per axis "
        "(symslide.studies.statics): quasi_static (the contact carries rolling friction, criterion "
        "min f_n >= delta_F), support (the contact holds the whole lateral force: f_x h against the support), "
        "force_angle (the same wrench, force-angle measure alpha = 0); the controller's torque from the "
        "derived law (normal-force: e_n = -tau / (r_d + k_n), saturated), the axial error uncompensated; "
        "equilibrium: the worst static |e_n| at the identified level against its bound f_z - 2 delta_F",
        "decided_by (per axis, and per stiffness in stiffness_map.decided_by): statics when the "
        "quasi-static onset lies within the measured s50 interval widened by x1.5, otherwise dynamics "
        "(earlier: the loop fails before statics; later: inertia and the compliant contact ride through "
        "the static violation)",
        "ordering: per case and axis, whether normal-force control's measured onset lies above both impedance "
        "variants' (above: s50 against s50; separated: the intervals do not overlap); failures name the "
        "cell and the physics; verdicts: the same as text per case",
        "paper_table_blockers: the map points closest to the paper's table (fewest mismatched cells), each "
        "mismatched cell with whether statics fails there too (physics: statics when statics agrees with "
        "the measured outcome)",
        f"paper_level: single runs at the paper-level point (axial error x{PAPER_AXIAL_SCALE:g}): the twelve cells, "
        "the recovery from 0/10/20 deg and the three-wheel approach; figures robustness-paper-*.png"]


def _phase_study(cells: dict, seeds: int, quick: bool) -> dict:
    """Issue 17's maps, the static boundaries over them, the ordering claim and the verdicts.

    P(failure) against the uncertainty scale and the axial error's scale, and over (contact
    stiffness, scale); the static onsets of :mod:`.statics` per cell and per stiffness; which
    physics decides each cell (:mod:`.verdicts`).
    """
    zeta = damping_ratio(load_scenario("paper-a"))
    phase = phase_curves(cells, seeds, refine=2 if quick else 3)
    axial = phase_curves(cells, seeds, refine=2 if quick else 3, variant=axial_variant, scales=AXIAL_SCALES)
    smap = stiffness_map(cells, 10 if quick else 20, zeta=zeta)
    theory = theory_boundaries(cells)
    stiff_theory = stiffness_boundaries(cells, zeta)
    for c in CASES:
        for a in APPROACHES:
            phase[c][a]["stiffness_map"] = {**smap[c][a], "static_onset": stiff_theory[c][a]["onset"]}
            phase[c][a]["axial"] = axial[c][a]
            phase[c][a]["theory"] = theory[c][a]
    cells_decided = decisions(phase, theory)
    for c in CASES:
        for a in APPROACHES:
            phase[c][a]["decided_by"] = cells_decided[c][a]
            phase[c][a]["stiffness_map"]["decided_by"] = [
                {"stiffness": d["stiffness"], "decided_by": d["decided_by"], "direction": d["direction"]}
                for d in stiffness_decisions(phase[c][a])]
    region = paper_table_region(smap, PAPER_OUTCOMES)
    order = ordering(phase, theory)
    return {"phase": phase, "axial": axial, "theory": theory, "stiffness_theory": stiff_theory, "region": region,
            "blockers": explain_blockers(paper_table_blockers(smap, PAPER_OUTCOMES), stiff_theory),
            "ordering": order, "verdicts": case_verdicts(phase, theory, order, PAPER_OUTCOMES, region),
            "zeta": zeta}


def _single_run_figures(res: dict, out_dir: Path) -> list[str]:
    """Draw e_n and beta of the single runs per case (the scenarios' own seeds)."""
    def rows(trace):
        return [(f"case ({c})", [(LABELS[a], res[f"{c}/{a}"].t, trace(res[f"{c}/{a}"]), COLORS[a]) for a in APPROACHES])
                for c in CASES]

    return [_figure(rows(lambda r: r.e_n[:, 0]), out_dir / "robustness-en.png", "$e_n$ [N]",
                    "Force difference error $e_n = f_{n1} - f_{n2}$"),
            _figure(rows(lambda r: r.beta), out_dir / "robustness-beta.png", r"$\beta$",
                    "Contact condition (true normal forces)", step=True)]


def _case_runs(quick: bool, uncertainty: dict | None) -> list[Run]:
    """Build the twelve cells (case, approach) of the paper's table as runs labelled ``<case>/<approach>``."""
    runs = []
    for case in CASES:
        sc = _scenario(f"paper-{case}", quick, uncertainty)
        wide = sc.replace(geometry={"wheel_distance": 2 * sc.geometry.wheel_distance})
        runs += [Run(f"{case}/impedance", sc, "impedance"), Run(f"{case}/impedance_2rd", wide, "impedance"),
                 Run(f"{case}/normal_force", sc, "normal-force")]
    return runs


def _paper_style(out_dir: Path, res: dict, cells: dict) -> tuple[dict, list[str]]:
    """Draw the paper-style figures (:mod:`.paper_style`) from the batch's runs; return their summary too."""
    from .statics import planar_statics

    axial_error = float(np.mean(planar_statics(*cells[("a", "normal_force")]).f_z_unc))
    summary = paper_level_summary(res, cells, axial_error)
    figures = [traces_figure(res, res, cells, out_dir / "robustness-paper-en.png", "e_n", COLORS, LABELS),
               traces_figure(res, res, cells, out_dir / "robustness-paper-beta.png", "beta", COLORS, LABELS),
               recovery_figure(res, out_dir / "robustness-paper-recovery.png")]
    return summary, figures


def robustness(out_dir: Path, *, log_path: Path | None = None, quick: bool = False,
               uncertainty: dict | None = None, analysis_grid=None, workers: int | None = None) -> dict:
    """Run cases (a)-(d) with impedance at r_d and 2 r_d and normal-force control at r_d.

    With the outcome probabilities, the phase diagram and its theory, the paper-style figures and
    the parameter analysis (``analysis_grid``: see :func:`parameter_analysis`).
    """
    runs = _case_runs(quick, uncertainty)
    cells = {(r.label[0], r.label[2:]): (r.scenario, r.controller) for r in runs}
    # The same cases in the MuJoCo peer plant (full runs only: it doubles the work).
    peer = not quick and _peer_available()
    if peer:
        runs += [Run(f"mujoco/{r.label}", r.scenario, r.controller, plant="mujoco") for r in list(runs)]
    runs += paper_level_runs(cells, lambda name: _scenario(name, quick, uncertainty))
    res = run_batch(runs, workers=workers)
    cases = {c: {a: _outcome(res[f"{c}/{a}"]) for a in APPROACHES} for c in CASES}
    # The same cells over seeds: a single run's verdict can be a coin flip.
    seeds = 20 if quick else 50
    probs = outcome_probabilities(cells, seeds)
    # Where the table holds and where it breaks, and which physics decides (issue 17).
    study = _phase_study(cells, seeds, quick)
    phase, region = study["phase"], study["region"]
    paper_level, paper_figures = _paper_style(out_dir, res, cells)
    peer_cases: dict | str = ({c: {a: _outcome(res[f"mujoco/{c}/{a}"]) for a in APPROACHES} for c in CASES}
                              if peer else "skipped (quick run or mujoco not installed)")
    # Which parameter decides the table: contact stiffness, friction and the uncertainty level,
    # one at a time (the uncertainty-scale sweep of case (d) is part of it).
    pa = parameter_analysis(out_dir, cases, quick=quick, uncertainty=uncertainty, grid=analysis_grid,
                            workers=workers)
    scales = pa["parameters"].get("uncertainty_scale", {"levels": {"1": {"cases": cases}}})["levels"]
    sweep = {k: lv["cases"]["d"] for k, lv in scales.items() if "d" in lv["cases"]}
    first_tip = {a: next((float(k) for k, row in sweep.items() if row[a]["tipover"] or row[a]["unstable"]), None)
                 for a in APPROACHES}
    agreement = {c: {a: cases[c][a]["tipover"] == PAPER_OUTCOMES[a][c] for a in APPROACHES} for c in CASES}
    figures = [*_single_run_figures(res, out_dir), analysis_figure(pa, out_dir / "robustness-parameters.png"),
               probabilities_figure(probs, out_dir / "robustness-probabilities.png"),
               phase_figure(phase, out_dir / "robustness-phase.png", COLORS, LABELS, PAPER_OUTCOMES, study["axial"],
                            theory=study["theory"], stiffness_theory=study["stiffness_theory"], region=region),
               *paper_figures]
    matches = sum(v for row in agreement.values() for v in row.values())
    same = None
    if isinstance(peer_cases, dict):
        same = {c: {a: cases[c][a]["tipover"] == peer_cases[c][a]["tipover"] for a in APPROACHES} for c in CASES}
    return {"cases": cases, "mujoco_cases": peer_cases, "plants_agree_on_tipover": same,
            "paper_tipover": PAPER_OUTCOMES, "agrees_with_paper": agreement,
            "probabilities": probs, "phase": phase, "paper_table_region": region or None,
            "paper_table_blockers": study["blockers"], "ordering": study["ordering"], "verdicts": study["verdicts"],
            "paper_level": paper_level,
            "uncertainty_scale_sweep_case_d": sweep, "first_failing_uncertainty_scale_case_d": first_tip,
            "parameter_analysis": pa,
            "agreement_count": f"{matches} of {len(CASES) * len(APPROACHES)}",
            "uncertainty": uncertainty or load_scenario("paper-a").uncertainty or {"source": "none"},
            "figures": figures, "command": _command("robustness", out_dir, quick),
            "notes": _robustness_notes(seeds, study["zeta"], quick)}


def recovery(out_dir: Path, *, log_path: Path | None = None, quick: bool = False,
             uncertainty: dict | None = None) -> dict:
    """Tip-over recovery under case (d) from initial contact angles of 0, 10 and 20 deg."""
    angles = (0, 10, 20)
    runs = [Run(f"{b}", _scenario(f"paper-recovery-{b}", quick, uncertainty), "normal-force") for b in angles]
    peer = not quick and _peer_available()
    if peer:
        runs += [Run(f"mujoco/{r.label}", r.scenario, r.controller, plant="mujoco") for r in list(runs)]
    res = run_batch(runs)
    out = {}
    for b in angles:
        r = res[str(b)]
        o = _outcome(r)
        o["recovered"] = bool(r.summary["full_contact_reached"])
        o["peak_abs_en"] = float(np.max(np.abs(r.e_n))) if len(r.e_n) else None
        out[f"{b}deg"] = o
    rows = [(f"$\\delta\\beta$ = {b} deg",
             [("symslide", res[str(b)].t, res[str(b)].e_n[:, 0], "tab:blue")]
             + ([("MuJoCo", res[f"mujoco/{b}"].t, res[f"mujoco/{b}"].e_n[:, 0], "tab:gray")] if peer else []))
            for b in angles]
    if peer:
        out["mujoco"] = {f"{b}deg": {**_outcome(res[f"mujoco/{b}"]),
                                     "recovered": bool(res[f"mujoco/{b}"].summary["full_contact_reached"])}
                         for b in angles}
    figures = [_figure(rows, out_dir / "recovery-en.png", "$e_n$ [N]", "Tip-over recovery, case (d)")]
    return {"angles": {k: v for k, v in out.items() if k != "mujoco"},
            "mujoco": out.get("mujoco", "skipped (quick run or mujoco not installed)"),
            "all_recovered": all(v["recovered"] for k, v in out.items() if k != "mujoco"),
            "figures": figures, "command": _command("recovery", out_dir, quick)}


def three_wheel(out_dir: Path, *, log_path: Path | None = None, quick: bool = False,
                uncertainty: dict | None = None) -> dict:
    """Run the three-wheel system approaching at 15 deg about x_B and -5 deg about y_B."""
    sc = _scenario("paper-3wheel", quick, uncertainty)
    runs = [Run("symslide", sc, "normal-force")]
    if _peer_available():
        runs.append(Run("mujoco", sc, "normal-force", plant="mujoco"))
    res = run_batch(runs)
    out = {}
    rows = []
    for label, r in res.items():
        o = _outcome(r)
        tail = r.t > r.t[-1] - 1.0
        o["final_abs_en"] = [float(np.mean(np.abs(r.e_n[tail, i]))) for i in range(3)]
        o["converged"] = bool(o["full_contact_reached"] and max(o["final_abs_en"]) < 2.0)
        spans = r.summary["tipover_intervals"]
        o["tipover_intervals"] = spans
        o["tipover_seconds"] = float(sum(b - a + 0.01 for a, b in spans))
        out[label] = o
        rows.append((f"{label} plant", [(f"$e_{{n{i + 1}}}$", r.t, r.e_n[:, i], c)
                                        for i, c in enumerate(("tab:blue", "tab:orange", "tab:green"))]))
    figures = [_figure(rows, out_dir / "three-wheel-en.png", "$e_{ni}$ [N]",
                       "Three wheels: 15 deg about $x_B$, -5 deg about $y_B$, case (d)")]
    return {"plants": out, "figures": figures, "command": _command("three-wheel", out_dir, quick),
            "notes": ["e_n1 = f3 - f2, e_n2 = f1 - f3, e_n3 = f2 - f1 (paper's planes); converged: "
                      "full contact reached and mean |e_ni| over the last second below 2 N; tip-over "
                      "intervals: some wheel below delta_F while another carries load, after full contact"]}


class _Module:
    def __init__(self, name, title, func):
        self.NAME, self.TITLE, self.run = name, title, func


ROBUSTNESS = _Module("robustness", "Robustness for tip-over avoidance (paper Table Testing Scenarios)", robustness)
RECOVERY = _Module("recovery", "Tip-over recovery from initial contact angles", recovery)
THREE_WHEEL = _Module("three-wheel", "Three-wheel system", three_wheel)
