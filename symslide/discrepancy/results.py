"""What a fitted :class:`~symslide.discrepancy.Discrepancy` reports, as typed records.

:class:`Effect` is one fitted effect (named, or a nuisance estimate) with its confidence
intervals, pinning and identifiability; :class:`UnexplainedChannel` is a channel whose held-out
gap stays above the threshold, with the regions where it lives. Each has ``to_dict()``, the
JSON shape of ``symslide discrepancy --json``. :func:`summary_text` is the readable table of
``Discrepancy.summary()``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from .effects import CandidateEffect
from .fit import FitResult
from .selection import nominal_value

if TYPE_CHECKING:
    from .workflow import Discrepancy

__all__ = ["Effect", "UnexplainedChannel", "effect_results", "summary_text"]


@dataclass
class Effect:
    """A fitted effect: its parameter values in reported units, their CIs, and the diagnostics.

    Attributes
    ----------
    name : str
        The library's effect name (``pressure_gain``, ``com_offset``, ...).
    parameters, units, nominal : dict
        Parameter -> fitted value, SI unit, and the original model's value.
    ci : dict
        Parameter -> [lower, upper] 95 % interval ([None, None] when pinned on a bound).
    pinned : list of str
        Parameters pinned to their nominal value (the CI contained it, or the fit ran into a bound).
    pinned_at_bound : dict
        Parameter -> the bound value its fit ran into (pinned to nominal since).
    at_bound : dict
        Free parameters that end on a bound of their range (nuisance: reported, not pinned).
    identifiability : dict
        ``dead`` and ``correlated`` parameters and the scaled Jacobian's singular values.
    fit : dict
        The joint fit's ``cost``, ``cost_start``, ``iterations`` and ``message``.
    confounded_with : list of str or None
        Library effects the held-out data cannot tell from this one (named effects only; None
        for a nuisance estimate, whose JSON has no such key).
    """

    name: str
    parameters: dict[str, float]
    units: dict[str, str]
    ci: dict[str, list]
    nominal: dict[str, float]
    pinned: list[str]
    pinned_at_bound: dict[str, float]
    at_bound: dict[str, float]
    identifiability: dict[str, Any]
    fit: dict[str, Any]
    confounded_with: list[str] | None = None

    def to_dict(self) -> dict[str, Any]:
        """Return the effect as the CLI's JSON writes it (``effects`` and ``nuisance`` entries)."""
        out = {"name": self.name, "parameters": self.parameters, "units": self.units, "ci": self.ci,
               "nominal": self.nominal, "pinned": self.pinned, "pinned_at_bound": self.pinned_at_bound,
               "at_bound": self.at_bound, "identifiability": self.identifiability, "fit": self.fit}
        if self.confounded_with is not None:
            out["confounded_with"] = self.confounded_with
        return out


@dataclass
class UnexplainedChannel:
    """A channel whose held-out gap stays above ``z_unexplained`` times its noise floor.

    ``ratio`` is the (window-weighted) gap / noise floor, ``gap`` the plain RMS gap in ``unit``,
    ``regions`` the (at most three) regions of the log where the gap is significant.
    """

    channel: str
    ratio: float
    gap: float
    unit: str
    regions: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """Return the channel as the CLI's JSON writes it (``unexplained`` entries: the fields, in order)."""
        return {**asdict(self), "regions": list(self.regions)}


def effect_results(effects: list[CandidateEffect], values: dict, ci: dict, fit: FitResult,
                   nominal_knobs: dict[str, float], pinned: dict | None = None) -> list[Effect]:
    """Build the :class:`Effect` records of ``effects`` from one fit.

    Parameters
    ----------
    effects : list of CandidateEffect
        The library effects to report.
    values, ci : dict
        Effect -> {parameter: reported value} and {parameter: [lo, hi]}.
    fit : FitResult
        The fit they come from (diagnostics, bounds).
    nominal_knobs : dict
        The original model's knob values (the nominal of each parameter, :func:`nominal_value`).
    pinned : dict, optional
        ``"effect.param"`` -> CI when pinned, for the parameters pinned to nominal.
    """
    pinned = pinned or {}
    out = []
    for e in effects:
        keys = [f"{e.name}.{p.name}" for p in e.parameters]
        out.append(Effect(
            name=e.name, parameters=dict(values[e.name]), units=e.units,
            ci={p.name: list(ci.get(e.name, {}).get(p.name, [None, None])) for p in e.parameters},
            nominal={p.name: nominal_value(nominal_knobs, p) for p in e.parameters},
            pinned=[p.name for p in e.parameters if f"{e.name}.{p.name}" in pinned],
            pinned_at_bound={p.name: v for k, v in fit.pinned_at_bound.items()
                             for p in e.parameters if k == f"{e.name}.{p.name}"},
            at_bound={p.name: values[e.name][p.name] for p in e.parameters if f"{e.name}.{p.name}" in fit.at_bound},
            identifiability={"dead": [k for k in fit.dead if k in keys],
                             "correlated": [c for c in fit.correlated if c[0] in keys or c[1] in keys],
                             "singular_values": fit.singular_values},
            fit={"cost": fit.cost, "cost_start": fit.cost_start, "iterations": fit.iterations,
                 "message": fit.message}))
    return out


