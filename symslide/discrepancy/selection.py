"""The typed states of the discrepancy workflow and the fits its steps share.

:class:`Problem` is what the replay step sets up (windows, library, noise floors);
:class:`Workspace` holds the window predictors on the current configuration (the nominal one
with the effect values found so far folded in) and fits on them (:meth:`Workspace.fit_pinned`:
the nuisance and some effects jointly, pinning what the data do not support). The other
dataclasses are the states passed from step to step: :class:`NullModel` (the nuisance fitted
alone), :class:`Reference` (what a candidate is compared with), :class:`CandidateFit` (one
candidate scored), :class:`JointFit`, :class:`Selection` (the greedy rounds),
:class:`FinalModel` (the augmented model) and :class:`Confirmation` (held-out gaps, localized).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..io.log import Log
from .base import ModelConfig
from .effects import CandidateEffect, Parameter, apply_effects
from .fit import FitResult, Objective, gauss_newton, robust_window_cost
from .replay import WindowPredictor

__all__ = ["BAKED", "BAKED_INVERSE", "nominal_value", "Problem", "Workspace", "JointFit", "NullModel",
           "Reference", "CandidateFit", "Selection", "FinalModel", "Confirmation", "all_pinned"]

Values = dict[str, dict[str, float]]  # effect -> {parameter: reported value}


def _shift(offset: float) -> Callable[[float], float]:
    return lambda value: offset + value


def _unshift(offset: float) -> Callable[[float], float]:
    return lambda value: value - offset


def _scale(offset: float) -> Callable[[float], float]:
    return lambda value: (1 + offset) * (1 + value) - 1


def _unscale(offset: float) -> Callable[[float], float]:
    return lambda value: (1 + value) / (1 + offset) - 1


#: Knobs relative to a value the configuration carries (the compiled plant bakes the vehicle and
#: the surface in; the wheel distance is the scenario's geometry, the knob its difference): after
#: a rebase the knob is relative to the rebased value; each maps the rebased (reported) offset to
#: the conversion knob -> reported value.
BAKED: dict[str, Callable[[float], Callable[[float], float]]] = {
    "mass_delta": _shift, "wheel_delta": _shift, "tilt_x": _shift, "tilt_y": _shift, "surface_offset": _shift,
    "inertia_xx": _scale, "inertia_yy": _scale, "inertia_zz": _scale,
}

#: Inverse of :data:`BAKED`: baked offset -> (reported value -> knob).
BAKED_INVERSE: dict[str, Callable[[float], Callable[[float], float]]] = {
    "mass_delta": _unshift, "wheel_delta": _unshift, "tilt_x": _unshift, "tilt_y": _unshift,
    "surface_offset": _unshift, "inertia_xx": _unscale, "inertia_yy": _unscale, "inertia_zz": _unscale,
}


def nominal_value(nominal_knobs: dict[str, float], p: Parameter) -> float:
    """Return the reported nominal value of parameter ``p`` (the original model's)."""
    return 0.0 if p.knob in BAKED else float(nominal_knobs[p.knob])


def all_pinned(effect: CandidateEffect, pinned: dict) -> bool:
    """Return whether every parameter of ``effect`` is pinned (``pinned``: "effect.param" keys)."""
    return all(f"{effect.name}.{p.name}" in pinned for p in effect.parameters)


@dataclass
class Problem:
    """What the replay step sets up: the log, its windows, the library and the noise floors.

    ``nuisance`` are the library effects whose configuration values the log's metadata does not
    give (fitted first), ``pool`` the effects searched; ``n_effective`` (windows x channels) is
    the sample size of the information criterion.
    """

    log: Log
    config: ModelConfig
    train_starts: np.ndarray
    test_starts: np.ndarray
    horizon: int
    skip: int
    warm: int
    threads: int | None
    library: dict[str, CandidateEffect]
    nuisance: list[CandidateEffect]
    pool: list[CandidateEffect]
    unavailable: list[dict]
    floors: dict[str, float]
    nominal_knobs: dict[str, float]
    n_effective: int

    def predictor(self, config: ModelConfig, starts: np.ndarray) -> WindowPredictor:
        """Return a window predictor of ``config`` over the windows starting at ``starts``."""
        return WindowPredictor(self.log, config, starts, self.horizon, self.skip, self.warm, self.threads)

    @property
    def nuisance_params(self) -> list[tuple[CandidateEffect, Parameter]]:
        """Return the (effect, parameter) pairs of the nuisance."""
        return [(e, p) for e in self.nuisance for p in e.parameters]

    def nominal(self, p: Parameter) -> float:
        """Return the reported nominal value of parameter ``p``."""
        return nominal_value(self.nominal_knobs, p)


@dataclass
class JointFit:
    """The nuisance and some effects fitted jointly with pinning (:meth:`Workspace.fit_pinned`).

    ``fit`` is None when nothing was left to fit; ``values`` and ``ci`` are reported values
    (effect -> {parameter: ...}); ``pinned`` maps "effect.param" to the CI it had when it was
    pinned ([None, None] on a bound); ``knobs`` is the fitted knob vector.
    """

    fit: FitResult | None
    values: Values
    ci: dict[str, dict[str, list]]
    pinned: dict[str, list]
    knobs: np.ndarray


class Workspace:
    """The window predictors on the configuration with ``values`` folded in, and fits on them.

    Baked effects (vehicle, surface, wheel distance) are exact once folded in; their knobs are
    then relative to the folded value (:data:`BAKED`). ``tau`` is the held-out window cost scale
    (None: plain sums), set by :meth:`set_scale`.
    """

    def __init__(self, problem: Problem):
        self.problem = problem
        self.values: Values = {}
        self.tau: float | None = None
        self.baked: Values = {}

    def rebase(self) -> np.ndarray:
        """Rebuild the predictors on the configuration with ``values``; return their nominal knobs."""
        pr = self.problem
        self.config = apply_effects(pr.config, self.values) if self.values else pr.config
        self.train = pr.predictor(self.config, pr.train_starts)
        self.test = pr.predictor(self.config, pr.test_starts)
        self.o_train = Objective(self.train, pr.floors)
        self.o_test = Objective(self.test, pr.floors, self.tau)
        self.K = self.train.knobs.nominal.copy()
        self.baked = copy.deepcopy(self.values)
        return self.K

    def set_scale(self, K: np.ndarray, robust: bool) -> tuple[float, np.ndarray]:
        """Set the held-out scale to the median window cost at ``K`` (robust; else None).

        Returns the held-out cost at that scale and the plain window costs.
        """
        wc = self.o_test.window_costs(K[None])[0]
        self.tau = self.o_test.tau = float(np.median(wc)) if robust else None
        return float(np.sum(robust_window_cost(wc, self.tau))), wc

    def held_out_cost(self, K: np.ndarray) -> float:
        """Return the held-out cost of knob vector ``K``."""
        return float(self.o_test.cost(K[None])[0])

    def training_cost(self, K: np.ndarray) -> float:
        """Return the training cost of knob vector ``K``."""
        return float(self.o_train.cost(K[None])[0])

    def _offset(self, e: CandidateEffect, p: Parameter) -> float | None:
        """Return the reported value baked into the predictors for a baked knob (else None)."""
        return self.baked.get(e.name, {}).get(p.name) if p.knob in BAKED else None

    def reported(self, fr: FitResult, effects: list[CandidateEffect],
                 K: np.ndarray | None = None) -> tuple[Values, dict[str, dict[str, list]]]:
        """Convert a fit's knob values and CIs to reported values (relative to the original model)."""
        base = self.train.knobs
        K = self.K if K is None else K
        out_v: Values = {}
        out_ci: dict[str, dict[str, list]] = {}
        for e in effects:
            out_v[e.name], out_ci[e.name] = {}, {}
            for p in e.parameters:
                key = f"{e.name}.{p.name}"
                k = fr.values.get(key, float(K[base.index(p.knob)]))
                lo, hi = fr.ci.get(key, [np.nan, np.nan])
                off = self._offset(e, p)
                conv = (lambda x: x) if off is None else BAKED[p.knob](off)
                out_v[e.name][p.name], out_ci[e.name][p.name] = conv(k), [conv(lo), conv(hi)]
        return out_v, out_ci

    def knob_for(self, e: CandidateEffect, p: Parameter, r: float) -> float:
        """Return the current predictors' knob value of parameter ``p`` that reports the value ``r``."""
        off = self._offset(e, p)
        return r if off is None else BAKED_INVERSE[p.knob](off)(r)

    def fit_pinned(self, K: np.ndarray, effects: list[CandidateEffect], iterations: int,
                   grid: bool = False) -> JointFit:
        """Fit the nuisance and ``effects`` jointly, pinning what the data do not support.

        Every effect parameter whose CI contains its nominal value, or that ends on a bound of
        its admissible range (no interior optimum: the data want a value the effect cannot
        take), is pinned to nominal and the rest refitted (warm start), until none is; the fit's
        ``pinned_at_bound`` maps those pinned on a bound to the value they ran into.
        """
        kn = self.train.knobs
        nominal = self.problem.nominal
        K0 = np.array(K, dtype=float)
        pinned: dict[str, list] = {}
        at_bound: dict[str, float] = {}
        fr = None
        for _ in range(1 + sum(len(e.parameters) for e in effects)):
            free = self.problem.nuisance_params + [(e, p) for e in effects for p in e.parameters
                                                   if f"{e.name}.{p.name}" not in pinned]
            if not free:
                fr = None
                break
            fr = gauss_newton(self.o_train, K0, free, iterations, grid=grid and not pinned)
            for k, val in fr.knobs.items():
                K0[kn.index(k)] = val
            v, ci = self.reported(fr, effects, K0)
            new = [(e, p) for e in effects for p in e.parameters if f"{e.name}.{p.name}" not in pinned
                   and (ci[e.name][p.name][0] <= nominal(p) <= ci[e.name][p.name][1]
                        or f"{e.name}.{p.name}" in fr.at_bound)]
            if not new:
                break
            for e, p in new:
                key = f"{e.name}.{p.name}"
                pinned[key] = ci[e.name][p.name]
                if key in fr.at_bound:  # no CI: the curvature on a bound says nothing
                    at_bound[key], pinned[key] = v[e.name][p.name], [None, None]
                K0[kn.index(p.knob)] = self.knob_for(e, p, nominal(p))
        if fr is None:
            return JointFit(None, {}, {}, pinned, K0)
        fr.pinned_at_bound = at_bound
        v, ci = self.reported(fr, self.problem.nuisance + list(effects), K0)
        for key, c in pinned.items():
            en, pn = key.split(".")
            ci[en][pn] = c
        return JointFit(fr, v, ci, pinned, K0)

    def keep_fitted(self, joint: JointFit, effects: list[CandidateEffect]) -> None:
        """Take the joint fit's values of the nuisance and ``effects`` into ``values``."""
        names = {x.name for x in self.problem.nuisance + effects}
        self.values.update({k: joint.values[k] for k in joint.values if k in names})


@dataclass
class NullModel:
    """The nominal model with the nuisance fitted alone: the model "before".

    ``fit`` is the nuisance fit (None without nuisance), ``values`` its reported values,
    ``knobs`` the knob vector of the predictors rebased on them; ``tau`` the held-out window
    cost scale set from it (the scale of ``held_out_cost_``), ``held_out_cost`` and
    ``training_cost`` its costs.
    """

    fit: FitResult | None
    values: Values
    knobs: np.ndarray
    tau: float | None
    held_out_cost: float
    training_cost: float


@dataclass
class Reference:
    """What a candidate is scored against: costs and per-window held-out mean squares.

    ``window_ms`` is (channel -> per-window mean of (residual / floor)^2, per-window costs).
    """

    training_cost: float
    held_out_cost: float
    window_ms: tuple[dict[str, np.ndarray], np.ndarray]


@dataclass
class CandidateFit:
    """One candidate of a round, fitted and scored on the held-out windows.

    ``entry`` is its record in ``candidates_`` (the JSON's ``candidates``); ``passes`` says
    whether it passed every test of the round.
    """

    effect: CandidateEffect
    held_out_cost: float
    values: Values
    entry: dict[str, Any]
    passes: bool


@dataclass
class Selection:
    """The greedy rounds: the selected effects and everything tried, dropped or confounded.

    ``joint`` is the last round's joint refit of the nuisance and the selected effects (None
    before any effect is selected), ``knobs`` the current model's knob vector and
    ``training_cost`` its training cost.
    """

    knobs: np.ndarray
    training_cost: float
    held_out_cost: float
    selected: list[CandidateEffect] = field(default_factory=list)
    tried: list[dict] = field(default_factory=list)
    dropped: list[dict] = field(default_factory=list)
    confounded: list[dict] = field(default_factory=list)
    joint: JointFit | None = None


@dataclass
class FinalModel:
    """The augmented model: the named effects refitted jointly with the nuisance.

    ``effects`` and ``nuisance`` are :class:`~symslide.discrepancy.results.Effect` records,
    ``values`` the configuration's effect values, ``knobs`` the knob vector of the workspace's
    predictors, ``how`` which fit was kept (``final_fit_``).
    """

    effects: list
    nuisance: list
    values: Values
    knobs: np.ndarray
    how: str


@dataclass
class Confirmation:
    """The held-out windows predicted by the null and the augmented model, compared and localized.

    Residuals are {channel: (windows, scored samples)}; ``samples`` their log rows.
    """

    config_before: ModelConfig
    residuals_before: dict[str, np.ndarray]
    residuals_after: dict[str, np.ndarray]
    predicted_after: dict[str, np.ndarray]
    samples: np.ndarray
    gap_before: dict[str, float]
    gap_after: dict[str, float]
    held_out_cost: dict[str, Any]
    localization_before: dict[str, Any]
    localization_after: dict[str, Any]
    outlier_windows: list[dict]
    unexplained: list
