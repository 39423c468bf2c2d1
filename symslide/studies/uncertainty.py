"""Uncertainty-identification study: F_unc, tau_unc from FT sensor vs estimator, their sets and an AR(1) check."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from symslide.io.log import Log
from symslide.report import figures
from symslide.studies.force_angle import DEFAULT_LOG, load_log, study_command
from symslide.uncertainty import AXES, IdentifiedUncertainty, autocorrelation, contact_samples, identify

__all__ = [
    "NAME",
    "TITLE",
    "CSV_NAME",
    "AR1_SEED",
    "SETTLE_S",
    "hints",
    "extremes",
    "plot_uncertainties",
    "plot_ar1_check",
    "run",
]

NAME = "uncertainty"
TITLE = "Uncertainty identification (paper, fig:dis)"
#: The identified series, written into the study's folder for scenarios (``uncertainty.file``).
CSV_NAME = "uncertainty-series.csv"
#: Seed of the fresh AR(1) realization drawn for the model check.
AR1_SEED = 0
#: Settle time of the sensitivity variant (a few estimator time constants; not fitted to data), s.
SETTLE_S = 0.1

_LABELS = {"f_x": r"$F_{unc,x}$ [N]", "f_y": r"$F_{unc,y}$ [N]", "f_z": r"$F_{unc,z}$ [N]",
           "tau_x": r"$\tau_{unc,x}$ [N·m]", "tau_y": r"$\tau_{unc,y}$ [N·m]", "tau_z": r"$\tau_{unc,z}$ [N·m]"}
_BAND: figures.Band = {"color": "#9ecae1", "alpha": 0.55, "label": "1–99 % bounds"}


# --- numbers -----------------------------------------------------------------------------


def _lever(torque_bias: np.ndarray, f_z: float) -> list[float] | None:
    """Return R = (tau_y / F_z, -tau_x / F_z), the CoM offset the torques hint at.

    The offset at which an axial force F_z acting at the true CoM gives
    tau_unc = -r x (0, 0, F_z) about the nominal one.
    """
    if not np.isfinite(f_z) or abs(f_z) < 1e-9:
        return None
    return [float(torque_bias[1] / f_z), float(-torque_bias[0] / f_z)]


def hints(log: Log, unc: IdentifiedUncertainty) -> dict:
    """Return what the identified numbers hint at, computed from means under stated assumptions.

    These are hints, not identifications: each number is a ratio of means that a single
    mechanism would explain (a thrust-model error along z_B; a CoM offset acting through a
    lever), and the discrepancy workflow is what tests such mechanisms.

    Returns
    -------
    dict
        ``fz_error_mean_N``, ``ref_fz_mean_N``, ``fz_error_over_ref_fz`` (if ``ref_fz``);
        ``push_measured_N`` (-F_meas,z) and ``push_estimated_N`` (-F_est,z);
        ``com_offset_weight_lever_m`` (F_z = the weight along z_B, m g^B_z) and
        ``com_offset_contact_lever_m`` (F_z = the measured axial force F_meas,z), both
        r = (tau_y / F_z, -tau_x / F_z) from the torque bias; and, where the log has enough
        samples out of contact, the torque bias there and its weight-lever offset (a CoM offset
        acting through the weight shows the same torque bias in free flight).
    """
    used = unc.mask
    bias = unc.bias
    out: dict = {"fz_error_mean_N": float(bias[2])}
    if log.has("ref_fz"):
        ref = float(np.mean(log["ref_fz"][used]))
        out["ref_fz_mean_N"] = ref
        out["fz_error_over_ref_fz"] = float(bias[2] / ref) if abs(ref) > 1e-9 else None
    ft, est = log.wrench("ft"), log.wrench("est")
    out["push_measured_N"] = float(-ft[used, 2].mean())
    out["push_estimated_N"] = float(-est[used, 2].mean())
    # Weight in B: m R^T (0, 0, -g); its z component is -m g R_zz.
    weight_z = -log.mass * log.gravity * log.rotation()[:, 2, 2]
    out["weight_z_B_N"] = float(weight_z[used].mean())
    out["com_offset_weight_lever_m"] = _lever(bias[3:], float(weight_z[used].mean()))
    out["com_offset_contact_lever_m"] = _lever(bias[3:], float(ft[used, 2].mean()))
    contact, _ = contact_samples(log, unc.delta_F, "any")
    free = ~contact
    out["n_free_flight_samples"] = int(free.sum())
    if free.sum() >= 10:
        tau_free = unc.values_log[free, 3:].mean(axis=0)
        out["torque_bias_free_flight_Nm"] = tau_free.tolist()
        out["torque_bias_in_contact_Nm"] = bias[3:].tolist()
        out["com_offset_weight_lever_free_flight_m"] = _lever(tau_free, float(weight_z[free].mean()))
    return out


def extremes(unc: IdentifiedUncertainty) -> dict:
    """Per axis: the min and max of the samples used and when they occur."""
    out = {}
    for j, axis in enumerate(AXES):
        i_lo, i_hi = int(np.argmin(unc.values[:, j])), int(np.argmax(unc.values[:, j]))
        out[axis] = {"min": float(unc.values[i_lo, j]), "t_min_s": float(unc.t[i_lo]),
                     "max": float(unc.values[i_hi, j]), "t_max_s": float(unc.t[i_hi])}
    return out


def _variant(unc: IdentifiedUncertainty) -> dict:
    nm = unc.noise_model()
    return {"n_samples": unc.n_samples, "rule": unc.contact_rule, "mean": unc.bias.tolist(),
            "std": unc.std.tolist(), "phi": nm.phi.tolist(), "correlation_time_s": nm.correlation_time.tolist()}


# --- figures -----------------------------------------------------------------------------


def _robust_limits(values: np.ndarray, extra=()) -> tuple[float, float]:
    """Return axis limits from the 0.5-99.5 percentiles (and ``extra`` levels).

    A touchdown spike would otherwise flatten the rest.
    """
    lo, hi = np.nanpercentile(values, [0.5, 99.5])
    lo, hi = min(lo, *extra) if extra else lo, max(hi, *extra) if extra else hi
    pad = 0.12 * max(hi - lo, 1e-9)
    return lo - pad, hi + pad


def _used_on_log(unc: IdentifiedUncertainty) -> np.ndarray:
    """(T, 6) series over the log's samples with NaN where a sample was not used (line breaks)."""
    return np.where(unc.mask[:, None], unc.values_log, np.nan)


