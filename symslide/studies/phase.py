"""The robustness table as a phase diagram, on the compiled closed loop.

Failure probability against the uncertainty scale and the contact stiffness, per case and
approach. For each case (a)-(d) and approach (impedance at r_d and 2 r_d, normal-force control),
P(failure) (a tip-over after full contact, or an unstable run: never in full contact, detached or
tilted past 45 deg; the paper's table counts both) over ``seeds`` seeds (the sensor-noise
realization) on a log grid of the uncertainty scale s (the identified lateral and torque
uncertainty times s, the axial error as identified), the grid refined
by bisection in log s where P crosses 1/2; then a map over (contact stiffness, s). The paper's
table holds at a point when every approach the paper says tips over does so with P > 1/2 and
every other with P < 1/2.
"""

from __future__ import annotations

import numpy as np

from ..sim.contact import damping_for_ratio

__all__ = ["SCALES", "AXIAL_SCALES", "PAPER_AXIAL_SCALE", "STIFFNESS", "scale_variant", "stiffness_variant",
           "axial_variant", "seed_runs", "probability",
           "phase_curves",
           "stiffness_map",
           "paper_table_region", "paper_table_blockers", "THEORY_STYLE", "phase_figure"]

#: The log grid of the uncertainty scale before refinement.
SCALES = (0.5, 1.0, 2.0, 4.0, 8.0)
#: The axial error's scales: the virtual experiment's axial error is about a quarter of the push,
#: the paper's about all of it (x4).
AXIAL_SCALES = (0.5, 1.0, 2.0, 4.0, 8.0)
#: The paper-level point on the axial axis: the identified axial error (about a quarter of the
#: push) times 4, about the whole push as the paper reports it.
PAPER_AXIAL_SCALE = 4.0
#: Contact stiffness of the map (N/m; "rigid": the rigid contact mode).
STIFFNESS = (1e3, 1e4, 1e5, "rigid")


def stiffness_variant(sc, stiffness, zeta: float):
    """Return ``sc`` with compliant contact of ``stiffness`` (N/m), or ``"rigid"``: the rigid mode.

    The damping is at the damping ratio ``zeta`` for each wheel's share of the vehicle's mass.
    """
    if stiffness == "rigid":
        return sc.replace(contact={"mode": "rigid"})
    k = float(stiffness)
    n = sc.geometry.n_wheels
    return sc.replace(contact={"mode": "compliant", "stiffness": k,
                               "damping": float(damping_for_ratio(k, zeta, sc.vehicle.mass, n))})


def scale_variant(sc, s: float, stiffness=None, zeta: float = 0.5):
    """Return ``sc`` with its uncertainty scaled by ``s`` on the lateral and torque axes.

    The axial error stays as identified; given, the contact stiffness too (:func:`stiffness_variant`).
    """
    sc = sc.replace(uncertainty={"scale": [s, s, 1.0, s, s, s]})
    return sc if stiffness is None else stiffness_variant(sc, stiffness, zeta)


def seed_runs(cells: dict, seeds: int, progress: bool = False) -> dict:
    """Run each cell over seeds 0 .. seeds - 1 (the sensor-noise realization); return the summaries.

    ``cells`` maps a key to (scenario, controller); returns key -> list of summaries. One batch of
    the compiled loop.
    """
    from ..loop import simulate_batch

    keys = list(cells)
    batch = [cells[k][0].replace(scenario={"seed": s}, controller={"name": cells[k][1]})
             for k in keys for s in range(seeds)]
    results = simulate_batch(batch, progress=progress)
    return {k: [r.summary for r in results[i * seeds:(i + 1) * seeds]] for i, k in enumerate(keys)}


def probability(cells: dict, seeds: int) -> dict:
    """Count the failures per cell over ``seeds`` seeds (:func:`seed_runs`).

    Returns key -> (failed, runs, tip-overs, unstable), failed = tipped over or unstable (a run that
    never reaches full contact, leaves the surface or tilts past 45 deg counts as unstable).
    """
    out = {}
    for k, rows in seed_runs(cells, seeds).items():
        tip = sum(bool(r["tipover"]) for r in rows)
        unstable = sum(bool(r["unstable"]) for r in rows)
        failed = sum(bool(r["tipover"] or r["unstable"]) for r in rows)
        out[k] = (failed, seeds, tip, unstable)
    return out


