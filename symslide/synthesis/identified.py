"""The uncertainty sets of the synthesis identified from a log, each with its interval and source.

The synthesis ranges over sets, and the mission says they are the *identified* ones. From one
log (the embedded virtual experiment, or any log the user passes):

- friction while sliding: the FT sensor's lateral over axial force (:func:`symslide.friction.
  sliding_friction`, block-bootstrap interval), cross-checked against the discrepancy workflow's
  fitted friction by the workflow's own :class:`~symslide.discrepancy.checks.NuisanceCheck` (a fit
  that disagrees is reported, not used);
- contact stiffness and damping: the discrepancy workflow's nuisance fit (touch-down, press and
  sliding windows of the log; cluster-robust intervals), damping as a ratio of each wheel's
  normal mode, zeta = c / (2 sqrt(k m / N));
- the push shortfall: the identified bias of F_unc,z = F_meas,z - F_est,z: the surface receives
  f_d - bias where the controller believes f_d; the couple and the equilibrium use the true push;
- the low-level wrench (bias, coloured noise) as :func:`symslide.synthesis.sets.identified_wrench`.

Each set is its interval widened by a stated factor (and at least a stated relative half-width:
an interval from 40 s of data says little about the model-form error of the simulator's contact
law), with the numbers it came from. :data:`STRESS` holds the ranges DESIGN.md assumes where
nothing was measured; the report runs both.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..bootstrap import ratio_of_sums, time_blocks
from ..friction import sliding_friction
from ..io.log import Log
from ..sim.contact import damping_ratio
from ..uncertainty import identify

if TYPE_CHECKING:
    from ..discrepancy.checks import NuisanceCheck

__all__ = ["IdentifiedRange", "IdentifiedSets", "identify_sets", "STRESS", "STRESS_SOURCE", "widen"]

#: The assumed ranges of DESIGN.md (the paper's contact is unreported), run beside the identified ones.
STRESS: dict[str, tuple[float, float]] = {
    "mu": (0.04, 0.1),
    "stiffness": (1e3, 1e5),
    "damping_ratio": (0.1, 1.0),
}
STRESS_SOURCE = "assumption (DESIGN.md parameter table: the paper's Simscape contact is unreported)"


@dataclass
class IdentifiedRange:
    """One identified range: the estimate, its interval, and the widened set the synthesis uses."""

    name: str
    estimate: float
    ci: tuple[float, float]
    lo: float
    hi: float
    unit: str
    source: str
    checks: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Return the range as JSON-ready data: ``lo``, ``hi``, ``source``, then how they came about (no name)."""
        how = asdict(self)
        del how["name"]
        return {"lo": how.pop("lo"), "hi": how.pop("hi"), "source": how.pop("source"), **how, "ci": list(self.ci)}


def widen(estimate: float, ci: tuple[float, float], factor: float, min_relative: float,
          log_scale: bool = False) -> tuple[float, float]:
    """Return the interval `ci` around `estimate` widened by `factor`, at least ±`min_relative`·estimate.

    On a log scale (positive quantities whose interval is multiplicative: stiffness, damping) the
    distances are ratios: lo = estimate · (ci_lo / estimate)^factor.

    Examples
    --------
    >>> widen(0.04, (0.039, 0.041), 2.0, 0.1)
    (0.036, 0.044)
    >>> [round(v) for v in widen(2000.0, (1000.0, 4000.0), 2.0, 0.1, log_scale=True)]
    [500, 8000]
    """
    lo, hi = ci
    if log_scale:
        down = max((estimate / lo) ** factor, 1.0 + min_relative)
        up = max((hi / estimate) ** factor, 1.0 + min_relative)
        return estimate / down, estimate * up
    half_lo = max(factor * (estimate - lo), min_relative * abs(estimate))
    half_hi = max(factor * (hi - estimate), min_relative * abs(estimate))
    return round(estimate - half_lo, 12), round(estimate + half_hi, 12)