def _clip_note(ax, lo: float, hi: float, vmin: float, vmax: float, unit: str) -> None:
    parts = []
    if vmin < lo:
        parts.append(f"min {vmin:.3g} {unit}")
    if vmax > hi:
        parts.append(f"max {vmax:.3g} {unit}")
    if parts:
        ax.text(0.995, 0.04, "off scale: " + ", ".join(parts), transform=ax.transAxes, ha="right",
                va="bottom", fontsize=6.5, color="0.25",
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1.0})


def plot_uncertainties(unc: IdentifiedUncertainty, path: Path, quick: bool = False) -> str:
    """Return the paper's fig:dis: F_unc and tau_unc over time (used samples only), bias and bounds."""
    series = _used_on_log(unc)
    lower, upper = unc.bounds(0.01)
    lo_all, hi_all = unc.bounds()
    bias = unc.bias
    with figures.paper_style():
        fig, axes = figures.stacked_axes(6, row_height=1.25)
        for j, (ax, axis) in enumerate(zip(axes, AXES)):
            ax.axhspan(lower[j], upper[j], color=_BAND["color"], alpha=_BAND["alpha"], lw=0, zorder=0.5)
            ax.plot(unc.t_log, series[:, j], color="k", lw=0.6)
            ax.axhline(bias[j], color="C3", lw=0.9, ls="--")
            for level in (lo_all[j], hi_all[j]):
                ax.axhline(level, color="0.45", lw=0.6, ls=":")
            lo, hi = _robust_limits(unc.values[:, j], (lower[j], upper[j], bias[j]))
            ax.set_ylim(lo, hi)
            _clip_note(ax, lo, hi, lo_all[j], hi_all[j], "N" if j < 3 else "N·m")
            ax.set_ylabel(_LABELS[axis], fontsize=8)
        handles = [Line2D([], [], color="k", lw=0.6, label="identified (in contact)"),
                   Line2D([], [], color="C3", lw=0.9, ls="--", label="bias (mean)"),
                   Patch(facecolor=_BAND["color"], alpha=_BAND["alpha"], label=_BAND["label"]),
                   Line2D([], [], color="0.45", lw=0.6, ls=":", label="min / max")]
        fig.legend(handles=handles, loc="outside lower center", ncol=4)
        axes[0].set_xlim(unc.t[0], unc.t[-1])
        fig.suptitle("Measured force and torque uncertainties at the CoM, in B", fontsize=9)
        return figures.save_figure(fig, path, quick)


