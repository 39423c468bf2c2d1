"""The model-gap workflow as an estimator: ``Discrepancy(...).fit(log)``.

``fit`` is the pipeline below, one method per step, each passing a typed state
(:mod:`~symslide.discrepancy.selection`) on: :meth:`Discrepancy.replay` (1: windows,
predictors, library, noise floors; a ``Problem``), :meth:`Discrepancy.fit_nuisance` (2-3: the
null model; ``NullModel``), :meth:`Discrepancy.select_effects` (4: propose, fit and confirm on
held-out windows, round by round; ``Selection``), :meth:`Discrepancy.augment` (5: the final
model; ``FinalModel``) and :meth:`Discrepancy.confirm` (gaps before / after, localized;
``Confirmation``). The results are :class:`~symslide.discrepancy.results.Effect` records;
``print(d)`` and ``d.summary()`` show them as a table.

1. Windows: non-overlapping prediction windows over the log, split into fitting and held-out
   windows by time, never at random. The default split is *regime-aware* (``split_by="regime"``):
   every window is labelled by its contact regime (a touch-down or lift-off inside it, free
   flight, partial contact, full contact static, sliding or with a wheel load moving;
   :func:`~symslide.discrepancy.localize.window_regimes`), and of each regime the earliest
   ``split`` of its windows fit and the latest are held out (a regime with a single window fits).
   A plain time split (the first ``split`` of all windows fit, ``split_by="time"``) puts every
   touch-down of an approach-push-slide log in the fit part, so that an effect acting only there
   (contact damping) can be fitted but never confirmed held out; the regime-aware split holds out
   the last touch-down as it holds out the last stretch of sliding. Both keep windows whole
   (time-contiguous blocks of ``horizon`` samples, each predicted from its own measured start).
   Held-out scores compress each window's cost above the current model's median window cost tau
   (c -> tau (1 + ln(c / tau)), ``robust_held_out``; tau is set at the start of each selection
   round, so that a round's candidates are compared at one scale): a held-out impact that the
   model predicts a sample early (tens of newtons on an FT channel with a 0.1 N floor) would
   otherwise decide every comparison alone and let effects that nudge its timing pass, while an
   effect that explains such a window (contact damping at a touch-down) still gains
   tau ln(before / after). Windows the augmented model still predicts worse than 10x its median
   are listed in ``outlier_windows_``; the gap ratios that decide "unexplained" weight the windows
   the same way (compressed / plain cost, at the model's own median); the per-channel RMS gaps
   before / after are plain.
2. Nuisance: configuration values the log's metadata does not give (contact stiffness, damping,
   friction of an unknown board) are fitted first (from the best point of a coarse grid) and
   reported as nuisance, not as discoveries; values the metadata states (its ``contact`` block)
   are believed, and a difference in them is an effect. The final nuisance is checked against
   direct estimates from the log (:mod:`~symslide.discrepancy.checks`: friction from the FT
   ratio while sliding, stiffness from the static penetration; ``nuisance_checks_``): a nuisance
   fitted on a model that misses an effect takes up what it can of it (a 20 ms actuator lag
   fitted away as a 35 % softer board and a 50 % higher friction, with tight intervals).
3. Gap before: per-channel held-out gap of the null model (nominal plus the nuisance fitted
   alone), localized.
4. Greedy selection: every available effect of the library is screened (short fit, alone); the
   ``n_full`` best are fitted fully *jointly with the nuisance* (a nuisance fitted without the
   effect is biased by it: a contact stiffness and friction fitted to a log with a hidden force
   scale along z_B make a mass error look as good as the force scale) and scored on the held-out
   windows against the *null candidate* (the nuisance alone refitted the same way, so that what
   the nuisance refit gains is not credited to the effect). Parameters whose confidence interval
   contains their nominal value are pinned to it and the rest refitted (a force scale along x
   that the data do not support stays 1, instead of carrying a chance fit over to held-out data);
   so are parameters whose fit ends on a bound of their admissible range (``pinned_at_bound``:
   no interior optimum, the CI means nothing, and the data want a value the effect cannot take).
   A candidate passes when it lowers the held-out cost by at least ``min_improvement``
   (relative) and the held-out mean (residual / noise floor)^2, summed over the channels, by at
   least ``min_channel_drop`` (an absolute test in units of the noise: channels explained down
   to their noise cannot be improved significantly; summed, because one effect may show in two
   channels at once, an FT force and torque say, and an effect that helps one channel while
   hurting others gets only the net), lowers the information criterion
   (BIC with windows x channels as the effective sample size, because residuals inside a window
   are correlated) and keeps a parameter whose CI excludes its nominal value. Of the passing
   candidates whose held-out cost is within ``min_improvement`` of the best one's (the held-out
   data cannot tell them apart), the one with the lowest information criterion is added, and
   the others are reported as *confounded* with it (``confounded``). After each round
   the nuisance and the selected effects are refitted jointly (warm, twice the iterations), with
   the same pinning; an effect left with every parameter pinned is dropped (``dropped``). Repeat
   until nothing passes. Fully fitted candidates that the fit windows support (BIC, CI) but the
   held-out windows do not confirm (too small a held-out improvement, or one below the noise
   floors) are reported as ``unconfirmed``, with the reason, not named.
5. The final model restarts from the null model's nuisance (fitted alone) plus the named effects
   and refits them jointly (CIs, identifiability); if that ends above the last round's joint fit
   (same problem), the latter is kept (``final_fit``). Gap before is the null model's, gap after
   the final model's (the configuration written), and "unexplained" lists channels whose held-out
   gap is still above ``z_unexplained`` times their noise floor (with the regions where it
   lives), instead of forcing a fit.
6. Identifiability of the dynamics effects (``identifiability_``,
   :mod:`~symslide.discrepancy.identifiability`): each of ``actuator_lag``, ``actuator_delay`` and
   ``pressure_delay`` in the search that is not named is refitted on the final model (its
   parameter alone) and profiled along its parameter, and the record says why it is not named:
   the cost is flat within noise (the data cannot tell it), or the fit windows want it and the
   held-out windows get worse (the data contradict it), with the numbers.
"""