def _number(v: Any) -> str:
    return "-" if v is None else f"{v:.4g}"


def _columns(rows: list[list[str]], indent: str = "  ") -> list[str]:
    """Rows of cells as lines of left-aligned columns (the first row is the header)."""
    widths = [max(len(r[j]) for r in rows) for j in range(len(rows[0]))]
    return [indent + "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]


def _effect_rows(effects: list[Effect]) -> list[list[str]]:
    rows = [["effect", "parameter", "value", "95 % CI", "nominal", "unit", "note"]]
    for e in effects:
        for p, v in e.parameters.items():
            lo, hi = e.ci[p]
            note = ("pinned (ran into a bound)" if p in e.pinned_at_bound else
                    "pinned (CI contains nominal)" if p in e.pinned else
                    "on a bound" if p in e.at_bound else "")
            if e.confounded_with:
                note = (note + "; " if note else "") + "confounded with " + ", ".join(e.confounded_with)
            rows.append([e.name, p, _number(v), f"[{_number(lo)}, {_number(hi)}]", _number(e.nominal[p]),
                         e.units[p], note])
    return rows


def _gap_rows(d: Discrepancy) -> list[list[str]]:
    rows = [["channel", "unit", "RMS before", "RMS after", "gap/floor before", "gap/floor after", "shrink"]]
    before, after = d.localization_before_["overall"], d.localization_after_["overall"]
    for c, b in d.gap_before_.items():
        a = d.gap_after_[c]
        rows.append([c, d.units_[c], _number(b), _number(a), _number(before[c]), _number(after[c]),
                     f"{100 * (1 - a / max(b, 1e-300)):.0f} %"])
    return rows


def summary_text(d: Discrepancy) -> str:
    """Return the readable summary of a fitted estimator (named effects, gaps, what is left)."""
    from .identifiability import identifiability_lines  # it builds on this module's records

    w = d.windows_
    cost = d.held_out_cost_
    lines = [f"Discrepancy of {d.log_.path or 'a log'}: {len(w['fit'])} fit and {len(w['held_out'])} held-out "
             f"windows of {d.horizon} samples ({w['split_by']} split), {d.seconds_:.1f} s",
             f"held-out cost: {cost['nominal']:.6g} (null model) -> {cost['augmented']:.6g} (augmented)", ""]
    lines.append(f"Named effects ({len(d.effects_)}):")
    lines += _columns(_effect_rows(d.effects_)) if d.effects_ else ["  none: nothing in the library lowers the "
                                                                    "held-out gap significantly"]
    est = d.config_in_.surface_estimate
    if est:
        lines += ["", f"Surface estimated from the log ({est['samples']} samples): {est['how']}"]
    if d.nuisance_:
        lines += ["", "Nuisance (estimated first: " + ", ".join(d.config_in_.estimated) + "):"]
        lines += _columns(_effect_rows(d.nuisance_))
    if d.nuisance_checks_:
        lines += ["", "Nuisance checked against direct estimates from the log:"]
        lines += _columns([["effect", "parameter", "status", "fitted", "direct", "direct 95 % CI"]]
                          + [[c.effect, c.parameter, c.status.upper() if not c.ok else c.status, _number(c.fitted),
                              _number(c.direct), "-" if c.direct_ci is None else
                              f"[{_number(c.direct_ci[0])}, {_number(c.direct_ci[1])}]"]
                             for c in d.nuisance_checks_])
        lines += [f"  {c.effect}.{c.parameter}: {c.note}" for c in d.nuisance_checks_ if not c.ok]
    lines += ["", "Held-out gap per channel (before: null model; after: augmented):"]
    lines += _columns(_gap_rows(d))
    lines += ["", f"Unexplained (gap/floor above {d.z_unexplained:g}):"]
    lines += [f"  {u.channel}: {u.ratio:.3g} x floor ({_number(u.gap)} {u.unit}) in "
              + ("; ".join(u.regions) or "no single region") for u in d.unexplained_] or ["  none"]
    for label, items in (("Unconfirmed (fit supports, held out does not)", d.unconfirmed_),
                         ("Dropped", d.dropped_)):
        if items:
            lines.append(f"{label}: " + ", ".join(x["name"] for x in items))
    lines += identifiability_lines(getattr(d, "identifiability_", []))
    lines.append(f"Final fit: {d.final_fit_}")
    return "\n".join(lines)
