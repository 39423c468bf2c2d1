"""Force-angle study: the measure over a log and its tip-over predictions against true contact losses."""

from __future__ import annotations

import shlex
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

import symslide
from symslide.geometry import EndEffector
from symslide.io.log import Log, read_log
from symslide.report import figures
from symslide.stability import contact_mask, force_angle, resultant_wrench
from symslide.studies import events

__all__ = [
    "NAME",
    "TITLE",
    "DEFAULT_LOG",
    "VARIANTS",
    "Rules",
    "default_log_path",
    "load_log",
    "study_command",
    "alpha_series",
    "attitude_deg",
    "body_acceleration",
    "pushing_phase",
    "true_contact_losses",
    "predicted_tipovers",
    "evaluate",
    "analyse",
    "plot_measure",
    "plot_variants",
    "run",
]

NAME = "force-angle"
TITLE = "Force-angle tip-over stability measure (paper, fig:measure)"
DEFAULT_LOG = "push-and-slide-1.csv"

#: Resultant-wrench variants scored side by side: name -> ``inertial`` flag of resultant_wrench.
VARIANTS = {"commanded": False, "dalembert": True}
_VARIANT_LABELS = {"commanded": "paper: f_r = f_a − g^B, m_r = τ_a",
                   "dalembert": "d'Alembert: measured inertia taken out"}


@dataclass(frozen=True)
class Rules:
    """How events are formed and scored; fixed before looking at any result, not tuned.

    Attributes
    ----------
    delta_F : float
        Contact margin δ_F, N: a wheel is in contact while its true normal force is >= δ_F.
    tolerance : float
        Time tolerance of the event-level scores, s.
    merge_gap : float
        Runs of a boolean series (alpha < 0, or a contact loss) separated by at most this long
        form one event, s. Applied identically to prediction and truth.
    min_samples : int
        Events spanning fewer samples (after merging) are dropped; 1 keeps every event.
    """

    delta_F: float = 1.0
    tolerance: float = 0.2
    merge_gap: float = 0.1
    min_samples: int = 1

    def gap_samples(self, t: np.ndarray) -> int:
        """``merge_gap`` in samples at the log's median sample period."""
        return int(np.floor(self.merge_gap / float(np.median(np.diff(t))) + 1e-9))


# --- inputs ----------------------------------------------------------------------------


def default_log_path() -> Path:
    """Return the embedded virtual experiment (a copy of the shared one) shipped in ``symslide/data``."""
    return Path(symslide.__file__).parent / "data" / DEFAULT_LOG


def load_log(log_path: Path | None = None) -> Log:
    """Read ``log_path``, or the embedded default log when it is None."""
    return read_log(default_log_path() if log_path is None else log_path)


def study_command(name: str, out_dir: Path, log_path: Path | None, quick: bool) -> str:
    """Return the CLI command that regenerates a study's figures and numbers."""
    parts = ["symslide", "study", name, "--out", str(out_dir)]
    if log_path is not None:
        parts += ["--log", str(log_path)]
    if quick:
        parts.append("--quick")
    return shlex.join(parts)


# --- signals ---------------------------------------------------------------------------


def alpha_series(log: Log, geometry: EndEffector | None = None, inertial: bool = False) -> np.ndarray:
    """Alpha (T,) of the log's resultant wrench on ``geometry`` (default: the log's own)."""
    geometry = log.geometry if geometry is None else geometry
    return force_angle(geometry.contact_points, *resultant_wrench(log, inertial=inertial)).alpha


def attitude_deg(log: Log) -> np.ndarray:
    """(T, 2) rotation about x_B and y_B in degrees (roll and pitch of the Z-Y-X Euler angles).

    At the nominal pushing attitude B is aligned with W, so these are the tilts the paper plots.
    """
    R = log.rotation()
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))
    return np.rad2deg(np.column_stack([roll, pitch]))


def body_acceleration(log: Log) -> np.ndarray:
    """(T, 3) linear acceleration of the nominal CoM in B: d/dt of the world velocity, rotated."""
    a_world = np.gradient(log.velocity(), log.t, axis=0)
    return np.einsum("tji,tj->ti", log.rotation(), a_world)