def _s50(curve: list[list[float]]) -> tuple[float | None, list[float] | None]:
    """Return the scale where P crosses 1/2 (linear in log s between the bracket) and the bracket."""
    for (s0, p0), (s1, p1) in zip(curve, curve[1:]):
        if p0 < 0.5 <= p1:
            w = (0.5 - p0) / (p1 - p0)
            return float(np.exp((1 - w) * np.log(s0) + w * np.log(s1))), [s0, s1]
    return None, None


def axial_variant(sc, s: float):
    """Return ``sc`` with the identified axial force error (f_z of the uncertainty) times ``s``.

    The lateral and torque axes stay as identified.
    """
    return sc.replace(uncertainty={"scale": [1.0, 1.0, s, 1.0, 1.0, 1.0]})


def phase_curves(cases: dict, seeds: int, refine: int = 3, variant=scale_variant, scales=SCALES) -> dict:
    """Compute P(failure: tip-over or unstable) against a scale of the uncertainty per case and approach.

    ``variant(sc, s)``: :func:`scale_variant`, the lateral and torque axes, or
    :func:`axial_variant`; ``scales`` the grid before refinement.

    ``cases`` maps (case, approach) to (scenario, controller). Returns, per case and approach,
    ``curve`` ([[s, p], ...] ascending in s), ``s50`` (the 1/2 crossing, linear in log s
    between the bracketing grid points after ``refine`` bisections; None when the grid never
    brackets it) and ``s50_ci``: from the largest grid s whose 95 % Wilson interval of P lies
    below 1/2 to the smallest whose interval lies above (None at an open end).
    """
    from ..campaign import wilson_interval

    points: dict = {k: {} for k in cases}
    counts: dict = {k: {} for k in cases}
    parts: dict = {k: {} for k in cases}
    todo = {(k, s): variant(sc, s) for k, (sc, _) in cases.items() for s in scales}
    for _ in range(refine + 1):
        got = probability({key: (sc, cases[key[0]][1]) for key, sc in todo.items()}, seeds)
        for (k, s), (failed, n, tip, unstable) in got.items():
            points[k][s] = failed / n
            counts[k][s] = wilson_interval(failed, n)
            parts[k][s] = (tip / n, unstable / n)
        todo = {}
        for k, pts in points.items():
            ordered = sorted(pts.items())
            for (s0, p0), (s1, p1) in zip(ordered, ordered[1:]):
                if (p0 < 0.5) != (p1 < 0.5):  # the first crossing, refined once more
                    mid = float(np.sqrt(s0 * s1))
                    if mid not in pts:
                        todo[(k, mid)] = variant(cases[k][0], mid)
                    break
        if not todo:
            break
    out: dict = {}
    for (case, approach), pts in points.items():
        curve = [[float(s), float(p)] for s, p in sorted(pts.items())]
        s50, _ = _s50(curve)
        ci = counts[(case, approach)]
        below = [s for s in sorted(ci) if ci[s][1] < 0.5]
        above = [s for s in sorted(ci) if ci[s][0] > 0.5]
        s50_ci = None
        if s50 is not None:
            s50_ci = [max([s for s in below if s <= s50], default=None),
                      min([s for s in above if s >= s50], default=None)]
        split = parts[(case, approach)]
        out.setdefault(case, {})[approach] = {
            "curve": curve, "s50": s50, "s50_ci": s50_ci, "seeds": seeds,
            "p_tipover": [[float(s), split[s][0]] for s in sorted(split)],
            "p_unstable": [[float(s), split[s][1]] for s in sorted(split)]}
    return out


def stiffness_map(cases: dict, seeds: int, scales=(1.0, 2.0, 4.0, 8.0), stiffness=STIFFNESS,
                  zeta: float = 0.5) -> dict:
    """Compute P(failure: tip-over or unstable) per case and approach on the (contact stiffness, s) grid.

    Returns {case: {approach: {"stiffness": [...], "s": [...], "p": [[p per s] per stiffness]}}}.
    """
    cells = {(k, i, j): (scale_variant(sc, s, kk, zeta), ctrl) for k, (sc, ctrl) in cases.items()
             for i, kk in enumerate(stiffness) for j, s in enumerate(scales)}
    got = probability(cells, seeds)  # failures: tip-over or unstable
    out: dict = {}
    for (case, approach) in cases:
        p = [[got[((case, approach), i, j)][0] / seeds for j in range(len(scales))] for i in range(len(stiffness))]
        out.setdefault(case, {})[approach] = {"stiffness": [k if k == "rigid" else float(k) for k in stiffness],
                                              "s": [float(s) for s in scales], "p": p, "seeds": seeds}
    return out


