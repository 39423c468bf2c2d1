"""Which physics decides each cell of the robustness phase diagram, and the paper's ordering claim.

The per-case verdict text too, all from the measured curves and the static boundaries.

A cell's measured onset is its s50 with the interval of :func:`symslide.studies.phase.phase_curves`
(open ends beyond the grid); its static onset the quasi-static boundary of
:mod:`symslide.studies.statics`. Statics decides a cell when the static onset lies inside the
measured interval widened by :data:`TOLERANCE`; otherwise dynamics does, "earlier" (the loop
fails before any sample violates the static balance: sampling, lag, contact stiffness) or
"later" (statics unloads a wheel at a smaller scale, but the body's inertia and the compliant
contact ride through the uncertainty's short peaks).
"""

from __future__ import annotations

import math

__all__ = ["TOLERANCE", "AXES", "measured_onset", "static_value", "decided_by", "decisions", "compare_onsets",
           "ordering", "case_verdicts", "explain_blockers", "stiffness_decisions"]

#: Factor between a measured and a static onset still read as "statics decides".
TOLERANCE = 1.5
#: The phase diagram's axes: key in the JSON -> (where the measured curve sits, label).
AXES = {"lateral_torque": ("", "uncertainty scale s (lateral, torque)"), "axial": ("axial", "axial error scale")}
APPROACH_NAMES = {"impedance": "impedance", "impedance_2rd": "impedance at 2 r_d", "normal_force": "normal-force"}


def measured_onset(row: dict) -> dict:
    """Return the measured onset of one curve.

    ``s50``, ``interval`` [lo, hi] (0 and inf at open ends) and ``open`` ("below": failing at the
    grid's smallest scale, "above": never failing on the grid).
    """
    curve = row["curve"]
    if row["s50"] is not None:
        lo, hi = row["s50_ci"] or [None, None]
        return {"s50": row["s50"], "interval": [lo if lo is not None else 0.0, hi if hi is not None else math.inf],
                "open": None}
    if all(p < 0.5 for _, p in curve):
        return {"s50": None, "interval": [curve[-1][0], math.inf], "open": "above"}
    if curve[0][1] >= 0.5:
        return {"s50": None, "interval": [0.0, curve[0][0]], "open": "below"}
    return {"s50": None, "interval": [0.0, math.inf], "open": None}


def static_value(onset: dict) -> float:
    """Return a static onset as a number: 0 when statics fails at any scale, inf when it never does."""
    if onset["s"] is not None:
        return float(onset["s"])
    return 0.0 if onset["open"] == "below" else math.inf


def _representative(m: dict) -> float:
    if m["s50"] is not None:
        return float(m["s50"])
    return math.inf if m["open"] == "above" else 0.0 if m["open"] == "below" else math.nan


def decided_by(measured: dict, static: dict) -> dict:
    """Decide statics or dynamics for one cell.

    The measured onset (:func:`measured_onset`) against the static one (``{"s", "open"}``);
    ``direction`` says whether the loop fails earlier or later than statics predicts.
    """
    lo, hi = measured["interval"]
    st = static_value(static)
    if lo / TOLERANCE <= st <= hi * TOLERANCE:
        return {"decided_by": "statics", "direction": None, "static_s": static["s"], "static_open": static["open"]}
    direction = "earlier" if st > hi * TOLERANCE else "later"
    return {"decided_by": "dynamics", "direction": direction, "static_s": static["s"], "static_open": static["open"]}


def _curve(phase_row: dict, axis: str) -> dict:
    key = AXES[axis][0]
    return phase_row[key] if key else phase_row


def decisions(phase: dict, theory: dict, boundary: str = "quasi_static") -> dict:
    """{case: {approach: {axis: measured onset and :func:`decided_by`}}} for both axes."""
    out: dict = {}
    for case, rows in phase.items():
        for approach, row in rows.items():
            for axis in AXES:
                m = measured_onset(_curve(row, axis))
                cell = {**m, **decided_by(m, theory[case][approach][axis][boundary])}
                out.setdefault(case, {}).setdefault(approach, {})[axis] = cell
    return out


