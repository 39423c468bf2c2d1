"""The model-gap workflow as an estimator: ``Discrepancy(...).fit(log)``.

1. Windows: non-overlapping prediction windows over the log; the first ``split`` of them (in
   time) fit, the rest are held out (a time-series split, never random).
2. Nuisance: configuration values the log's metadata does not give (contact stiffness, damping,
   friction of an unknown board) are fitted first and reported as nuisance, not as discoveries.
3. Gap before: per-channel held-out gap of the nominal model (plus nuisance), localized.
4. Greedy selection: every available effect of the library is fitted on the fitting windows and
   scored on the held-out ones; the best is added when it lowers the held-out cost by at least
   ``min_improvement`` (relative), lowers the information criterion (BIC with windows x channels
   as the effective sample size, because residuals inside a window are correlated) and has a
   parameter whose confidence interval excludes its nominal value. Repeat until nothing passes.
5. Final joint fit of nuisance and selected effects (CIs, identifiability), gap after, and
   "unexplained" for channels whose held-out gap is still above ``z_unexplained`` times their
   noise floor (with the regions where it lives), instead of forcing a fit.
"""

from __future__ import annotations

import time

import numpy as np

from ..io.log import Log
from .base import RESOLUTION, DiscrepancyError, ModelConfig, config_from_log, noise_floor, unit_of
from .effects import apply_effects, library
from .fit import Objective, gauss_newton
from .localize import gap_per_channel, localize
from .replay import WindowPredictor, measured_channels

__all__ = ["Discrepancy"]