def paper_table_region(smap: dict, paper: dict) -> list[dict]:
    """Return the (stiffness, s) points of the map where every cell of the paper's table holds."""
    first = next(iter(next(iter(smap.values())).values()))
    region = []
    for i, k in enumerate(first["stiffness"]):
        for j, s in enumerate(first["s"]):
            holds = all((smap[c][a]["p"][i][j] > 0.5) == paper[a][c] for c in smap for a in smap[c])
            if holds:
                region.append({"stiffness": k, "s": s})
    return region


def paper_table_blockers(smap: dict, paper: dict) -> dict:
    """Explain why the paper's table holds nowhere on the map.

    Returns the points with the fewest mismatched cells and those cells, each with its P(failure)
    there and the paper's outcome.
    """
    first = next(iter(next(iter(smap.values())).values()))
    points = []
    for i, k in enumerate(first["stiffness"]):
        for j, s in enumerate(first["s"]):
            wrong = [{"cell": f"{c}/{a}", "p_failure": smap[c][a]["p"][i][j],
                      "paper": "tips" if paper[a][c] else "holds"}
                     for c in smap for a in smap[c] if (smap[c][a]["p"][i][j] > 0.5) != paper[a][c]]
            points.append({"stiffness": k, "s": s, "mismatched": wrong})
    fewest = min(len(p["mismatched"]) for p in points)
    return {"fewest_mismatched": fewest, "closest_points": [p for p in points if len(p["mismatched"]) == fewest]}


#: The tick marks of the scale axes (the drawn range 0.2-25 shows static onsets beyond the grid).
SCALE_TICKS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
#: How each static boundary is drawn over the measured curves: (line style, marker, label).
THEORY_STYLE = {"quasi_static": ("--", None, "quasi-static (rolling contact, $\\delta_F$)"),
                "support": (None, "v", "support holds $f_x$ ($f_x h$ vs. $r_d$, $\\delta_F$)"),
                "force_angle": (None, "x", "force angle $\\alpha = 0$")}


