"""Why a dynamics candidate is not named: its fit, its cost profile and a verdict.

The greedy selection (:mod:`~symslide.discrepancy.workflow`) names an effect only when the
held-out windows confirm it. For the dynamics effects (``actuator_lag``, ``actuator_delay``,
``pressure_delay``: :data:`DYNAMICS`) "not named" can mean two different things that a reader of
the report must be able to tell apart:

- the data *cannot tell* the effect apart: the cost is flat in the parameter within the noise
  (the information criterion's penalty), its interval contains the nominal value;
- the data *contradict* it: the fit windows want a value (a lag of 80 ms, say), but the same
  value makes the held-out windows worse by more than the significance margin;
- the held-out windows *cannot confirm* it: the fit windows want a value, the held-out cost
  moves within the margin either way (an effect seen only where the load changes, with few
  such moments held out).

After the final model is fitted, each dynamics candidate of the search that was not named is
fitted once more *on the selected model* (the named effects and the fitted nuisance folded in,
the candidate's parameter alone free: what changes is the candidate's own doing; Gauss-Newton
from the best point of the profile below) and scored on the held-out windows at the scale of
``held_out_cost_``; and the cost is profiled along the parameter (a coarse grid, every other
knob at the selected model's value: one batched prediction). The candidate's fits in the
selection rounds (joint with the nuisance, each against its round's model) are listed too. The record
(:class:`Identifiability`) carries the fitted value with its 95 % interval, the training and
held-out cost changes against the selected model, delta BIC, the held-out noise-normalized
channel drop, the profile, the candidate's fits in the selection rounds, and a one-line verdict
(:data:`VERDICTS`). Named dynamics effects get a record too (verdict ``named``, with the
held-out change of the round that selected them).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .effects import CandidateEffect
from .fit import Objective, gauss_newton
from .results import Effect, _columns, _number
from .selection import Workspace

__all__ = ["DYNAMICS", "VERDICTS", "Identifiability", "Thresholds", "identify", "verdict", "identifiability_lines"]

#: The dynamics effects whose identifiability is always reported (when in the search).
DYNAMICS = ("actuator_lag", "actuator_delay", "pressure_delay")

#: Verdict keys and what they mean.
VERDICTS = {
    "named": "named: the held-out windows confirm it",
    "contradicted": ("contradicted by held-out data: the fit windows want it, the held-out cost rises by more "
                     "than the significance margin"),
    "not_identifiable": "not identifiable: cost flat within noise",
    "not_supported": "not supported: the data put it at its nominal value (the cost rises away from it)",
    "at_bound": "fitted on a bound of its range: no interior optimum",
    "unconfirmed": "not confirmed: the held-out cost changes within the significance margin either way",
    "below_noise": "not confirmed: the held-out improvement is below the noise floors",
    "not_selected": "passes against the selected model but was not named",
}


@dataclass
class Identifiability:
    """What the data say about one dynamics candidate, against the selected model.

    Attributes
    ----------
    name, verdict, why : str
        The effect, the verdict's key (:data:`VERDICTS`) and a one-line reason with the numbers.
    parameters, ci, units, nominal : dict
        Parameter -> fitted value (on the selected model), 95 % interval, unit, nominal value.
    held_out_change, training_change : float or None
        Relative cost change against the selected model, (candidate - selected) / selected:
        positive is worse (held out at the scale of ``held_out_cost_``).
    delta_bic : float or None
        Training cost change plus the parameter penalty (negative: the fit windows support it).
    channel_drop : float or None
        Drop of the held-out mean (residual / floor)^2 summed over the channels.
    profile : dict
        {parameter, values, training_change, held_out_change}: the costs along the parameter,
        every other knob at the selected model's value (absolute changes in cost units), and
        where each is lowest (``training_best``, ``held_out_best`` with its relative change
        ``held_out_best_change``): a lag the fit windows want at 80 ms while the held-out
        windows are best at 20 ms says the two parts of the log disagree on its value.
    rounds : list of dict
        {round, values, held_out_change, fully_fitted}: the candidate's fits in the selection
        rounds (each against that round's model).
    reference : str
        What the changes are measured against.
    """

    name: str
    verdict: str
    why: str
    parameters: dict[str, float]
    ci: dict[str, list]
    units: dict[str, str]
    nominal: dict[str, float]
    held_out_change: float | None
    training_change: float | None
    delta_bic: float | None
    channel_drop: float | None
    profile: dict[str, Any] = field(default_factory=dict)
    rounds: list[dict] = field(default_factory=list)
    reference: str = "the selected model, the parameter fitted alone"

    def to_dict(self) -> dict[str, Any]:
        """Return the record as the CLI's JSON writes it (``identifiability`` entries)."""
        return {"name": self.name, "verdict": self.verdict, "why": self.why, "parameters": self.parameters,
                "ci": self.ci, "units": self.units, "nominal": self.nominal,
                "held_out_change": self.held_out_change, "training_change": self.training_change,
                "delta_bic": self.delta_bic, "channel_drop": self.channel_drop, "profile": self.profile,
                "rounds": self.rounds, "reference": self.reference}


@dataclass
class Thresholds:
    """The estimator's tests, as the verdicts apply them."""

    min_improvement: float
    min_channel_drop: float
    max_iterations: int
    channel_drop: Callable[[tuple, tuple], dict[str, float]]


def _rounds(tried: list[dict], name: str) -> list[dict]:
    return [{"round": c["round"], "values": c["values"], "held_out_change": -float(c["relative_improvement"]),
             "fully_fitted": bool(c["fully_fitted"])} for c in tried if c["name"] == name]


def _profile_values(e: CandidateEffect, nominal: float) -> np.ndarray:
    p = e.parameters[0]
    grid = np.geomspace(max(p.upper / 64, 1e-4), p.upper, 7)
    return np.unique(np.clip(np.concatenate([[nominal], grid]), p.lower, p.upper))


def _percent(x: float) -> str:
    return f"{100 * x:+.1f} %"


def _resolvable(profile: dict, nominal: float, penalty: float) -> float | None:
    """Return the smallest distance from nominal where the profile's training cost rises by > ``penalty``.

    None: flat within noise over the whole profile.
    """
    off = [abs(v - nominal) for v, c in zip(profile["values"], profile["training_change"]) if c > penalty]
    return min(off) if off else None


def verdict(rec: Identifiability, e: CandidateEffect, at_bound: dict, dead: list, penalty: float,
             th: Thresholds) -> tuple[str, str]:
    """Return (verdict key, one-line reason) for a fitted, not named candidate."""
    p = e.parameters[0].name
    key = f"{e.name}.{p}"
    v, (lo, hi), nom = rec.parameters[p], rec.ci[p], rec.nominal[p]
    unit = rec.units[p]
    val = f"{p} = {_number(v)} {unit} [{_number(lo)}, {_number(hi)}]"
    held, dbic, drop = rec.held_out_change or 0.0, rec.delta_bic or 0.0, rec.channel_drop or 0.0
    costs = f"held-out cost {_percent(held)}, delta BIC {dbic:+.3g}"
    if key in at_bound and np.isclose(v, nom, rtol=1e-6, atol=1e-12):
        return "not_supported", f"{val}: the fit ends on the nominal value, a bound of its range ({costs})"
    if key in at_bound:
        return "at_bound", f"{val}: the fit runs into a bound of its range, no interior optimum ({costs})"
    if dbic >= 0 or lo <= nom <= hi or key in dead:
        grid = rec.profile["values"]
        res = _resolvable(rec.profile, nom, penalty)
        if res is None:
            return "not_identifiable", (f"{val}: the training cost is flat within noise (rises by less than the "
                                        f"penalty {penalty:.3g}) from {_number(min(grid))} to {_number(max(grid))} "
                                        f"{unit}; {costs}")
        why = ("the interval contains it" if lo <= nom <= hi else
               f"delta BIC {dbic:+.3g} >= 0" if dbic >= 0 else "the parameter moves the cost by < 1 noise unit")
        return "not_supported", (f"{val}: the data put it at its nominal value {_number(nom)} ({why}; the training "
                                 f"cost rises by more than the penalty {penalty:.3g} from {_number(res)} {unit} "
                                 f"off); {costs}")
    if held >= th.min_improvement:
        hb, hc = rec.profile.get("held_out_best"), rec.profile.get("held_out_best_change", 0.0)
        along = ("" if hb is None or hc >= 0 or np.isclose(hb, nom) else
                 f"; along the profile (nuisance held) the held-out cost is lowest at {p} = {_number(hb)} {unit} "
                 f"({_percent(hc)}): the fit and held-out windows disagree on its value")
        return "contradicted", (f"{val}: the fit windows support it (delta BIC {dbic:+.3g}) but the held-out cost "
                                f"rises {_percent(held)} against the selected model{along}")
    if -held < th.min_improvement:
        # The held-out windows barely move: they carry too little of what the fit windows see (a
        # pressure delay shows only where the load changes), which is not a contradiction.
        return "unconfirmed", (f"{val}: the fit windows support it (delta BIC {dbic:+.3g}); the held-out cost "
                               f"changes {_percent(held)}, within the significance margin "
                               f"{th.min_improvement:g} either way")
    if drop < th.min_channel_drop:
        return "below_noise", (f"{val}: {costs}, but the held-out channel drop {drop:.3g} < "
                               f"{th.min_channel_drop:g} noise units")
    return "not_selected", (f"{val}: {costs}, channel drop {drop:.3g}: it passes against the selected model "
                            "but was not named (confounded, or the rounds stopped)")


def _fit_one(ws: Workspace, K: np.ndarray, e: CandidateEffect, o_ref: Objective, ref: dict,
             tried: list[dict], th: Thresholds) -> Identifiability:
    """Profile and fit one (single-parameter) candidate on the selected model; give its verdict."""
    pr = ws.problem
    p = e.parameters[0]
    nom = pr.nominal(p)
    idx = ws.train.knobs.index(p.knob)
    grid = _profile_values(e, float(K[idx]))
    KK = np.repeat(K[None], len(grid), axis=0)
    KK[:, idx] = [ws.knob_for(e, p, g) for g in grid]
    d_train = ws.o_train.cost(KK) - ref["train"]
    d_held = o_ref.cost(KK) - ref["held"]
    best = int(np.argmin(d_held))
    profile = {"parameter": p.name, "values": grid.tolist(), "training_change": d_train.tolist(),
               "held_out_change": d_held.tolist(), "held_out_best": float(grid[best]),
               "held_out_best_change": float(d_held[best]) / max(ref["held"], 1e-300),
               "training_best": float(grid[int(np.argmin(d_train))])}
    K0 = K.copy()
    K0[idx] = KK[int(np.argmin(d_train)), idx]
    if np.isclose(K0[idx], p.lower):
        K0[idx] = ws.knob_for(e, p, float(grid[grid > p.lower][0]))  # off the bound: central differences
    # The parameter alone, every other knob (the nuisance too) at the selected model's value: the
    # change is the candidate's own (the rounds' fits, joint with the nuisance, are in ``rounds``).
    fr = gauss_newton(ws.o_train, K0, [(e, p)], th.max_iterations)
    Kc = K.copy()
    for k, val in fr.knobs.items():
        Kc[ws.train.knobs.index(k)] = val
    values, ci = ws.reported(fr, [e], Kc)
    held = float(o_ref.cost(Kc[None])[0])
    penalty = float(np.log(pr.n_effective))
    drop = th.channel_drop(ref["ms"], o_ref.window_ms(Kc[None])[0])
    rec = Identifiability(
        name=e.name, verdict="", why="", parameters=values[e.name], ci=ci[e.name], units=e.units,
        nominal={p.name: nom}, held_out_change=(held - ref["held"]) / max(ref["held"], 1e-300),
        training_change=(float(fr.cost) - ref["train"]) / max(ref["train"], 1e-300),
        delta_bic=float(fr.cost) + penalty - ref["train"], channel_drop=float(sum(drop.values())),
        profile=profile, rounds=_rounds(tried, e.name))
    rec.verdict, rec.why = verdict(rec, e, fr.at_bound, fr.dead, penalty, th)
    return rec


def _named(effect: Effect, tried: list[dict]) -> Identifiability:
    sel = [c for c in tried if c["name"] == effect.name and c["selected"]]
    held = -float(sel[-1]["relative_improvement"]) if sel else None
    vals = "; ".join(f"{p} = {_number(v)} {effect.units[p]} [{_number(effect.ci[p][0])}, {_number(effect.ci[p][1])}]"
                     for p, v in effect.parameters.items())
    return Identifiability(
        name=effect.name, verdict="named",
        why=f"{vals}: named" + ("" if held is None else
                                f" (held-out cost {_percent(held)} in the round that selected it)"),
        parameters=dict(effect.parameters), ci=dict(effect.ci), units=dict(effect.units),
        nominal=dict(effect.nominal), held_out_change=held, training_change=None, delta_bic=None,
        channel_drop=None, rounds=_rounds(tried, effect.name), reference="its round's model")


def identify(ws: Workspace, K: np.ndarray, tau: float | None, named: list[Effect], tried: list[dict],
             th: Thresholds) -> list[Identifiability]:
    """Return the identifiability record of every dynamics candidate of the search.

    ``ws`` holds the predictors the selected model's knob vector ``K`` belongs to; ``tau`` is the
    held-out scale of ``held_out_cost_``; ``tried`` the selection rounds' candidate records.
    """
    pool = {e.name: e for e in ws.problem.pool}
    by_name = {e.name: e for e in named}
    o_ref = Objective(ws.test, ws.problem.floors, tau)
    ref = {"train": ws.training_cost(K), "held": float(o_ref.cost(K[None])[0]), "ms": o_ref.window_ms(K[None])[0]}
    out = []
    for name in DYNAMICS:
        if name in by_name:
            out.append(_named(by_name[name], tried))
        elif name in pool and len(pool[name].parameters) == 1:
            out.append(_fit_one(ws, K, pool[name], o_ref, ref, tried, th))
    return out


def identifiability_lines(records: list[Identifiability]) -> list[str]:
    """Return the summary's lines: a table of the records and each one's reason."""
    if not records:
        return []
    rows = [["effect", "parameter", "value", "95 % CI", "held-out change", "verdict"]]
    for r in records:
        for p, v in r.parameters.items():
            lo, hi = r.ci[p]
            rows.append([r.name, p, _number(v), f"[{_number(lo)}, {_number(hi)}]",
                         "-" if r.held_out_change is None else _percent(r.held_out_change), r.verdict])
    lines = ["", "Identifiability of the dynamics candidates (each refitted alone on the selected model; held-out "
                 "change against it, + is worse):"]
    lines += _columns(rows)
    lines += [f"  {r.name}: {r.why}" for r in records]
    return lines