def plot_ar1_check(unc: IdentifiedUncertainty, path: Path, quick: bool = False,
                   seed: int = AR1_SEED, max_lag_s: float = 0.5) -> str:
    """Return a fresh AR(1) realization against the data: time series (same gaps) and autocorrelation."""
    model = unc.noise_model()
    t_grid, grid = unc.gridded()
    sample = model.sample(len(t_grid), rng=np.random.default_rng(seed))
    sample_gapped = np.where(np.isfinite(grid), sample, np.nan)
    max_lag = max(1, int(round(max_lag_s / unc.dt)))
    lags, acf_data = unc.autocorrelation(max_lag)
    acf_sample = autocorrelation(sample_gapped, max_lag)
    with figures.paper_style():
        fig = Figure(figsize=(7.0, 9.0), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(6, 2, squeeze=False, gridspec_kw={"width_ratios": [2.4, 1.0]})
        for j, axis in enumerate(AXES):
            ax_t, ax_c = axes[j]
            ax_t.plot(t_grid, sample_gapped[:, j], color="C0", lw=0.5, alpha=0.8, label="fresh AR(1) sample")
            ax_t.plot(t_grid, grid[:, j], color="k", lw=0.45, label="data")
            ax_t.set_ylim(*_robust_limits(np.concatenate([grid[:, j], sample_gapped[:, j]])))
            ax_t.set_ylabel(_LABELS[axis], fontsize=8)
            ax_c.plot(lags, acf_data[:, j], color="k", lw=0.9, label="data")
            ax_c.plot(lags, acf_sample[:, j], color="C0", lw=0.9, label="sample")
            ax_c.plot(lags, model.phi[j] ** np.arange(max_lag + 1), color="C3", lw=0.9, ls="--",
                      label="model φᵏ")
            ax_c.axhline(0.0, color="0.5", lw=0.5)
            ax_c.set_ylim(-0.5, 1.05)
            ax_c.set_title(f"φ = {model.phi[j]:.3f}, τ_c = {model.correlation_time[j]:.3g} s",
                           fontsize=7, loc="right")
            if j < 5:
                ax_t.tick_params(labelbottom=False)
                ax_c.tick_params(labelbottom=False)
        axes[-1, 0].set_xlabel("time [s]")
        axes[-1, 1].set_xlabel("lag [s]")
        for ax in axes[:, 0]:
            ax.sharex(axes[0, 0])
        for ax in axes[:, 1]:
            ax.sharex(axes[0, 1])
        axes[0, 0].set_xlim(t_grid[0], t_grid[-1])
        h_t, l_t = axes[0, 0].get_legend_handles_labels()
        h_c, l_c = axes[0, 1].get_legend_handles_labels()
        fig.legend(h_t[::-1] + h_c[2:], l_t[::-1] + l_c[2:], loc="outside lower center", ncol=3)
        fig.suptitle("Bias + AR(1) noise model: a fresh realization against the data", fontsize=9)
        return figures.save_figure(fig, path, quick)


# --- the study ---------------------------------------------------------------------------


def run(out_dir: Path, *, log_path: Path | None = None, quick: bool = False) -> dict:
    """Run the uncertainty identification: figures, the series CSV and the numbers.

    Parameters
    ----------
    out_dir : Path
        Folder for the figures and ``uncertainty-series.csv`` (created if needed).
    log_path : Path, optional
        Log with ``ft_*`` and ``est_*`` channels; the embedded virtual experiment by default.
    quick : bool
        Lower-resolution figures (the numbers are identical).

    Returns
    -------
    dict
        JSON-serializable: the ``IdentifiedUncertainty.to_dict`` summary (``per_axis``,
        ``bounds``, ``ellipsoid``, ``ar1``), ``n_samples_used``, ``contact_rule``, ``hints``,
        ``extremes``, ``variants`` (full contact only; first 0.1 s after each onset dropped),
        ``csv``, ``figures``, ``command``, ``notes``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = load_log(log_path)
    unc = identify(log)
    csv_path = unc.save_csv(out_dir / CSV_NAME)
    summary = unc.to_dict()
    variants = {"paper (any wheel in contact)": _variant(unc)}
    for label, kw in (("full contact only", {"wheels": "all"}),
                      (f"first {SETTLE_S:g} s after each contact onset dropped", {"settle": SETTLE_S})):
        try:
            variants[label] = _variant(identify(log, **kw))
        except ValueError as exc:  # too few samples under that rule
            variants[label] = {"error": str(exc)}
    figs = [plot_uncertainties(unc, out_dir / "uncertainty-series.png", quick),
            plot_ar1_check(unc, out_dir / "uncertainty-ar1-check.png", quick)]
    cov = summary["ellipsoid"]["empirical_coverage"]
    notes = [
        f"F_unc = F_meas - F_est, tau_unc = tau_meas + F_meas x p_ft - tau_est with p_ft = (0, 0, "
        f"-{unc.ft_offset:g}) m, in B at the nominal CoM; samples used: {unc.contact_rule} "
        f"({unc.n_samples} of {unc.t_log.size}).",
        f"Bounds: min/max of the samples used, and their 1-99 % quantiles. Ellipsoid: mean and "
        f"covariance with the chi-square(6) radius for 99 %; it holds {100 * cov:.1f} % of the "
        f"samples (below 99 % means heavier tails than a Gaussian).",
        "Noise model: bias plus per-axis AR(1) fitted by least squares on consecutive in-contact "
        "pairs; the AR(1) figure overlays a fresh realization (same gaps) and compares "
        "autocorrelations with the model's phi^k.",
        "Hints are ratios of means under a single assumed mechanism, not identifications: "
        "fz_error_over_ref_fz = mean F_unc,z / mean ref_fz; com_offset_*_lever_m = "
        "(tau_y / F_z, -tau_x / F_z) of the torque bias, with F_z the weight along z_B or the "
        "measured axial contact force.",
        f"{CSV_NAME}: t and the six columns f_x..tau_z of the samples used, as read by the "
        f"scenario key uncertainty.file (times as in the log).",
    ]
    result = {
        "log": str(log_path) if log_path is not None else f"embedded:{DEFAULT_LOG}",
        "n_samples_used": unc.n_samples,
        "contact_rule": unc.contact_rule,
        **summary,
        "hints": hints(log, unc),
        "extremes": extremes(unc),
        "variants": variants,
        "csv": csv_path.name,
        "notes": notes,
        "figures": figs,
        "command": study_command(NAME, out_dir, log_path, quick),
    }
    return result
