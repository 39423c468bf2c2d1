"""The model-gap workflow as an estimator: ``Discrepancy(...).fit(log)``.

1. Windows: non-overlapping prediction windows over the log, split into fitting and held-out
   windows by time, never at random. The default split is *regime-aware* (``split_by="regime"``):
   every window is labelled by its contact regime (a touch-down or lift-off inside it, free
   flight, partial contact, full contact static or sliding;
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
   are believed, and a difference in them is an effect.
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
"""

from __future__ import annotations

import copy
import time

import numpy as np

from ..io.log import Log
from .base import RESOLUTION, DiscrepancyError, ModelConfig, config_from_log, noise_floor, unit_of
from .effects import apply_effects, library
from .fit import Objective, gauss_newton, robust_window_cost, window_weights
from .localize import REGIMES, gap_per_channel, localize, window_regimes
from .replay import WindowPredictor, measured_channels

__all__ = ["Discrepancy"]

#: Knobs relative to a value the configuration carries (the compiled plant bakes the vehicle and
#: the surface in; the wheel distance is the scenario's geometry, the knob its difference): after
#: a rebase the knob is relative to the rebased value; each maps the rebased (reported) offset to
#: the conversion knob -> reported value.
_BAKED = {
    "mass_delta": lambda off: (lambda k: off + k),
    "wheel_delta": lambda off: (lambda k: off + k),
    "tilt_x": lambda off: (lambda k: off + k),
    "tilt_y": lambda off: (lambda k: off + k),
    "inertia_xx": lambda off: (lambda k: (1 + off) * (1 + k) - 1),
    "inertia_yy": lambda off: (lambda k: (1 + off) * (1 + k) - 1),
    "inertia_zz": lambda off: (lambda k: (1 + off) * (1 + k) - 1),
}


#: Inverse of :data:`_BAKED`: baked offset -> (reported value -> knob).
_BAKED_INV = {
    "mass_delta": lambda off: (lambda r: r - off),
    "wheel_delta": lambda off: (lambda r: r - off),
    "tilt_x": lambda off: (lambda r: r - off),
    "tilt_y": lambda off: (lambda r: r - off),
    "inertia_xx": lambda off: (lambda r: (1 + r) / (1 + off) - 1),
    "inertia_yy": lambda off: (lambda r: (1 + r) / (1 + off) - 1),
    "inertia_zz": lambda off: (lambda r: (1 + r) / (1 + off) - 1),
}


