"""The robustness table as a phase diagram: failure probability against the uncertainty scale and
the contact stiffness, per case and approach, on the compiled closed loop.

For each case (a)-(d) and approach (impedance at r_d and 2 r_d, normal-force control), P(failure)
(a tip-over after full contact, or an unstable run: never in full contact, detached or tilted past
45 deg; the paper's table counts both) over ``seeds`` seeds (the sensor-noise realization) on a log grid of the uncertainty scale s (the
identified lateral and torque uncertainty times s, the axial error as identified), the grid refined
by bisection in log s where P crosses 1/2; then a map over (contact stiffness, s). The paper's
table holds at a point when every approach the paper says tips over does so with P > 1/2 and
every other with P < 1/2.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SCALES", "AXIAL_SCALES", "STIFFNESS", "scale_variant", "stiffness_variant", "axial_variant", "seed_runs", "probability",
           "phase_curves",
           "stiffness_map",
           "paper_table_region", "phase_figure"]

#: The log grid of the uncertainty scale before refinement.
SCALES = (0.5, 1.0, 2.0, 4.0, 8.0)
#: The axial error's scales: the virtual experiment's axial error is about a quarter of the push,
#: the paper's about all of it (x4).
AXIAL_SCALES = (0.5, 1.0, 2.0, 4.0, 8.0)
#: Contact stiffness of the map (N/m; "rigid": the rigid contact mode).
STIFFNESS = (1e3, 1e4, 1e5, "rigid")


def stiffness_variant(sc, stiffness, zeta: float):
    """``sc`` with compliant contact of ``stiffness`` (N/m; damping at the damping ratio ``zeta``
    for its share of the vehicle's mass per wheel), or ``"rigid"``: the rigid contact mode.
    """
    if stiffness == "rigid":
        return sc.replace(contact={"mode": "rigid"})
    k = float(stiffness)
    n = sc.geometry.n_wheels
    return sc.replace(contact={"mode": "compliant", "stiffness": k,
                               "damping": float(2.0 * zeta * np.sqrt(k * sc.vehicle.mass / n))})


def scale_variant(sc, s: float, stiffness=None, zeta: float = 0.5):
    """``sc`` with its uncertainty scaled by ``s`` on the lateral and torque axes (the axial error as
    identified) and, given, its contact stiffness (:func:`stiffness_variant`).
    """
    sc = sc.replace(uncertainty={"scale": [s, s, 1.0, s, s, s]})
    return sc if stiffness is None else stiffness_variant(sc, stiffness, zeta)


def seed_runs(cells: dict, seeds: int, progress: bool = False) -> dict:
    """The summaries of each cell's runs over seeds 0 .. seeds - 1 (the sensor-noise realization):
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
    """Failures per cell over ``seeds`` seeds (:func:`seed_runs`): key -> (failed, runs,
    tip-overs, unstable), failed = tipped over or unstable (a run that never reaches full contact,
    leaves the surface or tilts past 45 deg counts as unstable).
    """
    out = {}
    for k, rows in seed_runs(cells, seeds).items():
        tip = sum(bool(r["tipover"]) for r in rows)
        unstable = sum(bool(r["unstable"]) for r in rows)
        failed = sum(bool(r["tipover"] or r["unstable"]) for r in rows)
        out[k] = (failed, seeds, tip, unstable)
    return out


def _s50(curve: list[list[float]]) -> tuple[float | None, list[float] | None]:
    """The scale where P crosses 1/2 (linear in log s between the bracketing points) and the bracket."""
    for (s0, p0), (s1, p1) in zip(curve, curve[1:]):
        if p0 < 0.5 <= p1:
            w = (0.5 - p0) / (p1 - p0)
            return float(np.exp((1 - w) * np.log(s0) + w * np.log(s1))), [s0, s1]
    return None, None


def axial_variant(sc, s: float):
    """``sc`` with the identified axial force error (f_z of the uncertainty) times ``s``, the
    lateral and torque axes as identified.
    """
    return sc.replace(uncertainty={"scale": [1.0, 1.0, s, 1.0, 1.0, 1.0]})


def phase_curves(cases: dict, seeds: int, refine: int = 3, variant=scale_variant, scales=SCALES) -> dict:
    """P(failure: tip-over or unstable) against a scale of the uncertainty per case and approach (``variant(sc, s)``:
    :func:`scale_variant`, the lateral and torque axes, or :func:`axial_variant`; ``scales`` the
    grid before refinement).

    ``cases`` maps (case, approach) to (scenario, controller). Returns, per case and approach,
    ``curve`` ([[s, p], ...] ascending in s), ``s50`` (the 1/2 crossing, linear in log s
    between the bracketing grid points after ``refine`` bisections; None when the grid never
    brackets it) and ``s50_ci``: from the largest grid s whose 95 % Wilson interval of P lies
    below 1/2 to the smallest whose interval lies above (None at an open end).
    """
    from ..campaign import wilson_interval

    points = {k: {} for k in cases}
    counts = {k: {} for k in cases}
    parts = {k: {} for k in cases}
    todo = {(k, s): variant(sc, s) for k, (sc, _) in cases.items() for s in scales}
    for _ in range(refine + 1):
        got = probability({key: (sc, cases[key[0]][1]) for key, sc in todo.items()}, seeds)
        for (k, s), (failed, n, tip, unstable) in got.items():
            points[k][s] = failed / n
            counts[k][s] = wilson_interval(failed, n)
            parts[k][s] = (tip / n, unstable / n)
        todo = {}
        for k, pts in points.items():
            curve = sorted(pts.items())
            for (s0, p0), (s1, p1) in zip(curve, curve[1:]):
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
    """P(failure: tip-over or unstable) per case and approach on the (contact stiffness, s) grid:
    {case: {approach: {"stiffness": [...], "s": [...], "p": [[p per s] per stiffness]}}}.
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
    """The (stiffness, s) points of the map where every cell of the paper's table holds."""
    first = next(iter(next(iter(smap.values())).values()))
    region = []
    for i, k in enumerate(first["stiffness"]):
        for j, s in enumerate(first["s"]):
            holds = all((smap[c][a]["p"][i][j] > 0.5) == paper[a][c] for c in smap for a in smap[c])
            if holds:
                region.append({"stiffness": k, "s": s})
    return region


def phase_figure(curves: dict, path, colors: dict, labels: dict, paper: dict, axial: dict | None = None) -> str:
    """P(failure) against s per case, one curve per approach; the 1/2 line, the virtual
    experiment's point (s = 1) and each approach's s50; with ``axial``, a second row against the
    axial error's scale (the paper-level point, axial error about the push, at 4).
    """
    import matplotlib.pyplot as plt

    from ..output import save_figure

    cases = list(curves)
    rows = [(curves, "uncertainty scale s (lateral, torque)")] + ([(axial, "axial error scale")] if axial else [])
    fig, grid = plt.subplots(len(rows), len(cases), figsize=(3.2 * len(cases), 3.0 * len(rows)), sharey=True,
                             squeeze=False)
    for r, (data, xlabel) in enumerate(rows):
        _phase_row(grid[r], data, cases, colors, labels, paper, xlabel, paper_point=4.0 if r == 1 else None)
    grid[0][0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Failure probability against the uncertainty's scale (dashed: the virtual experiment, 1; "
                 "dash-dot: the paper's axial level; dotted: s50)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return path.name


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
        ax.set_xticks([0.5, 1, 2, 4, 8], ["0.5", "1", "2", "4", "8"])
        ax.minorticks_off()
        if paper_point is not None:
            ax.axvline(paper_point, color="k", lw=1, ls="-.")
        tips = [labels[a] for a in curves[case] if paper[a][case]]
        ax.set_title(f"case ({case}); paper tips: " + (", ".join(tips) if tips else "none"), fontsize=8)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("P(tip-over or unstable)")