def compare_onsets(first: dict, second: dict) -> dict:
    """Compare two measured onsets: does ``first`` lie above ``second``.

    ``above``: s50 against s50 (None when neither fails on the grid); ``separated``: the intervals
    do not overlap; ``tie``: the same onset (the same grid bracket).
    """
    if first["open"] == "above" and second["open"] == "above":
        return {"above": None, "separated": False, "tie": False}
    a, b = _representative(first), _representative(second)
    above = None if math.isnan(a) or math.isnan(b) else bool(a > b)
    return {"above": above, "separated": bool(first["interval"][0] >= second["interval"][1]),
            "tie": bool(a == b or (math.isfinite(a) and math.isfinite(b) and math.isclose(a, b, rel_tol=1e-9)))}


def _failure(case: str, other: str, axis: str, cells: dict, theory: dict, boundary: str) -> dict:
    """Explain why normal-force control's onset does not lie above ``other``'s.

    Statics when the static onsets already order them so, dynamics when statics puts normal-force
    control above.
    """
    nf_static = static_value(theory[case]["normal_force"][axis][boundary])
    other_static = static_value(theory[case][other][axis][boundary])
    nf = cells["normal_force"][axis]
    if nf_static <= other_static * TOLERANCE:
        physics, why = "statics", (f"the static onsets are {_fmt(nf_static)} (normal-force) against "
                                   f"{_fmt(other_static)} ({APPROACH_NAMES[other]}): the static balance itself "
                                   "gives normal-force control no margin on this axis")
    else:
        physics, why = "dynamics", (f"statics puts normal-force control above ({_fmt(nf_static)} against "
                                    f"{_fmt(other_static)}), but its loop fails {nf['direction'] or 'near'} "
                                    "statics: its onset is decided by the closed loop's dynamics")
    return {"cell": f"{case}/normal_force", "against": other, "physics": physics, "why": why}


def ordering(phase: dict, theory: dict, boundary: str = "quasi_static") -> dict:
    """Test the paper's central claim per case and axis.

    Normal-force control's onset above both impedance variants', with the s50 intervals; where it
    fails, the cell and the physics.
    """
    cells_all = decisions(phase, theory, boundary)
    out: dict = {}
    for case, cells in cells_all.items():
        entry: dict = {}
        for axis in AXES:
            nf = cells["normal_force"][axis]
            per = {a: {"s50": cells[a][axis]["s50"], "interval": cells[a][axis]["interval"],
                       "open": cells[a][axis]["open"]} for a in cells}
            against = {other: compare_onsets(nf, cells[other][axis]) for other in ("impedance", "impedance_2rd")}
            votes = [c["above"] for c in against.values()]
            holds = None if None in votes else all(votes)
            failures = [_failure(case, other, axis, cells, theory, boundary)
                        for other, c in against.items() if c["above"] is False]
            entry[axis] = {"onsets": per, "against": against, "holds": holds,
                           "separated": all(c["separated"] for c in against.values()), "failures": failures}
        entry["holds"] = entry["lateral_torque"]["holds"]
        out[case] = entry
    return out


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if value == math.inf:
        return "beyond the range"
    if value == 0.0:
        return "below the range"
    return f"{value:.3g}"


def _onset_text(cell: dict) -> str:
    if cell["s50"] is not None:
        lo, hi = cell["interval"]
        return f"{cell['s50']:.3g} [{_fmt(lo) if lo else '?'}, {_fmt(hi) if hi != math.inf else '?'}]"
    return {"above": f"> {cell['interval'][0]:g}", "below": f"< {cell['interval'][1]:g}"}.get(cell["open"], "n/a")


def _axis_text(case: str, axis: str, cells: dict, order: dict) -> str:
    names = list(cells)
    onsets = ", ".join(f"{_onset_text(cells[a][axis])} ({APPROACH_NAMES[a]})" for a in names)
    statics = ", ".join(_fmt(static_value({"s": cells[a][axis]["static_s"], "open": cells[a][axis]["static_open"]}))
                        for a in names)
    by = [f"{APPROACH_NAMES[a]}: {cells[a][axis]['decided_by']}"
          + (f" ({cells[a][axis]['direction']})" if cells[a][axis]["direction"] else "") for a in names]
    o = order[axis]
    claim = ("not resolved on the grid (no approach fails)" if o["holds"] is None else
             "holds" + (" with separated intervals" if o["separated"] else " (intervals overlap)") if o["holds"] else
             "fails: " + "; ".join(f"{'ties with' if o['against'][f['against']]['tie'] else 'against'} "
                                   f"{APPROACH_NAMES[f['against']]}, decided by {f['physics']}"
                                   for f in o["failures"]))
    return (f"Against the {AXES[axis][1]}: measured onsets s50 {onsets}; static (quasi-static) onsets {statics}; "
            f"decided by {', '.join(by)}. Normal-force control above both impedance variants: {claim}.")