def phase_figure(curves: dict, path, colors: dict, labels: dict, paper: dict, axial: dict | None = None,
                 theory: dict | None = None, stiffness_theory: dict | None = None, region=None) -> str:
    """Draw P(failure) against s per case, one curve per approach.

    The 1/2 line, the virtual experiment's point (s = 1) and each approach's s50; with ``axial``,
    a second row against the axial error's scale (the paper-level point, axial error about the
    push, at 4); with ``theory`` (:func:`symslide.studies.statics.theory_boundaries`) the static
    onsets over both; with
    ``stiffness_theory`` a last row: each approach's measured boundary (s50) in the (contact
    stiffness, s) plane from the curves' ``stiffness_map`` against its quasi-static onset, the
    points where the whole paper table holds (``region``) shaded.
    """
    import matplotlib.pyplot as plt

    from ..output import save_figure

    cases = list(curves)
    rows = [(curves, "uncertainty scale s (lateral, torque)", "lateral_torque")]
    rows += [(axial, "axial error scale", "axial")] if axial else []
    n_rows = len(rows) + (1 if stiffness_theory else 0)
    fig, grid = plt.subplots(n_rows, len(cases), figsize=(3.2 * len(cases), 3.0 * n_rows), squeeze=False)
    for r, (data, xlabel, axis) in enumerate(rows):
        _phase_row(grid[r], data, cases, colors, labels, paper, xlabel,
                   paper_point=PAPER_AXIAL_SCALE if r == 1 else None)
        if theory:
            _theory_marks(grid[r], theory, cases, colors, axis)
    if stiffness_theory:
        _stiffness_row(grid[-1], curves, stiffness_theory, cases, colors, region or [])
    handles, names = grid[0][0].get_legend_handles_labels()
    if theory:
        from matplotlib.lines import Line2D

        handles += [Line2D([], [], color="0.3", ls=ls or "none", marker=marker, lw=1.6) for ls, marker, _ in
                    THEORY_STYLE.values()]
        names += [label for _, _, label in THEORY_STYLE.values()]
    grid[0][0].legend(handles, names, fontsize=6, loc="upper left")
    fig.suptitle("Failure probability against the uncertainty's scale. Dashed black: the virtual experiment (1); "
                 "dash-dot: the paper's axial level; dotted: s50;\ncoloured dashes: quasi-static onsets; "
                 "triangles: the support holds f_x; crosses: force angle 0; last row: boundaries over the "
                 "contact stiffness", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return path.name


def _theory_marks(axes, theory: dict, cases, colors: dict, axis: str) -> None:
    """Draw the static onsets of each approach over one row of curves (clipped to the drawn range)."""
    for ax, case in zip(axes, cases):
        lo, hi = ax.get_xlim()
        for a, entry in theory[case].items():
            for name, (ls, marker, _) in THEORY_STYLE.items():
                onset = entry[axis][name]
                if onset["s"] is None or not lo <= onset["s"] <= hi:
                    continue
                if ls:
                    ax.axvline(onset["s"], color=colors[a], ls=ls, lw=1.6, alpha=0.7)
                else:
                    ax.plot([onset["s"]], [1.04], marker=marker, color=colors[a], ms=6, ls="none", clip_on=False)
        ax.set_xlim(lo, hi)


def _stiffness_row(axes, curves: dict, stiffness_theory: dict, cases, colors: dict, region: list) -> None:
    """Measured s50 (solid, from the stiffness map) and quasi-static onset (dashed) against stiffness."""
    for ax, case in zip(axes, cases):
        for j, (a, row) in enumerate(curves[case].items()):
            smap = row["stiffness_map"]
            x = np.arange(len(smap["stiffness"])) + 0.08 * (j - 1)  # side by side where they coincide
            s50 = [_s50([[s, p] for s, p in zip(smap["s"], ps)])[0] for ps in smap["p"]]
            ax.plot(x, [np.nan if v is None else v for v in s50], "o-", color=colors[a], ms=4)
            above = [i for i, (v, ps) in enumerate(zip(s50, smap["p"])) if v is None and ps[-1] < 0.5]
            ax.plot(x[above], [smap["s"][-1]] * len(above), "^", color=colors[a], ms=7, ls="none")
            below = [i for i, (v, ps) in enumerate(zip(s50, smap["p"])) if v is None and ps[0] >= 0.5]
            ax.plot(x[below], [smap["s"][0]] * len(below), "v", color=colors[a], ms=7, ls="none")
            static = [o["s"] for o in stiffness_theory[case][a]["onset"]]
            ax.plot(x, [np.nan if v is None else v for v in static], "--", color=colors[a], lw=1.6, alpha=0.7)
        stiff = list(curves[case][next(iter(curves[case]))]["stiffness_map"]["stiffness"])
        names = ["rigid" if k == "rigid" else f"{k:.0e}" for k in stiff]
        for point in region:
            ax.plot([stiff.index(point["stiffness"])], [point["s"]], "s", color="0.6", ms=12, alpha=0.4)
        ax.plot([stiff.index(1e3) if 1e3 in stiff else 0], [1.0], "k*", ms=9)
        ax.set_yscale("log")
        ax.set_ylim(0.2, 25)
        ax.set_yticks(SCALE_TICKS, [f"{t:g}" for t in SCALE_TICKS])
        ax.minorticks_off()
        ax.set_xticks(range(len(names)), names, fontsize=7)
        ax.set_xlabel("contact stiffness [N/m]")
        ax.set_title(f"({case}) s50 (solid; ^ v beyond the map) vs. statics (dashed)", fontsize=7)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("uncertainty scale s")


def _phase_row(axes, curves, cases, colors, labels, paper, xlabel, paper_point=None) -> None:
    for ax, case in zip(axes, cases):
        for a, row in curves[case].items():
            s, p = np.array(row["curve"]).T
            ax.plot(s, p, "o-", color=colors[a], ms=4, label=labels[a])
            if row["s50"] is not None:
                ax.axvline(row["s50"], color=colors[a], ls=":", lw=1)
        ax.axhline(0.5, color="0.5", lw=0.8)
        ax.axvline(1.0, color="k", lw=1, ls="--")
        ax.set_xscale("log")
        ax.set_xlim(0.2, 25)
        ax.set_xticks(SCALE_TICKS, [f"{t:g}" for t in SCALE_TICKS])
        ax.minorticks_off()
        if paper_point is not None:
            ax.axvline(paper_point, color="k", lw=1, ls="-.")
        tips = [labels[a] for a in curves[case] if paper[a][case]]
        ax.set_title(f"case ({case}); paper tips: " + (", ".join(tips) if tips else "none"), fontsize=8)
        ax.set_xlabel(xlabel)
        ax.set_ylim(-0.05, 1.1)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("P(tip-over or unstable)")
