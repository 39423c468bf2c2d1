"""Study: worst-case robust synthesis of k_n, tau_max and the pressure filter, with its Monte Carlo certificate."""

from __future__ import annotations

from pathlib import Path

__all__ = ["NAME", "TITLE", "run"]

NAME = "synthesis"
TITLE = "Gain synthesis: k_n and torque limit over the identified uncertainty sets"


def run(out_dir: Path, *, log_path: Path | None = None, quick: bool = False) -> dict:
    """``symslide tune`` into ``out_dir/synthesis``; the page's figures are copied up for the index."""
    import shutil

    from ..synthesis import tune

    report = Path(out_dir) / "synthesis"
    n, runs = (200, 4) if quick else (1000, 500)
    result = tune(n_scenarios=n, mc_runs=runs, report_dir=report, quick=quick, progress=False)
    figures = []
    for name in ("stability-region.png", "margins.png", "worst-case.png"):
        shutil.copy(report / name, Path(out_dir) / f"synthesis-{name}")
        figures.append(f"synthesis-{name}")
    mc = result.get("monte_carlo", {})
    notes = [f"Full report: synthesis/index.html ({n} sampled models, {runs} certificate runs per arm).",
             "Worst-case margin: min over sampled models of the lowest wheel-force bound minus delta_F; negative "
             "means no admissible gain keeps every model's worst case above delta_F."]
    if mc.get("baseline_better_in"):
        notes.append(f"k_n = 0.5 has the lower violation rate in: {', '.join(mc['baseline_better_in'])}.")
    for name, arm in mc.get("arms", {}).items():
        notes.append(f"{name}: {arm['violations']}/{arm['runs']} violations, 95 % CI [{arm['ci'][0]:.3f}, "
                     f"{arm['ci'][1]:.3f}] (compliant contact only {arm['compliant']['violations']}/"
                     f"{arm['compliant']['runs']}).")
    for side in ("replayed_series", "stress"):
        for name, arm in mc.get(side, {}).get("arms", {}).items():
            notes.append(f"beside it, {side.replace('_', ' ')}: {name} {arm['violations']}/{arm['runs']}, 95 % CI "
                         f"[{arm['ci'][0]:.3f}, {arm['ci'][1]:.3f}].")
    for name, law in result.get("laws", {}).items():
        notes.append(f"{name}: worst-case margin {law['worst_case_margin']:.3f} N, "
                     f"{law['models_holding_count']} of {result['scenarios']} models hold.")
    return {"k_n": result["k_n"], "tau_max": result["tau_max"], "pressure_filter": result["pressure_filter"],
            "worst_case_margin": result["worst_case_margin"], "stability_margin": result["stability_margin"],
            "scenarios": result["scenarios"], "epsilon": result["epsilon"], "beta": result["beta"],
            "seconds": result["seconds"], "monte_carlo": {k: mc[k] for k in ("runs", "violation_rate", "ci",
                                                                            "baseline_k_n", "baseline_violation_rate")
                                                          if k in mc},
            "law": result.get("law"), "budget": result.get("budget"), "discarded": result.get("discarded"),
            "figures": figures, "notes": notes,
            "command": f"symslide tune --report DIR --json OUT{' --quick' if quick else ''}"}