def stiffness_decisions(row: dict) -> list[dict]:
    """Decide statics or dynamics at each contact stiffness of one cell's map.

    ``row["stiffness_map"]`` carries ``p`` per (stiffness, s) and ``static_onset`` per stiffness;
    the measured boundary at a stiffness is the 1/2 crossing of its row (an open end beyond the map).
    """
    from .phase import _s50

    smap = row["stiffness_map"]
    out = []
    for k, ps, static in zip(smap["stiffness"], smap["p"], smap["static_onset"]):
        curve = [[s, p] for s, p in zip(smap["s"], ps)]
        s50, bracket = _s50(curve)
        measured = measured_onset({"curve": curve, "s50": s50, "s50_ci": bracket})
        out.append({"stiffness": k, **measured, **decided_by(measured, static)})
    return out


def _stiffness_text(rows: dict) -> str:
    """Where on the stiffness map each approach fails earlier than statics (the loop's dynamics)."""
    parts = []
    for a, row in rows.items():
        early = [d["stiffness"] for d in stiffness_decisions(row) if d["direction"] == "earlier"]
        if early:
            where = ", ".join(k if k == "rigid" else f"{k:g} N/m" for k in early)
            parts.append(f"{APPROACH_NAMES[a]} at {where}")
    if not parts:
        return "Over the contact stiffness no approach fails before statics predicts."
    return ("Over the contact stiffness the closed loop fails before any sample violates the static balance "
            f"(dynamics: sampling, lag, contact stiffness) for {'; '.join(parts)}.")


def case_verdicts(phase: dict, theory: dict, order: dict, paper: dict, region: list) -> dict:
    """Write one short paragraph per case from the numbers.

    The identified level against the paper's table, both axes' onsets (measured and static), who
    decides, and the ordering claim.
    """
    cells_all = decisions(phase, theory)
    out = {}
    for case, cells in cells_all.items():
        at_one = []
        for a, row in phase[case].items():
            p = dict((s, q) for s, q in row["curve"]).get(1.0)
            tips = "tips over" if paper[a][case] else "holds"
            at_one.append(f"{APPROACH_NAMES[a]} {'n/a' if p is None else f'{p:.2f}'} (paper: {tips})")
        text = [f"Case ({case}). At the identified level P(failure) over {next(iter(phase[case].values()))['seeds']} "
                f"seeds: {', '.join(at_one)}."]
        text += [_axis_text(case, axis, cells, order[case]) for axis in AXES]
        text += [_stiffness_text(phase[case])] if all("stiffness_map" in r for r in phase[case].values()) else []
        text.append("The whole paper table holds " + (f"at {len(region)} point(s) of the stiffness map." if region
                                                      else "nowhere on the stiffness map."))
        out[case] = " ".join(text)
    return out


def explain_blockers(blockers: dict, stiffness_theory: dict) -> dict:
    """Add the physics to each mismatched cell of ``blockers``.

    ``blockers`` from :func:`symslide.studies.phase.paper_table_blockers`; per cell whether statics
    (the quasi-static onset at that stiffness) fails there too.

    Statics explains a mismatch when it agrees with the measured outcome (the static balance
    already decides the cell against the paper); dynamics when it does not.
    """
    out = {**blockers, "closest_points": []}
    for point in blockers["closest_points"]:
        cells = []
        for cell in point["mismatched"]:
            case, approach = cell["cell"].split("/")
            entry = stiffness_theory[case][approach]
            onset = entry["onset"][entry["stiffness"].index(point["stiffness"])]
            static_fails = point["s"] >= static_value(onset)
            measured_fails = cell["p_failure"] > 0.5
            cells.append({**cell, "static_fails": bool(static_fails),
                          "physics": "statics" if static_fails == measured_fails else "dynamics"})
        out["closest_points"].append({**point, "mismatched": cells})
    return out