@dataclass
class IdentifiedSets:
    """The identified ranges of one log, plus the stress ranges, ready for the synthesis.

    Attributes
    ----------
    ranges : dict of IdentifiedRange
        ``mu``, ``stiffness``, ``damping``, ``damping_ratio``, ``push_shortfall`` (those the log
        supports).
    log : str
        Where the log came from.
    factor, min_relative : float
        The widening applied.
    notes : list of str
        Ranges that could not be identified, and why.
    """

    ranges: dict[str, IdentifiedRange]
    log: str
    factor: float
    min_relative: float
    notes: list[str] = field(default_factory=list)

    def overrides(self) -> dict[str, tuple[float, float]]:
        """Return the :class:`~symslide.synthesis.sets.UncertaintySets` fields these ranges set."""
        keys = {"mu": "mu", "stiffness": "stiffness", "damping_ratio": "damping_ratio"}
        return {field_: (r.lo, r.hi) for name, field_ in keys.items() if (r := self.ranges.get(name))}

    def sets(self) -> dict[str, dict[str, dict[str, Any]]]:
        """Return ``{"identified": {name: {lo, hi, source}}, "stress": {...}}`` for the report and JSON."""
        identified = {name: r.to_dict() for name, r in self.ranges.items()}
        stress = {name: {"lo": lo, "hi": hi, "source": STRESS_SOURCE} for name, (lo, hi) in STRESS.items()}
        return {"identified": identified, "stress": stress}


#: How the friction range reports the workflow's check of its fitted friction (NuisanceCheck.status).
_FRICTION_VERDICT = {"agrees": "agrees with the direct estimate",
                     "disagrees": "DISAGREES with the direct estimate: the direct one is used",
                     "at_bound": "ends on a bound of its range: the direct estimate is used",
                     "no direct estimate": "was not checked (no direct estimate)"}


def _friction(log: Log, check: NuisanceCheck | None, factor: float, min_relative: float) -> IdentifiedRange:
    """Return the friction range of the direct (FT) estimate; ``check``: the workflow's check of its fit."""
    est = sliding_friction(log)
    lo, hi = widen(est.mu, est.ci, factor, min_relative)
    directions = ", ".join(f"{k} {v['mu']:.4f}" for k, v in est.per_direction.items())
    checks = []
    if check is not None:
        checks.append(f"discrepancy workflow's fitted friction {_FRICTION_VERDICT.get(check.status, check.status)} "
                      f"({check.note})")
    source = (f"FT lateral/axial force while sliding, {est.samples} samples, 95 % block bootstrap "
              f"[{est.ci[0]:.4f}, {est.ci[1]:.4f}] (per direction: {directions}); widened x{factor:g}, "
              f"at least +-{min_relative:.0%}")
    return IdentifiedRange("mu", est.mu, est.ci, lo, hi, "1", source, checks)


def _nuisance(log: Log, max_windows: int) -> dict[str, dict[str, Any]]:
    """Fit the contact nuisance (stiffness, damping, friction) of the discrepancy workflow alone."""
    from ..discrepancy import Discrepancy

    fit = Discrepancy(candidates=[], max_effects=0, max_windows=max_windows).fit(log)
    checks = {c.parameter: c for c in getattr(fit, "nuisance_checks_", [])}
    out = {}
    for effect in fit.nuisance_:
        for key, value in effect.parameters.items():
            lo, hi = effect.ci[key]
            out[key] = {"estimate": float(value), "ci": (float(lo), float(hi)), "effect": effect.name,
                        "check": checks.get(key)}
    return out


def _contact(log: Log, nuisance: dict[str, dict[str, Any]], factor: float, min_relative: float,
             max_windows: int) -> dict[str, IdentifiedRange]:
    out: dict[str, IdentifiedRange] = {}
    src = f"discrepancy workflow's nuisance fit (up to {max_windows} windows of the log), cluster-robust 95 % CI"
    stiffness_check = nuisance.get("stiffness", {}).get("check")
    for key, unit in (("stiffness", "N/m"), ("damping", "N s/m")):
        if key not in nuisance:
            continue
        n = nuisance[key]
        estimate, ci, source = n["estimate"], n["ci"], src + f" [{n['ci'][0]:.4g}, {n['ci'][1]:.4g}]"
        notes = [] if n.get("check") is None else [f"{n['check'].status}: {n['check'].note}"]
        if stiffness_check is not None and not stiffness_check.ok:
            # The fit contradicts the data: the model misses something the contact took up.
            if key == "damping":
                continue  # fitted with the wrong stiffness: the stress range applies
            if stiffness_check.direct is None or stiffness_check.direct_ci is None:
                continue
            estimate, ci = stiffness_check.direct, tuple(stiffness_check.direct_ci)
            source = (f"{stiffness_check.method} [{ci[0]:.4g}, {ci[1]:.4g}] (the nuisance fit "
                      f"{n['estimate']:.4g} disagreed with it)")
        lo, hi = widen(estimate, ci, factor, min_relative, log_scale=True)
        out[key] = IdentifiedRange(key, estimate, ci, lo, hi, unit,
                                   source + f"; widened x{factor:g} on a log scale", notes)
    if "stiffness" in out and "damping" in out:
        def zeta(c: float, k: float) -> float:
            return float(damping_ratio(c, k, log.mass, log.n_wheels))

        k, c = out["stiffness"], out["damping"]
        est = float(zeta(c.estimate, k.estimate))
        # The extreme ratios of the two widened boxes (damping and stiffness fitted jointly: their
        # correlation is unknown here, so the box's corners bound the ratio).
        lo, hi = float(zeta(c.lo, k.hi)), float(zeta(c.hi, k.lo))
        ci = (float(zeta(c.ci[0], k.ci[1])), float(zeta(c.ci[1], k.ci[0])))
        out["damping_ratio"] = IdentifiedRange(
            "damping_ratio", est, ci, lo, hi, "1",
            f"zeta = c / (2 sqrt(k m / N)) from the widened stiffness and damping (m = {log.mass:g} kg, N = "
            f"{log.n_wheels}): the corners of their box")
    return out