def _nominal(orig: dict, p) -> float:
    """Reported nominal value of a parameter (the original model's)."""
    return 0.0 if p.knob in _BAKED else float(orig[p.knob])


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
    effects_ : list of dict
        {name, parameters, units, ci, nominal, pinned, confounded_with, identifiability, fit}.
    confounded_ : list of dict
        {round, selected, alternatives, held_out_cost, why}: named effects the held-out data
        cannot tell from other effects of the library.
    dropped_ : list of dict
        {name, round, why}: effects selected once and dropped (every parameter pinned).
    unconfirmed_ : list of dict
        {name, round, values, delta_bic, relative_improvement, total_channel_drop, max_channel_drop, why}: fully fitted
        candidates that the fit windows support but the held-out windows do not confirm (not named).
    nuisance_ : list of dict
        The nuisance estimates, same shape.
    gap_before_, gap_after_ : dict
        Held-out RMS gap per channel (channel units), nominal (with nuisance) and augmented.
    unexplained_ : list of dict
        {channel, ratio, regions}; empty when all is explained.
    outlier_windows_ : list of dict
        {start, t, regime, cost_over_median, worst_channel}: held-out windows that the augmented
        model predicts worse than 10x its median window (their cost counts logarithmically in the
        held-out scores: windows the model cannot predict, an impact a sample early, say).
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
    >>> [e["name"] for e in d.effects_]
    ['force_scale']
    >>> round(d.effects_[0]["parameters"]["z"], 2)  # the thrust along z_B is 5 % short
    0.95
    >>> bool(d.held_out_cost_["augmented"] < d.held_out_cost_["nominal"])
    True
    """

    def __init__(self, config: ModelConfig | None = None, candidates=None, horizon: int = 25, skip: int = 3,
                 max_windows: int = 60, split: float = 0.6, split_by: str = "regime", robust_held_out: bool = True,
                 min_improvement: float = 0.03,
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

    # --- steps ----------------------------------------------------------------------------------
    def windows(self, log: Log) -> tuple[np.ndarray, np.ndarray]:
        """Window starts (fitting, held out): non-overlapping, evenly thinned to ``max_windows``,
        split by time (per contact regime with ``split_by="regime"``); regimes in ``regimes_``.
        """
        T = log.n_samples
        first, last = self.warm, T - self.horizon - 1
        n_fit_min = 4
        if last - first < 2 * n_fit_min * self.horizon:
            raise DiscrepancyError(f"{log._where}: {T} samples; the workflow needs at least "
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

    def fit(self, log: Log) -> "Discrepancy":
        """Run the workflow on ``log``; results in the trailing-underscore attributes.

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
        cfg = self.config if self.config is not None else config_from_log(log)
        self.config_in_ = cfg
        planar = cfg.planar
        n = log.n_wheels
        for name in ("cmd_fx", "cmd_fy", "cmd_fz", "cmd_tx", "cmd_ty", "cmd_tz"):
            log.require(name, analysis="the discrepancy workflow")
        train_s, test_s = self.windows(log)
        sc = cfg.scenario()
        max_pdelay = (self.skip * int(round(1 / (float(log.meta["sample_rate_hz"]) * sc.dt))) - 1) * sc.dt
        lib = library(planar, n, max_pressure_delay=max_pdelay, wheel_distance=sc.geometry.wheel_distance)
        train = WindowPredictor(log, cfg, train_s, self.horizon, self.skip, self.warm, self.threads)
        test = WindowPredictor(log, cfg, test_s, self.horizon, self.skip, self.warm, self.threads)
        measured = measured_channels(log, planar)
        floors = {c: (RESOLUTION["att"] if c.startswith("att") else noise_floor(v, c)) for c, v in measured.items()}
        self.floors_ = floors
        self.nominal_knobs_ = dict(zip(train.knobs.names, train.knobs.nominal.tolist()))
        orig = self.nominal_knobs_
        m_eff = len(train_s) * len(measured)
        unknown = sorted(set(self.candidates or []) - set(lib))
        if unknown:
            raise DiscrepancyError(f"candidates: unknown effect(s) {unknown}; known: {sorted(lib)}")
        nuisance = [e for e in lib.values() if e.nuisance_key and e.nuisance_key in cfg.estimated]
        names = [e for e in (self.candidates or lib) if e in lib]
        pool = [lib[e] for e in names if lib[e].available and lib[e] not in nuisance]
        self.unavailable_ = [{"name": e.name, "why": e.why_not} for e in lib.values() if not e.available]
        values: dict[str, dict[str, float]] = {}  # effect -> {param: reported value}, cumulative
        state = {}
        held_tau: dict = {}  # "tau": the held-out window cost scale, set from the null model

        def rebase():
            """Predictors on the configuration with ``values`` folded in (baked effects exact)."""
            c = apply_effects(cfg, values) if values else cfg
            tr = WindowPredictor(log, c, train_s, self.horizon, self.skip, self.warm, self.threads)
            te = WindowPredictor(log, c, test_s, self.horizon, self.skip, self.warm, self.threads)
            state.update(cfg=c, train=tr, test=te, o_train=Objective(tr, floors),
                         o_test=Objective(te, floors, held_tau.get("tau")),
                         K=tr.knobs.nominal.copy(), baked=copy.deepcopy(values))
            return state["K"]

        def offset(e, p):
            """The reported value baked into the current predictors for a baked knob (else None)."""
            return state["baked"].get(e.name, {}).get(p.name) if p.knob in _BAKED else None

        def reported(fr, effects, K=None):
            """FitResult knob values and CIs -> reported values (relative to the original model)."""
            base = state["train"].knobs
            K = state["K"] if K is None else K
            out_v, out_ci = {}, {}
            for e in effects:
                out_v[e.name], out_ci[e.name] = {}, {}
                for p in e.parameters:
                    key = f"{e.name}.{p.name}"
                    k = fr.values.get(key, float(K[base.index(p.knob)]))
                    lo, hi = fr.ci.get(key, [np.nan, np.nan])
                    off = offset(e, p)
                    conv = (lambda x: x) if off is None else _BAKED[p.knob](off)
                    out_v[e.name][p.name], out_ci[e.name][p.name] = conv(k), [conv(lo), conv(hi)]
            return out_v, out_ci

        def knob_for(e, p, r):
            """The current predictors' knob value of parameter ``p`` that reports the value ``r``."""
            off = offset(e, p)
            return r if off is None else _BAKED_INV[p.knob](off)(r)

        def fit_pinned(K, effects, iterations, grid=False):
            """Fit the nuisance and ``effects`` jointly; pin to its nominal value every effect
            parameter whose CI contains it or that ends on a bound of its admissible range (no
            interior optimum: the data want a value the effect cannot take), refit the rest (warm
            start), until none does.

            Returns (fit, values, ci, pinned, K_fit); ``fit`` is None when nothing was left to fit.
            ``pinned`` maps "effect.param" to the CI it had when it was pinned (None, None on a
            bound); the fit's ``pinned_at_bound`` maps those pinned on a bound to the value they
            ran into.
            """
            kn = state["train"].knobs
            K0 = np.array(K, dtype=float)
            pinned: dict[str, list] = {}
            at_bound: dict[str, float] = {}
            fr = None
            for _ in range(1 + sum(len(e.parameters) for e in effects)):
                free = nuis_params + [(e, p) for e in effects for p in e.parameters
                                      if f"{e.name}.{p.name}" not in pinned]
                if not free:
                    fr = None
                    break
                fr = gauss_newton(state["o_train"], K0, free, iterations, grid=grid and not pinned)
                for k, val in fr.knobs.items():
                    K0[kn.index(k)] = val
                v, ci = reported(fr, effects, K0)
                new = [(e, p) for e in effects for p in e.parameters if f"{e.name}.{p.name}" not in pinned
                       and (ci[e.name][p.name][0] <= _nominal(orig, p) <= ci[e.name][p.name][1]
                            or f"{e.name}.{p.name}" in fr.at_bound)]
                if not new:
                    break
                for e, p in new:
                    key = f"{e.name}.{p.name}"
                    pinned[key] = ci[e.name][p.name]
                    if key in fr.at_bound:  # no CI: the curvature on a bound says nothing
                        at_bound[key], pinned[key] = v[e.name][p.name], [None, None]
                    K0[kn.index(p.knob)] = knob_for(e, p, _nominal(orig, p))
            if fr is None:
                return None, {}, {}, pinned, K0
            fr.pinned_at_bound = at_bound
            v, ci = reported(fr, nuisance + list(effects), K0)
            for key, c in pinned.items():
                en, pn = key.split(".")
                ci[en][pn] = c
            return fr, v, ci, pinned, K0

        def all_pinned(e, pinned):
            return all(f"{e.name}.{p.name}" in pinned for p in e.parameters)

        K = rebase()
        self.nuisance_ = []
        nuis_params = [(e, p) for e in nuisance for p in e.parameters]
        nuis_fit = None
        if nuis_params:
            # Started from the best of a coarse grid: the design defaults can be a factor 2 or
            # more off a real board, and the cost is not convex in the contact stiffness.
            nuis_fit = gauss_newton(state["o_train"], K, nuis_params, self.max_iterations, grid=True)
            v, _ = reported(nuis_fit, nuisance)
            values.update(v)
            K = rebase()
        null_values = copy.deepcopy(values)  # the null model: the nuisance fitted alone
        # Held-out window costs compressed above the current model's median window cost (set at
        # the start of every round: the candidates of a round are compared at one scale): a window
        # the model cannot predict at all does not decide the comparisons (robust_window_cost).
        def set_scale(K_):
            wc = state["o_test"].window_costs(K_[None])[0]
            held_tau["tau"] = state["o_test"].tau = float(np.median(wc)) if self.robust_held_out else None
            return float(np.sum(robust_window_cost(wc, held_tau["tau"]))), wc

        set_scale(K)
        tau0 = self.held_out_tau_ = held_tau["tau"]  # the null model's: the scale of held_out_cost_
        base_test = float(state["o_test"].cost(K[None])[0])
        cur_test, cur_train = base_test, float(state["o_train"].cost(K[None])[0])
        selected, tried, dropped, confounded = [], [], [], []
        frj = vj = cij = None
        pinj: dict = {}
        for rnd in range(self.max_effects):
            if rnd > 0:
                cur_test, _ = set_scale(K)  # this round's scale: the current model's median window
            ms_cur = state["o_test"].window_ms(K[None])[0]
            # The null candidate: the nuisance alone refitted from the current model, with the
            # same iterations as a candidate's full fit. A fully fitted candidate is compared with
            # it (nested models with the same nuisance freedom), not with the current model:
            # otherwise what the nuisance refit alone gains (the previous joint refit, pinned
            # parameters moved to nominal, stops short of the nuisance optimum) is credited to
            # whichever effect is fitted with it (a 1e-4 rad surface tilt, or a mass error,
            # "explaining" 40 % of the held-out cost left after a CoM offset and a pressure gain).
            null_train, null_test, ms_null = cur_train, cur_test, ms_cur
            # (Round 1 after a converged nuisance fit: the current model is the null model.)
            if nuis_params and not (rnd == 0 and nuis_fit.message == "converged"):
                fr0, _, _, _, K_null = fit_pinned(K, [], self.max_iterations)
                if fr0 is not None:
                    null_train = min(cur_train, float(fr0.cost))
                    null_test = min(cur_test, float(state["o_test"].cost(K_null[None])[0]))
                    mn, cn = state["o_test"].window_ms(K_null[None])[0]
                    ms_null = ({c: np.minimum(mn[c], ms_cur[0][c]) for c in mn}, np.minimum(cn, ms_cur[1]))
            # Screen every candidate with a short fit, then fit the most promising fully.
            screen = []
            for e in pool:
                if e in selected or e.name in {d_["name"] for d_ in dropped}:
                    continue
                fr = gauss_newton(state["o_train"], K, [(e, p) for p in e.parameters], self.screen_iterations,
                                  grid=rnd == 0)
                screen.append((fr.cost, e, fr))
            screen.sort(key=lambda item: item[0])
            passing, fits = [], {}
            for rank, (_, e, fr) in enumerate(screen):
                full = rank < self.n_full
                pinned = {}
                if full:
                    # Full fit jointly with the nuisance (the nuisance fitted without the effect is
                    # biased by it), with the parameters whose CI contains the nominal pinned.
                    fr, v, ci, pinned, Kc = fit_pinned(K, [e], self.max_iterations)
                    if fr is None:
                        v = {e.name: {p.name: _nominal(orig, p) for p in e.parameters}}
                        fr_cost, n_free, dead = cur_train, 0, []
                    else:
                        fr_cost, n_free, dead = fr.cost, len(e.parameters) - len(pinned), fr.dead
                else:
                    Kc = K.copy()
                    for k, val in fr.knobs.items():
                        Kc[state["train"].knobs.index(k)] = val
                    v, ci = reported(fr, [e])
                    fr_cost, n_free, dead = fr.cost, len(e.parameters), fr.dead
                ms = state["o_test"].window_ms(Kc[None])[0]
                tc = float(state["o_test"].cost(Kc[None])[0])
                # Reference: the null candidate for a full fit (nuisance refitted too), else the
                # current model (a screening fit leaves the nuisance as it is).
                if full:
                    ref_train, ref_test, ms_ref = null_train, null_test, ms_null
                else:
                    ref_train, ref_test, ms_ref = cur_train, cur_test, ms_cur
                bic = fr_cost + n_free * np.log(m_eff) - ref_train
                excl = [f"{e.name}.{p.name}" for p in e.parameters if f"{e.name}.{p.name}" not in pinned
                        and not (ci[e.name][p.name][0] <= _nominal(orig, p) <= ci[e.name][p.name][1])]
                rel = (ref_test - tc) / max(ref_test, 1e-300)
                drop = self._channel_drop(ms_ref, ms)
                total_drop = float(sum(drop.values()))  # net: channels made worse count against
                entry = {"round": rnd + 1, "name": e.name, "held_out_cost": tc, "relative_improvement": rel,
                         "channel_drop": max(drop, key=drop.get), "max_channel_drop": max(drop.values()),
                         "total_channel_drop": total_drop,
                         "delta_bic": float(bic), "reference_held_out_cost": ref_test,
                         "ci_excludes_nominal": excl, "pinned": sorted(pinned),
                         "values": v[e.name], "dead": dead, "fully_fitted": full, "selected": False}
                tried.append(entry)
                ok = (full and rel >= self.min_improvement and total_drop >= self.min_channel_drop and bic < 0
                      and excl)
                if ok:
                    passing.append(entry)
                    fits[e.name] = (e, tc, fr, entry, v, ci, pinned)
            if not passing:
                break
            # The best held-out cost decides; among the candidates the held-out data cannot tell
            # from it (within the significance margin), the information criterion does.
            tc_best = min(a["held_out_cost"] for a in passing)
            tie = [a for a in passing if a["held_out_cost"] - tc_best < self.min_improvement * a["held_out_cost"]]
            best = fits[min(tie, key=lambda a: a["delta_bic"])["name"]]
            e, tc, fr, entry, v, ci, pinned = best
            entry["selected"] = True
            if len(tie) > 1:
                entry["selected_by"] = "delta_bic among held-out ties"
            # Alternatives the held-out data cannot tell from the winner: they pass on their own,
            # and choosing the winner after them would not lower the held-out cost significantly.
            alts = [a["name"] for a in tie if a is not entry]
            entry["confounded_with"] = alts
            if alts:
                confounded.append({"round": rnd + 1, "selected": e.name, "alternatives": alts,
                                   "held_out_cost": {e.name: tc, **{a["name"]: a["held_out_cost"] for a in passing
                                                                    if a["name"] in alts}},
                                   "why": "held-out costs within the significance margin "
                                          f"({self.min_improvement:g} relative): the logged channels do not "
                                          "tell these effects apart"})
            selected.append(e)
            values.update(v)
            K = rebase()
            # Refit the nuisance and every selected effect jointly, on the model with them baked
            # in, warm-started from the candidate's fit, pinning what the data do not support;
            # twice the iterations, so that the next round screens against a converged model (a
            # candidate fit stopped short leaves a misfit that a force scale or mass error
            # "explains" on the fit windows, and the screening ranks them first).
            frj, vj, cij, pinj, _ = fit_pinned(K, selected, 2 * self.max_iterations)
            # An effect with every parameter pinned to nominal in the joint fit is dropped.
            for s_ in [s_ for s_ in selected if all_pinned(s_, pinj)]:
                selected.remove(s_)
                values.pop(s_.name, None)
                dropped.append({"name": s_.name, "round": rnd + 1,
                                "why": "every parameter's CI contains its nominal value in the joint refit"})
            if frj is not None:
                values.update({k: vj[k] for k in vj if k in {x.name for x in nuisance + selected}})
            K = rebase()
            cur_test = float(state["o_test"].cost(K[None])[0])
            cur_train = float(state["o_train"].cost(K[None])[0])
        self.candidates_ = tried
        self.dropped_ = dropped
        # The final model: restarted from the null model's nuisance (fitted alone, before any
        # effect) plus the named effects, and refitted jointly (with the same pinning), so that
        # the augmented model does not inherit what the rounds' refits left in the nuisance; the
        # model "before" is the null model itself (see below).
        self.effects_ = []
        self.final_fit_ = "null model (nothing named)"
        if selected and frj is not None:
            last_round = (copy.deepcopy(values), frj, vj, cij, pinj)
            values = {**copy.deepcopy(null_values), **{s_.name: values[s_.name] for s_ in selected}}
            K = rebase()
            # Twice the iterations: the null nuisance is biased by the missing effects and has
            # further to go than a round's warm-started refit.
            frj, vj, cij, pinj, K_fit = fit_pinned(K, selected, 2 * self.max_iterations, grid=True)
            costs = {"restart": None if frj is None else float(frj.cost), "last_round": float(last_round[1].cost)}
            if frj is None or frj.cost > last_round[1].cost * (1 + 1e-6):
                # The restart stopped short of the last round's joint fit (same model, same
                # windows): keep that one, the better optimum of the same problem.
                values, frj, vj, cij, pinj = last_round
                K = rebase()
                K_fit = K
                self.final_fit_ = ("last round's joint fit (the restart from the null nuisance ended higher: "
                                   f"training cost {costs['restart']:.6g} vs {costs['last_round']:.6g})")
            else:
                self.final_fit_ = ("restarted from the null model's nuisance plus the named effects (training cost "
                                   f"{costs['restart']:.6g}; last round's joint fit {costs['last_round']:.6g})")
            for s_ in [s_ for s_ in selected if frj is None or all_pinned(s_, pinj)]:
                selected.remove(s_)
                values.pop(s_.name, None)
                dropped.append({"name": s_.name, "round": "final",
                                "why": "every parameter's CI contains its nominal value in the final joint refit"})
            if frj is not None and selected:
                values.update({k: vj[k] for k in vj if k in {x.name for x in nuisance + selected}})
                self.effects_ = self._report(selected, vj, cij, frj, orig, pinj)
                self.nuisance_ = self._report(nuisance, vj, cij, frj, orig)
                K = K_fit
            else:
                values = copy.deepcopy(null_values)
                K = rebase()
            cur_test = float(state["o_test"].cost(K[None])[0])
        if not self.effects_:
            # Nothing named: the null model (the nuisance fitted alone) is the final one.
            values = copy.deepcopy(null_values)
            K = rebase()
            cur_test = base_test
            if nuis_params:
                self.nuisance_ = self._report(nuisance, values, {e.name: {p.name: nuis_fit.ci[f"{e.name}.{p.name}"]
                                                                           for p in e.parameters} for e in nuisance},
                                              nuis_fit, orig)
        names_sel = {e["name"] for e in self.effects_}
        self.confounded_ = [c for c in confounded if c["selected"] in names_sel]
        # Candidates the fit windows support (information criterion, a CI excluding the nominal
        # value) that the held-out windows do not confirm: typically an effect that only acts in
        # a regime the held-out part of the log does not visit (contact damping: touch-downs).
        last = {}
        for c in tried:
            if c["fully_fitted"] and c["name"] not in names_sel:
                last[c["name"]] = c
        def why_unconfirmed(c):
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

        self.unconfirmed_ = [
            {"name": c["name"], "round": c["round"], "values": c["values"], "delta_bic": c["delta_bic"],
             "relative_improvement": c["relative_improvement"], "total_channel_drop": c["total_channel_drop"],
             "max_channel_drop": c["max_channel_drop"], "ci_excludes_nominal": c["ci_excludes_nominal"],
             "why": why_unconfirmed(c)}
            for c in last.values() if c["delta_bic"] < 0 and c["ci_excludes_nominal"]
            and (c["relative_improvement"] < self.min_improvement or c["total_channel_drop"] < self.min_channel_drop)]
        for e in self.effects_:
            e["confounded_with"] = sorted({a for c in self.confounded_ if c["selected"] == e["name"]
                                           for a in c["alternatives"]})
        train, test = state["train"], state["test"]
        kn = train.knobs
        self.knobs_ = dict(zip(kn.names, K.tolist()))
        # Gaps before / after on the held-out windows.
        # "Before": the null model, the nominal one with the nuisance fitted alone (what the
        # workflow would predict without any effect); "after": the augmented model.
        cfg_before = apply_effects(cfg, null_values) if null_values else cfg
        test_before = WindowPredictor(log, cfg_before, test_s, self.horizon, self.skip, self.warm, self.threads)
        pb, pa = test_before.predict(test_before.knobs.nominal[None]), test.predict(K[None])
        self.config_before_ = cfg_before
        res_b = {c: r[0] for c, r in pb.residuals.items()}
        res_a = {c: r[0] for c, r in pa.residuals.items()}
        self.gap_before_, self.gap_after_ = gap_per_channel(res_b), gap_per_channel(res_a)
        self.units_ = {c: unit_of(c) for c in res_b}
        self.held_out_cost_ = {"nominal": float(Objective(test_before, floors, tau0).cost(
                                   test_before.knobs.nominal[None])[0]),
                               "nominal_first_nuisance": base_test,
                               "augmented": float(Objective(test, floors, tau0).cost(K[None])[0]),
                               "scale": tau0}
        self.values_ = values
        def window_cost(res):  # plain cost of each held-out window
            return sum(np.sum((res[ch] / floors[ch]) ** 2, axis=1) for ch in res)

        def weights(c):  # compressed / plain, at the model's own median window
            return window_weights(c, float(np.median(c)) if self.robust_held_out else None)

        cb, ca = window_cost(res_b), window_cost(res_a)
        self.localization_before_ = localize(log, res_b, pb.samples, floors, self.z_unexplained,
                                             window_weights=weights(cb))
        self.localization_after_ = localize(log, res_a, pa.samples, floors, self.z_unexplained,
                                            window_weights=weights(ca))
        med_a = float(np.median(ca))
        self.outlier_windows_ = [
            {"start": int(s_), "t": [float(log.t[s_]), float(log.t[min(s_ + self.horizon, log.n_samples - 1)])],
             "regime": self.regimes_[int(s_)], "cost_over_median": float(c_ / med_a),
             "worst_channel": max(res_a, key=lambda ch: float(np.sum((res_a[ch][w_] / floors[ch]) ** 2)))}
            for w_, (s_, c_) in enumerate(zip(test_s, ca)) if med_a > 0 and c_ > 10 * med_a]
        self.residuals_before_, self.residuals_after_, self.samples_ = res_b, res_a, pb.samples
        self.predicted_after_ = {c: v[0] for c, v in pa.predicted.items()}
        self.unexplained_ = []
        for c, ratio in self.localization_after_["overall"].items():
            if ratio > self.z_unexplained:
                where = [d["region"] for d in self.localization_after_["significant"] if d["channel"] == c][:3]
                self.unexplained_.append({"channel": c, "ratio": ratio, "gap": self.gap_after_[c],
                                          "unit": unit_of(c), "regions": where})
        self.config_ = apply_effects(cfg, values) if values else cfg.copy()
        self.windows_ = {"fit": train_s.tolist(), "held_out": test_s.tolist(), "horizon": self.horizon,
                         "skip": self.skip, "split_by": self.split_by,
                         "regimes": {r: {"fit": [s_ for s_ in train_s.tolist() if self.regimes_[s_] == r],
                                         "held_out": [s_ for s_ in test_s.tolist() if self.regimes_[s_] == r]}
                                     for r in REGIMES if r in self.regimes_.values()}}
        self.seconds_ = time.perf_counter() - t0
        self.log_ = log
        return self

    def _channel_drop(self, ref, cand) -> dict:
        """Per channel: decrease of the mean (residual / floor)^2 over the held-out windows from
        ``ref`` to ``cand`` (each ({channel: per-window means}, per-window costs)). With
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

    def _report(self, effects, values, ci, fr, orig, pinned=None) -> list[dict]:
        out = []
        pinned = pinned or {}
        for e in effects:
            keys = [f"{e.name}.{p.name}" for p in e.parameters]
            out.append({"name": e.name, "parameters": dict(values[e.name]), "units": e.units,
                        "ci": {p.name: list(ci.get(e.name, {}).get(p.name, [None, None])) for p in e.parameters},
                        "nominal": {p.name: _nominal(orig, p) for p in e.parameters},
                        "pinned": [p.name for p in e.parameters if f"{e.name}.{p.name}" in pinned],
                        "pinned_at_bound": {p.name: v for k, v in getattr(fr, "pinned_at_bound", {}).items()
                                            for p in e.parameters if k == f"{e.name}.{p.name}"},
                        # free parameters that end on a bound (nuisance: reported, not pinned)
                        "at_bound": {p.name: values[e.name][p.name] for p in e.parameters
                                     if f"{e.name}.{p.name}" in fr.at_bound},
                        "identifiability": {"dead": [k for k in fr.dead if k in keys],
                                            "correlated": [c for c in fr.correlated if c[0] in keys or c[1] in keys],
                                            "singular_values": fr.singular_values},
                        "fit": {"cost": fr.cost, "cost_start": fr.cost_start, "iterations": fr.iterations,
                                "message": fr.message}})
        return out

    def to_dict(self) -> dict:
        """The JSON of the CLI: effects, gap_before, gap_after, unexplained, and the details."""
        return {
            "effects": self.effects_, "gap_before": self.gap_before_, "gap_after": self.gap_after_,
            "unexplained": self.unexplained_, "units": self.units_, "noise_floor": self.floors_,
            "nuisance": self.nuisance_, "nuisance_note": (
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
            "seconds": self.seconds_,
            "method": ("multi-step-ahead prediction over short windows from measured states with the logged "
                       "command; Gauss-Newton with central finite-difference Jacobians (the contact plant is "
                       "not differentiable), casadi qrqp steps, cluster-robust CIs over windows"),
        }