#: Knobs that the compiled plant bakes in: after a rebase the knob is relative to the baked value;
#: each maps the baked (reported) offset to the conversion knob -> reported value.
_BAKED = {
    "mass_delta": lambda off: (lambda k: off + k),
    "tilt_x": lambda off: (lambda k: off + k),
    "tilt_y": lambda off: (lambda k: off + k),
    "inertia_xx": lambda off: (lambda k: (1 + off) * (1 + k) - 1),
    "inertia_yy": lambda off: (lambda k: (1 + off) * (1 + k) - 1),
    "inertia_zz": lambda off: (lambda k: (1 + off) * (1 + k) - 1),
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
        Fraction of the windows (the earliest) used for fitting.
    min_improvement : float
        Relative held-out cost decrease an effect must bring.
    min_channel_drop : float
        ... and the decrease of mean (residual / noise floor)^2 it must bring in at least one
        channel: a channel already explained down to its noise cannot be improved significantly.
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
        {name, parameters, units, ci, held_out_improvement, identifiability}.
    nuisance_ : list of dict
        The nuisance estimates, same shape.
    gap_before_, gap_after_ : dict
        Held-out RMS gap per channel (channel units), nominal (with nuisance) and augmented.
    unexplained_ : list of dict
        {channel, ratio, regions}; empty when all is explained.
    config_ : ModelConfig
        The augmented configuration.
    candidates_ : list of dict
        Every candidate tried in every round with its held-out cost.
    localization_before_, localization_after_ : dict
        :func:`~symslide.discrepancy.localize.localize` of the held-out residuals.
    """

    def __init__(self, config: ModelConfig | None = None, candidates=None, horizon: int = 25, skip: int = 3,
                 max_windows: int = 60, split: float = 0.6, min_improvement: float = 0.03,
                 min_channel_drop: float = 0.5, z_unexplained: float = 5.0, max_effects: int = 3,
                 max_iterations: int = 6, screen_iterations: int = 2, n_full: int = 3,
                 threads: int | None = None):
        if not 0.2 <= split <= 0.9:
            raise DiscrepancyError(f"split: the fitting fraction must be in [0.2, 0.9], got {split}")
        if horizon < skip + 2:
            raise DiscrepancyError(f"horizon: need at least skip + 2 = {skip + 2} samples, got {horizon}")
        self.config, self.candidates = config, None if candidates is None else list(candidates)
        self.horizon, self.skip, self.max_windows, self.split = int(horizon), int(skip), int(max_windows), split
        self.min_improvement, self.z_unexplained = min_improvement, z_unexplained
        self.max_effects, self.max_iterations, self.threads = max_effects, max_iterations, threads
        self.min_channel_drop, self.screen_iterations, self.n_full = min_channel_drop, screen_iterations, n_full
        self.warm = 20

    # --- steps ----------------------------------------------------------------------------------
    def windows(self, log: Log) -> tuple[np.ndarray, np.ndarray]:
        """Window starts (fitting, held out): non-overlapping, evenly thinned to ``max_windows``."""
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
        return starts[:n_fit], starts[n_fit:]

    def fit(self, log: Log) -> "Discrepancy":
        """Run the workflow on ``log``; results in the trailing-underscore attributes."""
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
        lib = library(planar, n, max_pressure_delay=max_pdelay)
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

        def rebase():
            """Predictors on the configuration with ``values`` folded in (baked effects exact)."""
            c = apply_effects(cfg, values) if values else cfg
            tr = WindowPredictor(log, c, train_s, self.horizon, self.skip, self.warm, self.threads)
            te = WindowPredictor(log, c, test_s, self.horizon, self.skip, self.warm, self.threads)
            state.update(cfg=c, train=tr, test=te, o_train=Objective(tr, floors), o_test=Objective(te, floors),
                         K=tr.knobs.nominal.copy(), evaluations=state.get("evaluations", 0))
            return state["K"]

        def reported(fr, effects):
            """FitResult knob values and CIs -> reported values (relative to the original model)."""
            base = state["train"].knobs
            out_v, out_ci = {}, {}
            for e in effects:
                out_v[e.name], out_ci[e.name] = {}, {}
                for p in e.parameters:
                    key = f"{e.name}.{p.name}"
                    k = fr.values.get(key, float(state["K"][base.index(p.knob)]))
                    lo, hi = fr.ci.get(key, [np.nan, np.nan])
                    off = values.get(e.name, {}).get(p.name) if p.knob in _BAKED else None
                    conv = (lambda x: x) if off is None else _BAKED[p.knob](off)
                    out_v[e.name][p.name], out_ci[e.name][p.name] = conv(k), [conv(lo), conv(hi)]
            return out_v, out_ci

        K = rebase()
        self.nuisance_ = []
        nuis_params = [(e, p) for e in nuisance for p in e.parameters]
        nuis_fit = None
        if nuis_params:
            nuis_fit = gauss_newton(state["o_train"], K, nuis_params, self.max_iterations)
            v, _ = reported(nuis_fit, nuisance)
            values.update(v)
            K = rebase()
        base_test = float(state["o_test"].cost(K[None])[0])
        cur_test, cur_train = base_test, float(state["o_train"].cost(K[None])[0])
        selected, tried = [], []
        for rnd in range(self.max_effects):
            ms_cur = state["o_test"].channel_ms(K[None])[0]
            # Screen every candidate with a short fit, then fit the most promising fully.
            screen = []
            for e in pool:
                if e in selected:
                    continue
                fr = gauss_newton(state["o_train"], K, [(e, p) for p in e.parameters], self.screen_iterations)
                screen.append((fr.cost, e, fr))
            screen.sort(key=lambda item: item[0])
            best = None
            for rank, (_, e, fr) in enumerate(screen):
                full = rank < self.n_full
                if full:
                    fr = gauss_newton(state["o_train"], K, [(e, p) for p in e.parameters], self.max_iterations)
                Kc = K.copy()
                for k, v in fr.knobs.items():
                    Kc[state["train"].knobs.index(k)] = v
                ms = state["o_test"].channel_ms(Kc[None])[0]
                tc = float(state["o_test"].cost(Kc[None])[0])
                bic = fr.cost + len(e.parameters) * np.log(m_eff) - cur_train
                v, ci = reported(fr, [e])
                excl = [f"{e.name}.{p.name}" for p in e.parameters
                        if not (ci[e.name][p.name][0] <= _nominal(orig, p) <= ci[e.name][p.name][1])]
                rel = (cur_test - tc) / max(cur_test, 1e-300)
                drop = {c: ms_cur[c] - ms[c] for c in ms}
                best_drop = max(drop.values())
                entry = {"round": rnd + 1, "name": e.name, "held_out_cost": tc, "relative_improvement": rel,
                         "channel_drop": max(drop, key=drop.get), "max_channel_drop": best_drop,
                         "delta_bic": float(bic), "ci_excludes_nominal": excl, "values": v[e.name],
                         "dead": fr.dead, "fully_fitted": full, "selected": False}
                tried.append(entry)
                ok = (full and rel >= self.min_improvement and best_drop >= self.min_channel_drop and bic < 0
                      and excl)
                if ok and (best is None or tc < best[1]):
                    best = (e, tc, fr, entry, v)
            if best is None:
                break
            e, tc, fr, entry, v = best
            entry["selected"] = True
            selected.append(e)
            values.update(v)
            K = rebase()
            # Refit the nuisance and every selected effect jointly, on the model with them baked in:
            # the nuisance fitted without the effect is biased by it.
            joint = nuis_params + [(s_, p) for s_ in selected for p in s_.parameters]
            frj = gauss_newton(state["o_train"], K, joint, self.max_iterations)
            vj, _ = reported(frj, nuisance + selected)
            values.update(vj)
            K = rebase()
            cur_test = float(state["o_test"].cost(K[None])[0])
            cur_train = float(state["o_train"].cost(K[None])[0])
        self.candidates_ = tried
        # Final joint fit of nuisance and selected effects, on the model with them baked in.
        final_params = nuis_params + [(e, p) for e in selected for p in e.parameters]
        self.effects_ = []
        if selected:
            fr = gauss_newton(state["o_train"], K, final_params, self.max_iterations)
            v, ci = reported(fr, nuisance + selected)
            K_new = K.copy()
            for k, val in fr.knobs.items():
                K_new[state["train"].knobs.index(k)] = val
            if float(state["o_test"].cost(K_new[None])[0]) <= cur_test:
                K = K_new
                cur_test = float(state["o_test"].cost(K[None])[0])
            else:
                v = {e.name: values[e.name] for e in nuisance + selected}
            self.effects_ = self._report(selected, v, ci, fr, orig)
            self.nuisance_ = self._report(nuisance, v, ci, fr, orig)
            values.update(v)
        elif nuis_fit is not None:
            v, ci = {}, {}
            self.nuisance_ = self._report(nuisance, values, {e.name: {p.name: nuis_fit.ci[f"{e.name}.{p.name}"]
                                                                       for p in e.parameters} for e in nuisance},
                                          nuis_fit, orig)
        train, test = state["train"], state["test"]
        kn = train.knobs
        self.knobs_ = dict(zip(kn.names, K.tolist()))
        # Gaps before / after on the held-out windows.
        # "Before": the nominal model with the final nuisance estimates (the shrink is the effects').
        nuis_values = {e.name: values[e.name] for e in nuisance if e.name in values}
        cfg_before = apply_effects(cfg, nuis_values) if nuis_values else cfg
        test_before = WindowPredictor(log, cfg_before, test_s, self.horizon, self.skip, self.warm, self.threads)
        pb, pa = test_before.predict(test_before.knobs.nominal[None]), test.predict(K[None])
        self.config_before_ = cfg_before
        res_b = {c: r[0] for c, r in pb.residuals.items()}
        res_a = {c: r[0] for c, r in pa.residuals.items()}
        self.gap_before_, self.gap_after_ = gap_per_channel(res_b), gap_per_channel(res_a)
        self.units_ = {c: unit_of(c) for c in res_b}
        self.held_out_cost_ = {"nominal": float(Objective(test_before, floors).cost(test_before.knobs.nominal[None])[0]),
                               "nominal_first_nuisance": base_test, "augmented": cur_test}
        self.values_ = values
        self.localization_before_ = localize(log, res_b, pb.samples, floors, self.z_unexplained)
        self.localization_after_ = localize(log, res_a, pa.samples, floors, self.z_unexplained)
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
                         "skip": self.skip}
        self.seconds_ = time.perf_counter() - t0
        self.log_ = log
        return self

    def _report(self, effects, values, ci, fr, orig) -> list[dict]:
        out = []
        for e in effects:
            keys = [f"{e.name}.{p.name}" for p in e.parameters]
            out.append({"name": e.name, "parameters": dict(values[e.name]), "units": e.units,
                        "ci": {p.name: list(ci.get(e.name, {}).get(p.name, [None, None])) for p in e.parameters},
                        "nominal": {p.name: _nominal(orig, p) for p in e.parameters},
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
            "significant_before": self.localization_before_["significant"][:20],
            "significant_after": self.localization_after_["significant"][:20],
            "gap_ratio_before": self.localization_before_["overall"],
            "gap_ratio_after": self.localization_after_["overall"],
            "seconds": self.seconds_,
            "method": ("multi-step-ahead prediction over short windows from measured states with the logged "
                       "command; Gauss-Newton with central finite-difference Jacobians (the contact plant is "
                       "not differentiable), casadi qrqp steps, cluster-robust CIs over windows"),
        }
