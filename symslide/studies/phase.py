"""The robustness table as a phase diagram: tip-over probability against the uncertainty scale and
the contact stiffness, per case and approach, on the compiled closed loop.

For each case (a)-(d) and approach (impedance at r_d and 2 r_d, normal-force control), P(tip-over)
over ``seeds`` seeds (the sensor-noise realization) on a log grid of the uncertainty scale s (the
identified lateral and torque uncertainty times s, the axial error as identified), the grid refined
by bisection in log s where P crosses 1/2; then a map over (contact stiffness, s). The paper's
table holds at a point when every approach the paper says tips over does so with P > 1/2 and
every other with P < 1/2.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SCALES", "STIFFNESS", "scale_variant", "probability", "phase_curves", "stiffness_map",
           "paper_table_region", "phase_figure"]

#: The log grid of the uncertainty scale before refinement.
SCALES = (0.5, 1.0, 2.0, 4.0, 8.0)
#: Contact stiffness of the map (N/m; "rigid": the rigid contact mode).
STIFFNESS = (1e3, 1e4, 1e5, "rigid")


def scale_variant(sc, s: float, stiffness=None, zeta: float = 0.5):
    """``sc`` with its uncertainty scaled by ``s`` on the lateral and torque axes (the axial error as
    identified) and, given, its contact stiffness (damping at the damping ratio ``zeta``)."""
    sc = sc.replace(uncertainty={"scale": [s, s, 1.0, s, s, s]})
    if stiffness == "rigid":
        return sc.replace(contact={"mode": "rigid"})
    if stiffness is not None:
        k = float(stiffness)
        n = sc.geometry.n_wheels
        sc = sc.replace(contact={"mode": "compliant", "stiffness": k,
                                 "damping": float(2.0 * zeta * np.sqrt(k * sc.vehicle.mass / n))})
    return sc


def probability(cells: dict, seeds: int) -> dict:
    """P(tip-over) per cell over ``seeds`` seeds: ``cells`` maps a key to (scenario, controller);
    returns key -> (tip-overs, runs). One batch of the compiled loop."""
    from ..loop import simulate_batch

    keys = list(cells)
    batch = [cells[k][0].replace(scenario={"seed": s}, controller={"name": cells[k][1]})
             for k in keys for s in range(seeds)]
    results = simulate_batch(batch)
    return {k: (sum(bool(r.summary["tipover"]) for r in results[i * seeds:(i + 1) * seeds]), seeds)
            for i, k in enumerate(keys)}


def _s50(curve: list[list[float]]) -> tuple[float | None, list[float] | None]:
    """The scale where P crosses 1/2 (linear in log s between the bracketing points) and the bracket."""
    for (s0, p0), (s1, p1) in zip(curve, curve[1:]):
        if p0 < 0.5 <= p1:
            w = (0.5 - p0) / (p1 - p0)
            return float(np.exp((1 - w) * np.log(s0) + w * np.log(s1))), [s0, s1]
    return None, None


def phase_curves(cases: dict, seeds: int, refine: int = 3) -> dict:
    """P(tip-over) against the uncertainty scale per case and approach.

    ``cases`` maps (case, approach) to (scenario, controller). Returns, per case and approach,
    ``curve`` ([[s, p], ...] ascending in s), ``s50`` (the 1/2 crossing, linear in log s
    between the bracketing grid points after ``refine`` bisections; None when the grid never
    brackets it) and ``s50_ci``: from the largest grid s whose 95 % Wilson interval of P lies
    below 1/2 to the smallest whose interval lies above (None at an open end)."""
    from ..campaign import wilson_interval

    points = {k: {} for k in cases}
    counts = {k: {} for k in cases}
    todo = {(k, s): scale_variant(sc, s) for k, (sc, _) in cases.items() for s in SCALES}
    for _ in range(refine + 1):
        got = probability({key: (sc, cases[key[0]][1]) for key, sc in todo.items()}, seeds)
        for (k, s), (tip, n) in got.items():
            points[k][s] = tip / n
            counts[k][s] = wilson_interval(tip, n)
        todo = {}
        for k, pts in points.items():
            curve = sorted(pts.items())
            for (s0, p0), (s1, p1) in zip(curve, curve[1:]):
                if (p0 < 0.5) != (p1 < 0.5):  # the first crossing, refined once more
                    mid = float(np.sqrt(s0 * s1))
                    if mid not in pts:
                        todo[(k, mid)] = scale_variant(cases[k][0], mid)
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
        out.setdefault(case, {})[approach] = {"curve": curve, "s50": s50, "s50_ci": s50_ci, "seeds": seeds}
    return out


def stiffness_map(cases: dict, seeds: int, scales=(1.0, 2.0, 4.0, 8.0), stiffness=STIFFNESS,
                  zeta: float = 0.5) -> dict:
    """P(tip-over) per case and approach on the (contact stiffness, s) grid:
    {case: {approach: {"stiffness": [...], "s": [...], "p": [[p per s] per stiffness]}}}."""
    cells = {(k, i, j): (scale_variant(sc, s, kk, zeta), ctrl) for k, (sc, ctrl) in cases.items()
             for i, kk in enumerate(stiffness) for j, s in enumerate(scales)}
    got = probability(cells, seeds)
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


def phase_figure(curves: dict, path, colors: dict, labels: dict, paper: dict) -> str:
    """P(tip-over) against s per case, one curve per approach; the 1/2 line, the virtual
    experiment's point (s = 1) and each approach's s50."""
    import matplotlib.pyplot as plt

    from ..output import save_figure

    cases = list(curves)
    fig, axes = plt.subplots(1, len(cases), figsize=(3.2 * len(cases), 3.2), sharey=True)
    for ax, case in zip(np.atleast_1d(axes), cases):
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
        tips = [labels[a] for a in curves[case] if paper[a][case]]
        ax.set_title(f"case ({case}); paper tips: " + (", ".join(tips) if tips else "none"), fontsize=8)
        ax.set_xlabel("uncertainty scale s")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("P(tip-over)")
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Tip-over probability against the uncertainty scale (dashed: the virtual experiment, s = 1; "
                 "dotted: s50)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return path.name