def pushing_phase(log: Log, delta_F: float = 1.0) -> tuple[np.ndarray, str]:
    """Return samples where a contact is established, and how that was decided.

    With ground truth: from the first sample with every wheel in contact to the last with any
    wheel in contact. Otherwise, where ``ref_fz`` > 0; otherwise the whole log.
    """
    n = log.n_samples
    if log.has(*(f"true_fn_{i}" for i in range(1, log.n_wheels + 1))):
        mask = contact_mask(log.normal_forces(true=True), delta_F)
        full, some = np.flatnonzero(mask.all(axis=1)), np.flatnonzero(mask.any(axis=1))
        phase = np.zeros(n, dtype=bool)
        if len(full):
            phase[full[0]:some[-1] + 1] = True
        return phase, "true_fn: first full contact to last contact"
    if log.has("ref_fz"):
        pushing = np.flatnonzero(log["ref_fz"] > 0)
        phase = np.zeros(n, dtype=bool)
        if len(pushing):
            phase[pushing[0]:pushing[-1] + 1] = True
        return phase, "ref_fz > 0 (no ground truth)"
    return np.ones(n, dtype=bool), "whole log (no ground truth, no ref_fz)"


def true_contact_losses(log: Log, delta_F: float = 1.0) -> tuple[np.ndarray, np.ndarray] | None:
    """Ground-truth contact losses (T,) and samples with some contact (T,), or None without truth.

    A loss is a sample after the first full contact where some wheel's true normal force is
    below δ_F while at least one wheel is still in contact (the vehicle is still pushing).
    """
    names = [f"true_fn_{i}" for i in range(1, log.n_wheels + 1)]
    if not log.has(*names):
        return None
    mask = contact_mask(log.normal_forces(true=True), delta_F)
    full = np.flatnonzero(mask.all(axis=1))
    after = np.zeros(log.n_samples, dtype=bool)
    if len(full):
        after[full[0]:] = True
    some = np.asarray(mask.any(axis=1))
    return after & some & ~mask.all(axis=1), some