from __future__ import annotations

import copy
import sys
import time
import warnings
from typing import Sequence, TextIO

import numpy as np

from ..io.log import Log
from .base import RESOLUTION, DiscrepancyError, ModelConfig, config_from_log, noise_floor, unit_of
from .checks import NuisanceWarning, check_nuisance, direct_estimates
from .effects import CandidateEffect, apply_effects, library
from .fit import FitResult, Objective, gauss_newton, window_weights
from .identifiability import Thresholds, identify
from .localize import REGIMES, gap_per_channel, localize, window_regimes
from .replay import WindowPredictor, measured_channels
from .results import Effect, UnexplainedChannel, effect_results, summary_text
from .selection import (
    CandidateFit,
    Confirmation,
    FinalModel,
    JointFit,
    NullModel,
    Problem,
    Reference,
    Selection,
    Workspace,
    all_pinned,
)

__all__ = ["Discrepancy", "Effect", "UnexplainedChannel"]


class Discrepancy:
    """Find, name and fix the gap between a model configuration and a log.

    Parameters
    ----------
    config : ModelConfig, optional
        The model; default: what the log's metadata implies (:func:`config_from_log`).
    candidates : sequence of str, optional
        Effect names to consider (default: every available effect of the library).
    horizon : int
        Samples per prediction window (default 25: 0.25 s at 100 Hz).
    skip : int
        First samples of a window not scored (pressure-delay history).
    max_windows : int
        At most this many windows (evenly spread) over the log.
    split : float
        Fraction of the windows (the earliest; of each contact regime with ``split_by="regime"``)
        used for fitting.
    split_by : {"regime", "time"}
        ``"regime"`` (default): the time-series split is made per contact regime of the windows,
        so that the held-out part holds the latest share of each regime (touch-downs too);
        ``"time"``: the earliest ``split`` of all windows fit.
    robust_held_out : bool
        Held-out scores compress each window's cost above the current model's median window cost
        (:func:`~symslide.discrepancy.fit.robust_window_cost`; the scale is set at the start of
        each selection round); the held-out windows the augmented model predicts worse than 10x
        its median are listed in ``outlier_windows_``. False: plain sums.
    min_improvement : float
        Relative held-out cost decrease an effect must bring.
    min_channel_drop : float
        ... and the decrease of the mean (residual / noise floor)^2, summed over the channels, it
        must bring: channels already explained down to their noise cannot be improved
        significantly (over the held-out windows; with ``robust_held_out`` without those that
        both models predict worse than 10x their median window). Summed rather than the largest
        channel's: a wheel-distance error shows in the FT force and torque together, and which of
        the two crossed a per-channel threshold decided the outcome (+8 mm named, +12 and +16 mm
        fitted to 0.4 mm and left unconfirmed).
    z_unexplained : float
        Held-out gap / noise floor above which a channel stays "unexplained".
    max_effects : int
        Effects added at most.
    max_iterations : int
        Gauss-Newton iterations per full fit.
    screen_iterations, n_full : int
        Every candidate is first fitted with ``screen_iterations``; the ``n_full`` best (training
        cost) are fitted fully and may be selected.
    threads : int, optional
        Threads of the batched plant.

    Attributes (after ``fit``)
    --------------------------
    effects_ : list of Effect
        The named effects (:class:`~symslide.discrepancy.results.Effect`: name, parameters,
        units, ci, nominal, pinned, confounded_with, identifiability, fit; ``to_dict()`` for
        the JSON).
    confounded_ : list of dict
        {round, selected, alternatives, held_out_cost, why}: named effects the held-out data
        cannot tell from other effects of the library.
    dropped_ : list of dict
        {name, round, why}: effects selected once and dropped (every parameter pinned).
    unconfirmed_ : list of dict
        {name, round, values, delta_bic, relative_improvement, total_channel_drop, max_channel_drop, why}: fully fitted
        candidates that the fit windows support but the held-out windows do not confirm (not named).
    nuisance_ : list of Effect
        The nuisance estimates (``confounded_with`` None).
    nuisance_checks_ : list of NuisanceCheck
        Each nuisance parameter against its direct estimate from the log (friction: the FT ratio
        while sliding; stiffness: the static penetration where the metadata gives the surface)
        and its range's bounds (:mod:`~symslide.discrepancy.checks`); a check that is not ``ok``
        (``disagrees``, ``at_bound``) also raises a ``NuisanceWarning``: such a fit is not to be
        handed on.
    gap_before_, gap_after_ : dict
        Held-out RMS gap per channel (channel units), nominal (with nuisance) and augmented.
    unexplained_ : list of UnexplainedChannel
        Channel, ratio, gap, unit, regions; empty when all is explained.
    outlier_windows_ : list of dict
        {start, t, regime, cost_over_median, worst_channel}: held-out windows that the augmented
        model predicts worse than 10x its median window (their cost counts logarithmically in the
        held-out scores: windows the model cannot predict, an impact a sample early, say).
    identifiability_ : list of Identifiability
        Every dynamics candidate of the search (``actuator_lag``, ``actuator_delay``,
        ``pressure_delay``; :mod:`~symslide.discrepancy.identifiability`): named, or refitted on
        the selected model (its parameter alone) with its value, 95 % interval, the training and held-out cost change
        against the selected model, its cost profile and a verdict (``contradicted``: the fit
        windows want it and the held-out cost rises; ``not_identifiable``: the cost is flat within
        noise; ...). It says why an effect is not named: the data cannot tell it, or they
        contradict it.
    config_ : ModelConfig
        The augmented configuration.
    candidates_ : list of dict
        Every candidate tried in every round with its held-out cost.
    localization_before_, localization_after_ : dict
        :func:`~symslide.discrepancy.localize.localize` of the held-out residuals.

    Examples
    --------
    Six seconds of the embedded virtual experiment, one candidate effect, few windows (the
    defaults consider the whole library on the whole log):

    >>> import symslide as ss
    >>> log = ss.data.virtual_experiment().slice(6.0, 12.0)
    >>> d = ss.Discrepancy(candidates=["force_scale"], max_windows=8, max_effects=1,
    ...                    max_iterations=2, n_full=1).fit(log)
    >>> [e.name for e in d.effects_]
    ['force_scale']
    >>> round(d.effects_[0].parameters["z"], 2)  # the thrust along z_B is 5 % short
    0.95
    >>> bool(d.held_out_cost_["augmented"] < d.held_out_cost_["nominal"])
    True
    >>> print(d.summary().splitlines()[3])  # also print(d), or d.print()
    Named effects (1):
    """

    def __init__(self, config: ModelConfig | None = None, candidates: Sequence[str] | None = None,
                 horizon: int = 25, skip: int = 3, max_windows: int = 60, split: float = 0.6,
                 split_by: str = "regime", robust_held_out: bool = True, min_improvement: float = 0.03,
                 min_channel_drop: float = 0.5, z_unexplained: float = 5.0, max_effects: int = 3,
                 max_iterations: int = 6, screen_iterations: int = 2, n_full: int = 3,
                 threads: int | None = None):
        if not 0.2 <= split <= 0.9:
            raise DiscrepancyError(f"split: the fitting fraction must be in [0.2, 0.9], got {split}")
        if split_by not in ("regime", "time"):
            raise DiscrepancyError(f"split_by: 'regime' or 'time', got {split_by!r}")
        if horizon < skip + 2:
            raise DiscrepancyError(f"horizon: need at least skip + 2 = {skip + 2} samples, got {horizon}")
        self.config, self.candidates = config, None if candidates is None else list(candidates)
        self.horizon, self.skip, self.max_windows, self.split = int(horizon), int(skip), int(max_windows), split
        self.split_by, self.robust_held_out = split_by, bool(robust_held_out)
        self.min_improvement, self.z_unexplained = min_improvement, z_unexplained
        self.max_effects, self.max_iterations, self.threads = max_effects, max_iterations, threads
        self.min_channel_drop, self.screen_iterations, self.n_full = min_channel_drop, screen_iterations, n_full
        self.warm = 20

    # --- the pipeline -----------------------------------------------------------------------------
    def fit(self, log: Log) -> Discrepancy:
        """Run the workflow on ``log``; results in the trailing-underscore attributes.

        The steps (each a method, each passing a typed state on): :meth:`replay` (windows,
        predictors, library, noise floors), :meth:`fit_nuisance` (the null model),
        :meth:`select_effects` (propose, fit and confirm candidates on held-out windows, round
        by round), :meth:`augment` (the named effects refitted jointly), :meth:`confirm`
        (held-out gaps before / after, localized).

        Parameters
        ----------
        log : symslide.io.Log
            A log with the commanded wrench (``cmd_*``); what it measures (pose, twist,
            pressure, FT) is compared with the model's window predictions.

        Returns
        -------
        Discrepancy
            ``self``, fitted (``effects_``, ``gap_before_``, ``gap_after_``, ... ; see the
            class's Examples).
        """
        t0 = time.perf_counter()
        problem = self.replay(log)
        ws = Workspace(problem)
        null = self.fit_nuisance(ws)
        selection = self.select_effects(ws, null)
        final = self.augment(ws, null, selection)
        confirmation = self.confirm(ws, null, final)
        self._store(problem, null, selection, final, confirmation)
        self.identifiability_ = identify(ws, final.knobs, null.tau, self.effects_, selection.tried, Thresholds(
            self.min_improvement, self.min_channel_drop, self.max_iterations, self._channel_drop))
        self.seconds_ = time.perf_counter() - t0
        return self

    def replay(self, log: Log) -> Problem:
        """Set up the problem: windows (split), window predictors, effect library, noise floors."""
        cfg = self.config if self.config is not None else config_from_log(log)
        for name in ("cmd_fx", "cmd_fy", "cmd_fz", "cmd_tx", "cmd_ty", "cmd_tz"):
            log.require(name, analysis="the discrepancy workflow")
        train_s, test_s = self.windows(log)
        sc = cfg.scenario()
        max_pdelay = (self.skip * int(round(1 / (float(log.meta["sample_rate_hz"]) * sc.dt))) - 1) * sc.dt
        lib = library(cfg.planar, log.n_wheels, max_pressure_delay=max_pdelay,
                      wheel_distance=sc.geometry.wheel_distance, surface_offset="surface.offset" in cfg.estimated)
        train = WindowPredictor(log, cfg, train_s, self.horizon, self.skip, self.warm, self.threads)
        WindowPredictor(log, cfg, test_s, self.horizon, self.skip, self.warm, self.threads)  # checks the windows
        measured = measured_channels(log, cfg.planar)
        floors = {c: (RESOLUTION["att"] if c.startswith("att") else noise_floor(v, c)) for c, v in measured.items()}
        unknown = sorted(set(self.candidates or []) - set(lib))
        if unknown:
            raise DiscrepancyError(f"candidates: unknown effect(s) {unknown}; known: {sorted(lib)}")
        nuisance = [e for e in lib.values() if e.nuisance_key and e.nuisance_key in cfg.estimated]
        names = [e for e in (self.candidates or lib) if e in lib]
        return Problem(
            log=log, config=cfg, train_starts=train_s, test_starts=test_s, horizon=self.horizon, skip=self.skip,
            warm=self.warm, threads=self.threads, library=lib, nuisance=nuisance,
            pool=[lib[e] for e in names if lib[e].available and lib[e] not in nuisance],
            unavailable=[{"name": e.name, "why": e.why_not} for e in lib.values() if not e.available],
            floors=floors, nominal_knobs=dict(zip(train.knobs.names, train.knobs.nominal.tolist())),
            n_effective=len(train_s) * len(measured))

    def windows(self, log: Log) -> tuple[np.ndarray, np.ndarray]:
        """Return the window starts (fitting, held out).

        Non-overlapping, evenly thinned to ``max_windows``, split by time (per contact regime
        with ``split_by="regime"``); the regimes go to ``regimes_``.
        """
        T = log.n_samples
        first, last = self.warm, T - self.horizon - 1
        n_fit_min = 4
        if last - first < 2 * n_fit_min * self.horizon:
            raise DiscrepancyError(f"{log.where}: {T} samples; the workflow needs at least "
                                   f"{self.warm + 2 * n_fit_min * self.horizon + self.horizon + 1} "
                                   f"({self.warm} warm-up + {2 * n_fit_min} windows of {self.horizon})")
        starts = np.arange(first, last + 1, self.horizon)
        if len(starts) > self.max_windows:
            starts = starts[np.round(np.linspace(0, len(starts) - 1, self.max_windows)).astype(int)]
        n_fit = int(round(self.split * len(starts)))
        self.regimes_ = dict(zip(starts.tolist(), window_regimes(log, starts, self.horizon)))
        if self.split_by == "time":
            return starts[:n_fit], starts[n_fit:]
        held = np.zeros(len(starts), bool)
        labels = np.array([self.regimes_[int(s)] for s in starts])
        for regime in REGIMES:
            idx = np.flatnonzero(labels == regime)  # in time order
            n_held = min(max(int(round((1 - self.split) * len(idx))), 1), len(idx) - 1) if len(idx) > 1 else 0
            held[idx[len(idx) - n_held:]] = True
        if (~held).sum() < n_fit_min or held.sum() < 1:
            return starts[:n_fit], starts[n_fit:]  # too few windows per regime: the plain time split
        return starts[~held], starts[held]

    def fit_nuisance(self, ws: Workspace) -> NullModel:
        """Fit the nuisance alone (from the best point of a coarse grid): the null model.

        The held-out window cost scale is set from it (the scale of ``held_out_cost_``).
        """
        K = ws.rebase()
        nuisance_fit = None
        if ws.problem.nuisance_params:
            # Started from the best of a coarse grid: the design defaults can be a factor 2 or
            # more off a real board, and the cost is not convex in the contact stiffness.
            nuisance_fit = gauss_newton(ws.o_train, K, ws.problem.nuisance_params, self.max_iterations, grid=True)
            v, _ = ws.reported(nuisance_fit, ws.problem.nuisance)
            ws.values.update(v)
            K = ws.rebase()
        # Held-out window costs compressed above the current model's median window cost (set at
        # the start of every round: the candidates of a round are compared at one scale): a window
        # the model cannot predict at all does not decide the comparisons (robust_window_cost).
        ws.set_scale(K, self.robust_held_out)
        return NullModel(fit=nuisance_fit, values=copy.deepcopy(ws.values), knobs=K, tau=ws.tau,
                         held_out_cost=ws.held_out_cost(K), training_cost=ws.training_cost(K))

    def select_effects(self, ws: Workspace, null: NullModel) -> Selection:
        """Add effects greedily: each round screens, fits, scores and adds the best candidate.

        Rounds stop when no candidate passes or after ``max_effects``.
        """
        sel = Selection(knobs=null.knobs, training_cost=null.training_cost, held_out_cost=null.held_out_cost)
        for rnd in range(self.max_effects):
            K = sel.knobs
            if rnd > 0:
                sel.held_out_cost, _ = ws.set_scale(K, self.robust_held_out)  # this round's scale
            current = Reference(sel.training_cost, sel.held_out_cost, ws.o_test.window_ms(K[None])[0])
            null_ref = self._null_candidate(ws, K, current, first_round=rnd == 0, null=null)
            fits = [self._score_candidate(ws, K, rnd, e, fr, current, null_ref, full=rank < self.n_full)
                    for rank, (e, fr) in enumerate(self._screen(ws, K, sel, rnd))]
            sel.tried.extend(f.entry for f in fits)
            passing = [f for f in fits if f.passes]
            if not passing:
                break
            self._add_best(ws, sel, passing, rnd)
        return sel

    def _null_candidate(self, ws: Workspace, K: np.ndarray, current: Reference, first_round: bool,
                        null: NullModel) -> Reference:
        """Refit the nuisance alone from the current model: the reference of a full candidate fit.

        A fully fitted candidate is compared with it (nested models with the same nuisance
        freedom), not with the current model: otherwise what the nuisance refit alone gains (the
        previous joint refit, pinned parameters moved to nominal, stops short of the nuisance
        optimum) is credited to whichever effect is fitted with it (a 1e-4 rad surface tilt, or a
        mass error, "explaining" 40 % of the held-out cost left after a CoM offset and a pressure
        gain). Round 1 after a converged nuisance fit: the current model is the null model.
        """
        if not ws.problem.nuisance_params or (first_round and null.fit is not None
                                              and null.fit.message == "converged"):
            return current
        refit = ws.fit_pinned(K, [], self.max_iterations)
        if refit.fit is None:
            return current
        ms_cur = current.window_ms
        mn, cn = ws.o_test.window_ms(refit.knobs[None])[0]
        return Reference(min(current.training_cost, float(refit.fit.cost)),
                         min(current.held_out_cost, ws.held_out_cost(refit.knobs)),
                         ({c: np.minimum(mn[c], ms_cur[0][c]) for c in mn}, np.minimum(cn, ms_cur[1])))

    def _screen(self, ws: Workspace, K: np.ndarray, sel: Selection,
                rnd: int) -> list[tuple[CandidateEffect, FitResult]]:
        """Fit every candidate not selected or dropped alone, briefly; best training cost first."""
        screen = []
        dropped = {d_["name"] for d_ in sel.dropped}
        for e in ws.problem.pool:
            if e in sel.selected or e.name in dropped:
                continue
            fr = gauss_newton(ws.o_train, K, [(e, p) for p in e.parameters], self.screen_iterations, grid=rnd == 0)
            screen.append((fr.cost, e, fr))
        screen.sort(key=lambda item: item[0])
        return [(e, fr) for _, e, fr in screen]

    def _score_candidate(self, ws: Workspace, K: np.ndarray, rnd: int, e: CandidateEffect, screened: FitResult,
                         current: Reference, null_ref: Reference, full: bool) -> CandidateFit:
        """Score one screened candidate on the held-out windows; fit it fully first if ``full``.

        A full fit is joint with the nuisance (the nuisance fitted without the effect is biased by
        it), pins the parameters whose CI contains the nominal, and is compared with the null
        candidate; a screening fit leaves the nuisance as it is and is compared with the current
        model.
        """
        nominal = ws.problem.nominal
        pinned: dict = {}
        if full:
            # Started from the screened values when the screen lowered the cost: from the nominal
            # value the nuisance has already taken up what it can of the effect (a 4 deg surface
            # tilt absorbed as a softer, more damped board), the joint fit sits in that local
            # minimum, the CI contains the nominal value and the effect is pinned at exactly zero.
            K_start = K.copy()
            if screened.cost < current.training_cost:
                for k, val in screened.knobs.items():
                    K_start[ws.train.knobs.index(k)] = val
            joint = ws.fit_pinned(K_start, [e], self.max_iterations)
            values, ci, pinned, K_candidate = joint.values, joint.ci, joint.pinned, joint.knobs
            if joint.fit is None:
                values = {e.name: {p.name: nominal(p) for p in e.parameters}}
                fit_cost, n_free, dead = current.training_cost, 0, []
            else:
                fit_cost, n_free, dead = joint.fit.cost, len(e.parameters) - len(pinned), joint.fit.dead
        else:
            K_candidate = K.copy()
            for k, val in screened.knobs.items():
                K_candidate[ws.train.knobs.index(k)] = val
            values, ci = ws.reported(screened, [e])
            fit_cost, n_free, dead = screened.cost, len(e.parameters), screened.dead
        window_ms = ws.o_test.window_ms(K_candidate[None])[0]
        held_out = ws.held_out_cost(K_candidate)
        reference = null_ref if full else current
        bic = fit_cost + n_free * np.log(ws.problem.n_effective) - reference.training_cost
        excludes_nominal = [f"{e.name}.{p.name}" for p in e.parameters if f"{e.name}.{p.name}" not in pinned
                            and not (ci[e.name][p.name][0] <= nominal(p) <= ci[e.name][p.name][1])]
        relative = (reference.held_out_cost - held_out) / max(reference.held_out_cost, 1e-300)
        drop = self._channel_drop(reference.window_ms, window_ms)
        total_drop = float(sum(drop.values()))  # net: channels made worse count against
        entry = {"round": rnd + 1, "name": e.name, "held_out_cost": held_out, "relative_improvement": relative,
                 "channel_drop": max(drop, key=lambda c: drop[c]), "max_channel_drop": max(drop.values()),
                 "total_channel_drop": total_drop,
                 "delta_bic": float(bic), "reference_held_out_cost": reference.held_out_cost,
                 "ci_excludes_nominal": excludes_nominal, "pinned": sorted(pinned),
                 "values": values[e.name], "dead": dead, "fully_fitted": full, "selected": False}
        passes = bool(full and relative >= self.min_improvement and total_drop >= self.min_channel_drop and bic < 0
                      and excludes_nominal)
        return CandidateFit(e, held_out, values, entry, passes)

    def _add_best(self, ws: Workspace, sel: Selection, passing: list[CandidateFit], rnd: int) -> None:
        """Add the round's best candidate, record its confounders, and refit the model jointly.

        The best held-out cost decides; among the candidates the held-out data cannot tell from
        it (within the significance margin), the information criterion does.
        """
        tc_best = min(f.held_out_cost for f in passing)
        tie = [f for f in passing if f.held_out_cost - tc_best < self.min_improvement * f.held_out_cost]
        best = min(tie, key=lambda f: f.entry["delta_bic"])
        best.entry["selected"] = True
        if len(tie) > 1:
            best.entry["selected_by"] = "delta_bic among held-out ties"
        # Alternatives the held-out data cannot tell from the winner: they pass on their own,
        # and choosing the winner after them would not lower the held-out cost significantly.
        alts = [f.effect.name for f in tie if f is not best]
        best.entry["confounded_with"] = alts
        if alts:
            sel.confounded.append({
                "round": rnd + 1, "selected": best.effect.name, "alternatives": alts,
                "held_out_cost": {best.effect.name: best.held_out_cost,
                                  **{f.effect.name: f.held_out_cost for f in passing if f.effect.name in alts}},
                "why": "held-out costs within the significance margin "
                       f"({self.min_improvement:g} relative): the logged channels do not tell these effects apart"})
        sel.selected.append(best.effect)
        ws.values.update(best.values)
        K = ws.rebase()
        # Refit the nuisance and every selected effect jointly, on the model with them baked
        # in, warm-started from the candidate's fit, pinning what the data do not support;
        # twice the iterations, so that the next round screens against a converged model (a
        # candidate fit stopped short leaves a misfit that a force scale or mass error
        # "explains" on the fit windows, and the screening ranks them first).
        sel.joint = ws.fit_pinned(K, sel.selected, 2 * self.max_iterations)
        self._drop_all_pinned(ws, sel, sel.joint, rnd + 1, "joint refit")
        if sel.joint.fit is not None:
            ws.keep_fitted(sel.joint, sel.selected)
        sel.knobs = K = ws.rebase()
        sel.held_out_cost, sel.training_cost = ws.held_out_cost(K), ws.training_cost(K)

    @staticmethod
    def _drop_all_pinned(ws: Workspace, sel: Selection, joint: JointFit, rnd: int | str, which: str) -> None:
        """Drop the selected effects with every parameter pinned to nominal (all of them: no fit)."""
        for e in [e for e in sel.selected if joint.fit is None or all_pinned(e, joint.pinned)]:
            sel.selected.remove(e)
            ws.values.pop(e.name, None)
            sel.dropped.append({"name": e.name, "round": rnd,
                                "why": f"every parameter's CI contains its nominal value in the {which}"})

    def augment(self, ws: Workspace, null: NullModel, sel: Selection) -> FinalModel:
        """Refit the named effects jointly, restarted from the null model's nuisance: the final model.

        The augmented model does not inherit what the rounds' refits left in the nuisance; if the
        restart ends above the last round's joint fit (same problem), the latter is kept.
        """
        pr = ws.problem
        final = FinalModel(effects=[], nuisance=[], values=ws.values, knobs=sel.knobs,
                           how="null model (nothing named)")
        last = sel.joint
        if sel.selected and last is not None and last.fit is not None:
            last_values = copy.deepcopy(ws.values)
            ws.values = {**copy.deepcopy(null.values), **{e.name: ws.values[e.name] for e in sel.selected}}
            ws.rebase()
            # Twice the iterations: the null nuisance is biased by the missing effects and has
            # further to go than a round's warm-started refit.
            joint = ws.fit_pinned(ws.K, sel.selected, 2 * self.max_iterations, grid=True)
            K_fit = joint.knobs
            last_cost = float(last.fit.cost)
            if joint.fit is None or joint.fit.cost > last.fit.cost * (1 + 1e-6):
                # The restart stopped short of the last round's joint fit (same model, same
                # windows): keep that one, the better optimum of the same problem.
                restart = "nothing left to fit" if joint.fit is None else f"training cost {float(joint.fit.cost):.6g}"
                ws.values, joint = last_values, last
                K_fit = ws.rebase()
                final.how = (f"last round's joint fit (the restart from the null nuisance ended higher: {restart} "
                             f"vs {last_cost:.6g})")
            else:
                final.how = ("restarted from the null model's nuisance plus the named effects (training cost "
                             f"{float(joint.fit.cost):.6g}; last round's joint fit {last_cost:.6g})")
            self._drop_all_pinned(ws, sel, joint, "final", "final joint refit")
            if joint.fit is not None and sel.selected:
                ws.keep_fitted(joint, sel.selected)
                final.effects = effect_results(sel.selected, joint.values, joint.ci, joint.fit, pr.nominal_knobs,
                                               joint.pinned)
                final.nuisance = effect_results(pr.nuisance, joint.values, joint.ci, joint.fit, pr.nominal_knobs)
                final.knobs = K_fit
            else:
                ws.values = copy.deepcopy(null.values)
                final.knobs = ws.rebase()
        if not final.effects:
            # Nothing named: the null model (the nuisance fitted alone) is the final one.
            ws.values = copy.deepcopy(null.values)
            final.knobs = ws.rebase()
            if pr.nuisance_params and null.fit is not None:
                ci = {e.name: {p.name: null.fit.ci[f"{e.name}.{p.name}"] for p in e.parameters} for e in pr.nuisance}
                final.nuisance = effect_results(pr.nuisance, ws.values, ci, null.fit, pr.nominal_knobs)
        final.values = ws.values
        return final

    def confirm(self, ws: Workspace, null: NullModel, final: FinalModel) -> Confirmation:
        """Predict the held-out windows with the null and the final model; compare and localize.

        "Before" is the null model, the nominal one with the nuisance fitted alone (what the
        workflow would predict without any effect); "after" the augmented model.
        """
        pr = ws.problem
        floors, K = pr.floors, final.knobs
        cfg_before = apply_effects(pr.config, null.values) if null.values else pr.config
        test_before = pr.predictor(cfg_before, pr.test_starts)
        pb, pa = test_before.predict(test_before.knobs.nominal[None]), ws.test.predict(K[None])
        res_b = {c: r[0] for c, r in pb.residuals.items()}
        res_a = {c: r[0] for c, r in pa.residuals.items()}
        held_out_cost = {"nominal": float(Objective(test_before, floors, null.tau).cost(
                             test_before.knobs.nominal[None])[0]),
                         "nominal_first_nuisance": null.held_out_cost,
                         "augmented": float(Objective(ws.test, floors, null.tau).cost(K[None])[0]),
                         "scale": null.tau}

        def window_cost(res: dict[str, np.ndarray]) -> np.ndarray:  # plain cost of each held-out window
            return sum((np.sum((res[ch] / floors[ch]) ** 2, axis=1) for ch in res), np.zeros(len(pr.test_starts)))

        def weights(c: np.ndarray) -> np.ndarray:  # compressed / plain, at the model's own median window
            return window_weights(c, float(np.median(c)) if self.robust_held_out else None)

        cb, ca = window_cost(res_b), window_cost(res_a)
        loc_b = localize(pr.log, res_b, pb.samples, floors, self.z_unexplained, window_weights=weights(cb))
        loc_a = localize(pr.log, res_a, pa.samples, floors, self.z_unexplained, window_weights=weights(ca))
        gap_after = gap_per_channel(res_a)
        return Confirmation(
            config_before=cfg_before, residuals_before=res_b, residuals_after=res_a,
            predicted_after={c: v[0] for c, v in pa.predicted.items()}, samples=pb.samples,
            gap_before=gap_per_channel(res_b), gap_after=gap_after, held_out_cost=held_out_cost,
            localization_before=loc_b, localization_after=loc_a,
            outlier_windows=self._outlier_windows(pr, res_a, ca),
            unexplained=[UnexplainedChannel(c, ratio, gap_after[c], unit_of(c),
                                            tuple([d["region"] for d in loc_a["significant"] if d["channel"] == c][:3]))
                         for c, ratio in loc_a["overall"].items() if ratio > self.z_unexplained])

    def _outlier_windows(self, pr: Problem, res_a: dict[str, np.ndarray], costs: np.ndarray) -> list[dict]:
        """Held-out windows the augmented model predicts worse than 10x its median window."""
        med = float(np.median(costs))
        log, floors = pr.log, pr.floors
        return [{"start": int(s), "t": [float(log.t[s]), float(log.t[min(s + self.horizon, log.n_samples - 1)])],
                 "regime": self.regimes_[int(s)], "cost_over_median": float(c / med),
                 "worst_channel": max(res_a, key=lambda ch: float(np.sum((res_a[ch][w] / floors[ch]) ** 2)))}
                for w, (s, c) in enumerate(zip(pr.test_starts, costs)) if med > 0 and c > 10 * med]

    def _store(self, pr: Problem, null: NullModel, sel: Selection, final: FinalModel, conf: Confirmation) -> None:
        """Set the fitted attributes (trailing underscore) from the steps' states."""
        self.config_in_, self.floors_, self.nominal_knobs_ = pr.config, pr.floors, pr.nominal_knobs
        self.unavailable_, self.held_out_tau_ = pr.unavailable, null.tau
        self.candidates_, self.dropped_, self.final_fit_ = sel.tried, sel.dropped, final.how
        self.effects_, self.nuisance_ = final.effects, final.nuisance
        self.nuisance_checks_ = self._check_nuisance(pr, final.nuisance)
        named = {e.name for e in self.effects_}
        self.confounded_ = [c for c in sel.confounded if c["selected"] in named]
        self.unconfirmed_ = self._unconfirmed(sel.tried, named)
        for e in self.effects_:
            e.confounded_with = sorted({a for c in self.confounded_ if c["selected"] == e.name
                                        for a in c["alternatives"]})
        self.knobs_ = dict(zip(pr.nominal_knobs, final.knobs.tolist()))
        self.config_before_ = conf.config_before
        self.gap_before_, self.gap_after_ = conf.gap_before, conf.gap_after
        self.units_ = {c: unit_of(c) for c in conf.residuals_before}
        self.held_out_cost_ = conf.held_out_cost
        self.values_ = final.values
        self.localization_before_, self.localization_after_ = conf.localization_before, conf.localization_after
        self.outlier_windows_ = conf.outlier_windows
        self.residuals_before_, self.residuals_after_ = conf.residuals_before, conf.residuals_after
        self.samples_, self.predicted_after_ = conf.samples, conf.predicted_after
        self.unexplained_ = conf.unexplained
        self.config_ = apply_effects(pr.config, final.values) if final.values else pr.config.copy()
        train_s, test_s = pr.train_starts.tolist(), pr.test_starts.tolist()
        self.windows_ = {"fit": train_s, "held_out": test_s, "horizon": self.horizon,
                         "skip": self.skip, "split_by": self.split_by,
                         "regimes": {r: {"fit": [s for s in train_s if self.regimes_[s] == r],
                                         "held_out": [s for s in test_s if self.regimes_[s] == r]}
                                     for r in REGIMES if r in self.regimes_.values()}}
        self.log_ = pr.log

    @staticmethod
    def _check_nuisance(pr: Problem, nuisance: list[Effect]) -> list:
        """Check the nuisance against its direct estimates; warn of every check that is not ok."""
        if not nuisance:
            return []
        surface = None if "surface" in pr.config.estimated else pr.config.raw["surface"]
        checks = check_nuisance(nuisance, direct_estimates(pr.log, surface))
        for c in checks:
            if not c.ok:
                warnings.warn(f"nuisance {c.effect}.{c.parameter} {c.status}: {c.note}", NuisanceWarning,
                              stacklevel=3)
        return checks

    def _unconfirmed(self, tried: list[dict], named: set[str]) -> list[dict]:
        """Fully fitted candidates the fit windows support but the held-out windows do not confirm.

        Supported: information criterion, a CI excluding the nominal value; typically an effect
        that only acts in a regime the held-out part of the log does not visit (contact damping:
        touch-downs). The last round's fit of each counts.
        """
        last = {c["name"]: c for c in tried if c["fully_fitted"] and c["name"] not in named}
        keys = ("name", "round", "values", "delta_bic", "relative_improvement", "total_channel_drop",
                "max_channel_drop", "ci_excludes_nominal")
        return [{**{k: c[k] for k in keys}, "why": self._why_unconfirmed(c)}
                for c in last.values() if c["delta_bic"] < 0 and c["ci_excludes_nominal"]
                and (c["relative_improvement"] < self.min_improvement
                     or c["total_channel_drop"] < self.min_channel_drop)]

    def _why_unconfirmed(self, c: dict) -> str:
        if c["relative_improvement"] < self.min_improvement:
            return ("supported by the fit windows (delta BIC < 0, CI excludes the nominal value) but it does not "
                    f"lower the held-out cost by {self.min_improvement:g} (relative "
                    f"{c['relative_improvement']:+.3f}): the held-out windows do not excite it, or it fits noise "
                    "or model-form error; not named")
        return ("supported by the fit windows (delta BIC < 0, CI excludes the nominal value) and it lowers the "
                f"held-out cost (relative {c['relative_improvement']:+.3f}), but the held-out mean (residual / "
                f"noise floor)^2 summed over the channels drops by {c['total_channel_drop']:.3g} < "
                f"{self.min_channel_drop:g} (largest channel: {c['max_channel_drop']:.3g} in {c['channel_drop']}): "
                "below the noise floors; not named")

    def _channel_drop(self, ref: tuple[dict[str, np.ndarray], np.ndarray],
                      cand: tuple[dict[str, np.ndarray], np.ndarray]) -> dict[str, float]:
        """Return per channel the drop of the held-out mean (residual / floor)^2 from ``ref`` to ``cand``.

        Each of ``ref`` and ``cand`` is ({channel: per-window means}, per-window costs). With
        ``robust_held_out``, windows that both models predict worse than 10x their median window
        are left out: a window neither can predict (an impact a sample early) says nothing about
        the candidate, while one the candidate brings back (contact damping at a touch-down)
        counts.
        """
        (mr, cr), (mc, cc) = ref, cand
        keep = np.ones(len(cr), bool)
        if self.robust_held_out:
            keep = ~((cr > 10 * np.median(cr)) & (cc > 10 * np.median(cc)))
        return {c: float(np.mean(mr[c][keep]) - np.mean(mc[c][keep])) for c in mc}

    # --- results ----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Return the JSON of the CLI: effects, gap_before, gap_after, unexplained, and the details."""
        return {
            "effects": [e.to_dict() for e in self.effects_], "gap_before": self.gap_before_,
            "gap_after": self.gap_after_, "unexplained": [u.to_dict() for u in self.unexplained_],
            "units": self.units_, "noise_floor": self.floors_,
            "nuisance": [e.to_dict() for e in self.nuisance_],
            "nuisance_checks": [c.to_dict() for c in self.nuisance_checks_], "nuisance_note": (
                "estimated first because the log's metadata does not give them: "
                + ", ".join(self.config_in_.estimated)) if self.config_in_.estimated else "",
            "held_out_cost": self.held_out_cost_, "candidates": self.candidates_,
            "unavailable": self.unavailable_, "windows": self.windows_,
            "confounded": self.confounded_, "dropped": self.dropped_, "unconfirmed": self.unconfirmed_,
            "final_fit": self.final_fit_,
            "significant_before": self.localization_before_["significant"][:20],
            "significant_after": self.localization_after_["significant"][:20],
            "gap_ratio_before": self.localization_before_["overall"],
            "gap_ratio_after": self.localization_after_["overall"],
            "gap_ratio_before_unweighted": self.localization_before_["overall_unweighted"],
            "gap_ratio_after_unweighted": self.localization_after_["overall_unweighted"],
            "held_out_window_scale": self.held_out_tau_,
            "outlier_windows": self.outlier_windows_,
            "identifiability": [r.to_dict() for r in self.identifiability_],
            "surface_estimate": self.config_in_.surface_estimate,
            "seconds": self.seconds_,
            "method": ("multi-step-ahead prediction over short windows from measured states with the logged "
                       "command; Gauss-Newton with central finite-difference Jacobians (the contact plant is "
                       "not differentiable), casadi qrqp steps, cluster-robust CIs over windows"),
        }

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` has run (the trailing-underscore attributes exist)."""
        return hasattr(self, "log_")

    def summary(self) -> str:
        """Return a readable table: named effects with CIs, gap before / after, what is unexplained.

        Raises
        ------
        DiscrepancyError
            If the estimator is not fitted yet.
        """
        if not self.fitted:
            raise DiscrepancyError("Discrepancy.summary: not fitted yet; call fit(log) first")
        return summary_text(self)

    def print(self, file: TextIO | None = None) -> None:
        """Print :meth:`summary` (to ``file``, default standard output), like PySINDy's ``print()``."""
        (file or sys.stdout).write(self.summary() + "\n")

    def __repr__(self) -> str:
        defaults = Discrepancy.__init__.__defaults__ or ()
        names = Discrepancy.__init__.__code__.co_varnames[1:1 + len(defaults)]
        changed = [f"{k}={getattr(self, k)!r}" for k, default in zip(names, defaults)
                   if k != "config" and getattr(self, k) != default]
        if self.config is not None:
            changed.insert(0, f"config=<{self.config.source}>")
        fitted = f"; fitted: {[e.name for e in self.effects_]} named" if self.fitted else ""
        return f"Discrepancy({', '.join(changed)}){fitted}"

    def __str__(self) -> str:
        return self.summary() if self.fitted else repr(self)