def _push_shortfall(log: Log, factor: float) -> IdentifiedRange:
    ident = identify(log, settle=0.1)
    values = ident.values[:, 2]
    # The mean of a coloured error: a ratio of sums with unit weights, blocks of 0.5 s.
    blocks = time_blocks(np.ones(values.size, bool), ident.t, 0.5)
    bias, ci = ratio_of_sums(values, np.ones(values.size), blocks, np.random.default_rng(0))
    lo, hi = widen(bias, ci, factor, 0.0)
    source = (f"identified F_unc,z = F_meas,z - F_est,z bias over {ident.n_samples} in-contact samples "
              f"({ident.contact_rule}); the surface receives f_d - {bias:.3g} N; 95 % moving-block bootstrap "
              f"interval of the mean over 0.5 s blocks, widened x{factor:g}")
    return IdentifiedRange("push_shortfall", bias, ci, lo, hi, "N", source)


def identify_sets(log: Log, *, factor: float = 2.0, min_relative: float = 0.1, fit_contact: bool = True,
                  max_windows: int = 40) -> IdentifiedSets:
    """Identify the synthesis's uncertainty ranges from a log.

    Parameters
    ----------
    log : Log
        A push-and-slide log with FT sensor, wrench estimate and pose (the log format).
    factor : float
        Each interval is widened by this factor about its estimate.
    min_relative : float
        ... and to at least this relative half-width.
    fit_contact : bool
        Fit the contact stiffness and damping with the discrepancy workflow (about 15 s on the
        40 s virtual experiment); False leaves them to the stress ranges.
    max_windows : int
        Windows of that fit.

    Returns
    -------
    IdentifiedSets

    Examples
    --------
    >>> import symslide as ss
    >>> from symslide.synthesis.identified import identify_sets
    >>> sets = identify_sets(ss.data.virtual_experiment(), fit_contact=False)
    >>> r = sets.ranges["mu"]
    >>> bool(r.lo < r.estimate < r.hi), r.unit
    (True, '1')
    >>> round(sets.ranges["push_shortfall"].estimate, 1)  # the thrust along z_B falls short
    2.4
    """
    where = str(log.path) if log.path is not None else "<in-memory log>"
    notes: list[str] = []
    nuisance: dict[str, dict[str, Any]] = {}
    if fit_contact:
        nuisance = _nuisance(log, max_windows)
    else:
        notes.append("contact stiffness and damping not fitted (fit_contact=False): the stress ranges apply")
    friction_check = nuisance.get("mu", {}).get("check")
    ranges = {"mu": _friction(log, friction_check, factor, min_relative)}
    ranges.update(_contact(log, nuisance, factor, min_relative, max_windows))
    if friction_check is not None and not friction_check.ok:
        caution = ("the same nuisance fit's friction disagrees with the FT estimate: the model misses "
                   "something the contact parameters may have taken up")
        notes.append(f"contact stiffness and damping: {caution}")
        for key in ("stiffness", "damping", "damping_ratio"):
            if key in ranges:
                ranges[key].checks.append(caution)
    ranges["push_shortfall"] = _push_shortfall(log, factor)
    return IdentifiedSets(ranges, where, factor, min_relative, notes)