def predicted_tipovers(alpha: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Alpha < 0 inside the pushing phase: outside it there is no support polygon to tip over."""
    return (np.asarray(alpha) < 0) & phase


# --- scoring ---------------------------------------------------------------------------


def evaluate(t: np.ndarray, predicted: np.ndarray, truth: np.ndarray | None,
             scored: np.ndarray, rules: Rules) -> dict:
    """Event and sample scores of a predicted mask against a true one, with the rules applied.

    ``scored`` marks the samples the sample-level confusion counts use; event spans are formed
    from the masks as given. Without truth only the prediction's own numbers are returned.
    """
    gap = rules.gap_samples(t)
    pred_iv = events.events(predicted, gap, rules.min_samples)
    out = {"n_predicted_raw": int(len(events.intervals_from_mask(predicted))),
           "n_predicted": int(len(pred_iv))}
    if truth is None:
        return out
    true_iv = events.events(truth, gap, rules.min_samples)
    scores = events.event_scores(events.interval_times(pred_iv, t),
                                 events.interval_times(true_iv, t), rules.tolerance)
    out.update(scores)
    out.update({f"sample_{k}": v for k, v in events.sample_scores(predicted, truth, scored).items()})
    return out


def _alpha_numbers(t: np.ndarray, alpha: np.ndarray, phase: np.ndarray) -> dict:
    dt = _dt(t)
    below = (alpha < 0) & phase
    return {
        "min_alpha": float(alpha[phase].min()) if phase.any() else None,
        "t_min_alpha": float(t[phase][np.argmin(alpha[phase])]) if phase.any() else None,
        "time_below_zero_s": float(dt[below].sum()),
        "fraction_below_zero": float(below.sum() / max(phase.sum(), 1)),
        "n_below_zero_outside_phase": int(((alpha < 0) & ~phase).sum()),
    }


def analyse(log: Log, rules: Rules = Rules()) -> dict:
    """Everything the study computes, as arrays and numbers (see ``run`` for the JSON part).

    Returns
    -------
    dict
        ``t``, ``phase``, ``phase_source``, ``truth`` (mask or None), ``some_contact``,
        ``alpha`` / ``predicted`` / ``metrics`` per variant, ``true_spans`` and
        ``predicted_spans`` (time spans per variant), ``attitude_deg``, ``acc_body``.
    """
    t = log.t
    phase, phase_source = pushing_phase(log, rules.delta_F)
    found = true_contact_losses(log, rules.delta_F)
    truth, some = found if found is not None else (None, None)
    # No wheel in contact is neither a loss nor a stable contact: not scored sample-wise.
    scored = phase & some if some is not None else phase
    gap = rules.gap_samples(t)
    res: dict[str, Any] = {"t": t, "phase": phase, "phase_source": phase_source, "truth": truth,
           "some_contact": some, "alpha": {}, "predicted": {}, "metrics": {},
           "predicted_spans": {}, "attitude_deg": attitude_deg(log), "acc_body": body_acceleration(log)}
    res["true_spans"] = (events.interval_times(events.events(truth, gap, rules.min_samples), t)
                         if truth is not None else np.zeros((0, 2)))
    for name, inertial in VARIANTS.items():
        alpha = alpha_series(log, inertial=inertial)
        pred = predicted_tipovers(alpha, phase)
        res["alpha"][name], res["predicted"][name] = alpha, pred
        res["predicted_spans"][name] = events.interval_times(events.events(pred, gap, rules.min_samples), t)
        res["metrics"][name] = {**_alpha_numbers(t, alpha, phase),
                                **evaluate(t, pred, truth, scored, rules)}
    if truth is not None and some is not None:  # both or neither
        res["n_true_loss_raw"] = int(len(events.intervals_from_mask(truth)))
        res["n_true_loss"] = int(len(res["true_spans"]))
        res["n_unscored_no_contact"] = int((phase & ~some).sum())
        # Dense truth makes event precision easy: this is what random predictions would score.
        res["chance_precision"] = events.coverage(res["true_spans"], t, rules.tolerance, phase)
    return res


# --- figures ---------------------------------------------------------------------------


def _alpha_limits(alpha: np.ndarray, phase: np.ndarray) -> tuple[float, float]:
    """Robust y-limits: a few contact-impact spikes would otherwise flatten the sliding phase."""
    a = alpha[phase] if phase.any() else alpha
    lo, hi = np.percentile(a, [0.5, 99.9])
    lo, hi = min(lo, -0.02), max(hi, 0.02)
    pad = 0.08 * (hi - lo)
    return lo - pad, hi + pad


def _alpha_panel(ax, res: dict, variant: str) -> None:
    t, alpha, phase = res["t"], res["alpha"][variant], res["phase"]
    figures.shade_intervals(ax, res["true_spans"], color=figures.TRUE_BAND["color"],
                            alpha=figures.TRUE_BAND["alpha"])
    figures.shade_intervals(ax, res["predicted_spans"][variant], color=figures.PREDICTED_BAND["color"],
                            alpha=figures.PREDICTED_BAND["alpha"], ymin=0.0, ymax=1.0, zorder=0.6)
    ax.plot(t, alpha, color="k", lw=0.8, label="α")
    ax.axhline(0.0, color="C3", lw=0.7, ls="--")
    unscored = events.interval_times(events.intervals_from_mask(~phase), t)
    for t0, t1 in unscored:
        ax.axvspan(t0, t1, facecolor="none", hatch="////", edgecolor="0.75", lw=0, zorder=0.4)
    lo, hi = _alpha_limits(alpha, phase)
    ax.set_ylim(lo, hi)
    if alpha.min() < lo:
        ax.text(0.995, 0.03, f"clipped: min α = {alpha[phase].min():.2f} N·m", transform=ax.transAxes,
                ha="right", va="bottom", fontsize=7, color="0.3")
    ax.set_ylabel("α [N·m]")


def plot_measure(res: dict, path: Path, quick: bool = False) -> str:
    """Return the paper's fig:measure: alpha with bands, attitude about x_B/y_B, acceleration in x_B/y_B."""
    with figures.paper_style():
        fig, (ax_a, ax_r, ax_acc) = figures.stacked_axes(3, row_height=2.0)
        _alpha_panel(ax_a, res, "commanded")
        handles = [ax_a.lines[0], *figures.band_legend_handles(figures.PREDICTED_BAND, figures.TRUE_BAND)]
        figures.legend_above(ax_a, handles=handles, ncol=3)
        t, phase = res["t"], res["phase"]
        for ax in (ax_r, ax_acc):
            figures.shade_intervals(ax, res["true_spans"], color=figures.TRUE_BAND["color"],
                                    alpha=figures.TRUE_BAND["alpha"])
        figures.plot_series(ax_r, t, res["attitude_deg"], ["about $x_B$", "about $y_B$"],
                            "attitude [deg]", colors=["C0", "C1"])
        figures.legend_above(ax_r, ncol=2)
        ax_r.set_ylim(*_robust_limits(res["attitude_deg"][phase] if phase.any() else res["attitude_deg"]))
        figures.plot_series(ax_acc, t, res["acc_body"][:, :2], ["along $x_B$", "along $y_B$"],
                            "acceleration [m/s²]", colors=["C0", "C1"], lw=0.7)
        figures.legend_above(ax_acc, ncol=2)
        ax_a.set_xlim(t[0], t[-1])
        fig.suptitle("Force-angle stability measure, attitude and acceleration", fontsize=9)
        return figures.save_figure(fig, path, quick)


def plot_variants(res: dict, path: Path, quick: bool = False) -> str:
    """Alpha and its predictions for each resultant-wrench variant, against the same truth."""
    with figures.paper_style():
        fig, axes = figures.stacked_axes(len(VARIANTS), row_height=2.0)
        for ax, name in zip(axes, VARIANTS):
            _alpha_panel(ax, res, name)
            m = res["metrics"][name]
            score = ""
            if "precision" in m:
                score = f"  (precision {_fmt(m['precision'])}, recall {_fmt(m['recall'])})"
            ax.set_title(f"{_VARIANT_LABELS[name]}{score}", loc="left", fontsize=8)
        handles = [axes[0].lines[0], *figures.band_legend_handles(figures.PREDICTED_BAND, figures.TRUE_BAND)]
        # One legend for the figure: the panels' left titles take the space above each panel.
        fig.legend(handles=handles, loc="outside upper right", ncol=3)
        axes[0].set_xlim(res["t"][0], res["t"][-1])
        return figures.save_figure(fig, path, quick)


def _robust_limits(values: np.ndarray) -> tuple[float, float]:
    """Limits from the 0.5-99.5 percentiles: the pushing phase's small tilts stay readable."""
    lo, hi = np.percentile(values, [0.5, 99.5])
    pad = 0.1 * max(hi - lo, 1e-6)
    return lo - pad, hi + pad


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.2f}"


# --- the study -------------------------------------------------------------------------


def run(out_dir: Path, *, log_path: Path | None = None, quick: bool = False,
        rules: Rules = Rules()) -> dict:
    """Run the force-angle study: write its figures into ``out_dir`` and return its numbers.

    Parameters
    ----------
    out_dir : Path
        Folder for the figures (created if needed).
    log_path : Path, optional
        Log to analyse; the embedded virtual experiment by default.
    quick : bool
        Lower-resolution figures (the numbers are identical).
    rules : Rules
        Event and scoring rules.

    Returns
    -------
    dict
        JSON-serializable numbers; ``figures`` (file names in ``out_dir``) and ``command``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = load_log(log_path)
    res = analyse(log, rules)
    t, phase = res["t"], res["phase"]
    notes = [
        f"Pushing phase ({res['phase_source']}): t = {_span(t, phase)}; alpha < 0 outside it is "
        f"not a prediction (no support polygon yet).",
        f"Events: runs of the boolean series separated by <= {rules.merge_gap:g} s are merged "
        f"({rules.gap_samples(t)} samples), events shorter than {rules.min_samples} sample(s) "
        f"dropped; the same rule for prediction and truth.",
    ]
    if res["truth"] is None:
        notes.append("No true_fn_* columns in this log: ground-truth metrics (precision, recall, "
                     "confusion counts) skipped.")
    else:
        notes.append(
            f"Truth: after the first full contact, some true normal force < δ_F = {rules.delta_F:g} N "
            f"while another wheel is in contact. A predicted event is a true positive if it overlaps "
            f"a true event dilated by ±{rules.tolerance:g} s; recall is the fraction of true events "
            f"overlapped by a dilated predicted event. Samples with no wheel in contact "
            f"({res['n_unscored_no_contact']}) are left out of the sample-level counts. "
            f"chance_precision: the fraction of the pushing phase within ±{rules.tolerance:g} s of a "
            f"true event, i.e. the event precision of predictions at random times.")
    figs = [plot_measure(res, out_dir / "force-angle-measure.png", quick),
            plot_variants(res, out_dir / "force-angle-variants.png", quick)]
    result = {
        "log": str(log_path) if log_path is not None else f"embedded:{DEFAULT_LOG}",
        "n_samples": int(log.n_samples),
        "duration_s": float(t[-1] - t[0]),
        "rules": {**asdict(rules), "merge_gap_samples": rules.gap_samples(t)},
        "pushing_phase_s": [float(t[phase][0]), float(t[phase][-1])] if phase.any() else None,
        "truth_available": res["truth"] is not None,
        "tolerance_s": rules.tolerance,
        "variants": res["metrics"],
    }
    if res["truth"] is not None:
        result.update({"n_true_loss": res["n_true_loss"], "n_true_loss_raw": res["n_true_loss_raw"],
                       "true_loss_time_s": float(_dt(t)[res["truth"]].sum()),
                       "chance_precision": res["chance_precision"]})
    result.update(notes=notes, figures=figs, command=study_command(NAME, out_dir, log_path, quick))
    return result


def _dt(t: np.ndarray) -> np.ndarray:
    """Each sample stands for one period (the last one for the period before it)."""
    return np.diff(t, append=t[-1] + (t[-1] - t[-2]))


def _span(t: np.ndarray, mask: np.ndarray) -> str:
    return f"{t[mask][0]:.2f} to {t[mask][-1]:.2f} s" if mask.any() else "empty"
