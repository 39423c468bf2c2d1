"""Design-guidelines study: the force-angle measure of the same wrench data on scaled end-effectors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from symslide.io.log import Log
from symslide.report import figures
from symslide.stability import force_angle, resultant_wrench
from symslide.studies import events
from symslide.studies.force_angle import (
    DEFAULT_LOG,
    Rules,
    load_log,
    pushing_phase,
    study_command,
)

__all__ = [
    "NAME",
    "TITLE",
    "WHEEL_DISTANCE_FACTORS",
    "TIP_HEIGHT_FACTORS",
    "design_variants",
    "sliding_window",
    "analyse",
    "plot_alpha",
    "run",
]

NAME = "design-guidelines"
TITLE = "Mechanical design guidelines: enlarging the support pattern (paper, fig:a_up)"

#: The paper's fig:a_up: r_d x {1, 2, 5} with h fixed, and h x {1, 1/2, 1/5} with r_d fixed.
WHEEL_DISTANCE_FACTORS = (1.0, 2.0, 5.0)
TIP_HEIGHT_FACTORS = (1.0, 0.5, 0.2)


def design_variants() -> dict[str, tuple[float, float]]:
    """Variant name -> (r_d factor, h factor); the nominal design appears once."""
    out = {"nominal": (1.0, 1.0)}
    out.update({f"{k:g}r_d": (k, 1.0) for k in WHEEL_DISTANCE_FACTORS if k != 1.0})
    out.update({f"h/{1 / k:g}": (1.0, k) for k in TIP_HEIGHT_FACTORS if k != 1.0})
    return out


def sliding_window(log: Log, threshold: float = 1e-6) -> tuple[tuple[float, float] | None, str]:
    """Return the sliding manoeuvre's time span, from the log's references, and where it came from.

    Sliding is where the reference velocity or acceleration has a component across z_B (along
    the surface) larger than ``threshold``; approach and retreat move along z_B only. Without
    references, the pushing phase stands in (stated in the returned source).
    """
    refs = [("ref_vx", "ref_vy", "ref_vz"), ("ref_ax", "ref_ay", "ref_az")]
    z_b = log.rotation()[:, :, 2]
    moving = np.zeros(log.n_samples, dtype=bool)
    used = []
    for cols in refs:
        if log.has(*cols):
            v = np.column_stack([log[c] for c in cols])
            across = v - np.sum(v * z_b, axis=1, keepdims=True) * z_b
            moving |= np.linalg.norm(across, axis=1) > threshold
            used.append(cols[0][:-1] + "*")
    idx = np.flatnonzero(moving)
    if len(idx):
        return (float(log.t[idx[0]]), float(log.t[idx[-1]])), f"references {', '.join(used)} across z_B"
    phase, source = pushing_phase(log)
    if not phase.any():
        return None, "no references and no pushing phase"
    t = log.t[phase]
    return (float(t[0]), float(t[-1])), f"no lateral references: pushing phase ({source})"


def analyse(log: Log, rules: Rules = Rules(), sliding: tuple[float, float] | None = None) -> dict:
    """Alpha (T,) per design variant and its numbers; see ``run``."""
    t = log.t
    phase, phase_source = pushing_phase(log, rules.delta_F)
    if sliding is None:
        sliding, sliding_source = sliding_window(log)
    else:
        sliding_source = "given"
    in_sliding = (t >= sliding[0]) & (t <= sliding[1]) if sliding is not None else phase
    # The paper keeps "the same acceleration and force data": one wrench, many geometries.
    f_r, m_r = resultant_wrench(log)
    base = log.geometry
    alpha, metrics = {}, {}
    for name, (kr, kh) in design_variants().items():
        geom = base.scaled(wheel_distance=kr, tip_height=kh)
        a = force_angle(geom.contact_points, f_r, m_r).alpha
        below = (a < 0) & phase
        alpha[name] = a
        metrics[name] = {
            "wheel_distance_factor": kr, "tip_height_factor": kh,
            "wheel_distance_m": geom.wheel_distance, "tip_height_m": geom.tip_height,
            "min_alpha": float(a[phase].min()) if phase.any() else None,
            "fraction_below_zero": float(below.sum() / max(phase.sum(), 1)),
            "n_tipover_intervals": int(len(events.events(below, rules.gap_samples(t), rules.min_samples))),
            "median_alpha_sliding": float(np.median(a[in_sliding])) if in_sliding.any() else None,
            "min_alpha_sliding": float(a[in_sliding].min()) if in_sliding.any() else None,
        }
    nominal = metrics["nominal"]["median_alpha_sliding"]
    for m in metrics.values():
        med = m["median_alpha_sliding"]
        m["median_gain_vs_nominal"] = float(med / nominal) if nominal and med is not None else None
    return {"t": t, "phase": phase, "phase_source": phase_source, "sliding": sliding,
            "sliding_source": sliding_source, "alpha": alpha, "metrics": metrics}


def plot_alpha(res: dict, path: Path, quick: bool = False) -> str:
    """Two panels like the paper's fig:a_up: alpha for r_d x {1, 2, 5}, then for h x {1, 1/2, 1/5}."""
    t, phase = res["t"], res["phase"]
    groups = [("nominal", *[n for n, (kr, _) in design_variants().items() if kr != 1.0]),
              ("nominal", *[n for n, (_, kh) in design_variants().items() if kh != 1.0])]
    labels = {n: ("$r_d$, $h$ (nominal)" if n == "nominal" else
                  f"${kr:g}\\,r_d$" if kr != 1.0 else f"$h/{1 / kh:g}$")
              for n, (kr, kh) in design_variants().items()}
    colors = ["k", "C0", "C2"]
    with figures.paper_style():
        fig, axes = figures.stacked_axes(2, row_height=2.4)
        for ax, group, title in zip(axes, groups, ["increasing $r_d$ (h fixed)", "reducing $h$ ($r_d$ fixed)"]):
            if res["sliding"] is not None:
                figures.shade_intervals(ax, [res["sliding"]], color="C7", alpha=0.08)
            for name, color in zip(group, colors):
                ax.plot(t[phase], res["alpha"][name][phase], color=color, lw=0.8, label=labels[name])
            ax.axhline(0.0, color="C3", lw=0.7, ls="--")
            stacked = np.concatenate([res["alpha"][n][phase] for n in group])
            lo, hi = np.percentile(stacked, [0.2, 99.9])
            lo = min(lo, -0.02)
            ax.set_ylim(lo - 0.08 * (hi - lo), hi + 0.08 * (hi - lo))
            ax.set_ylabel("α [N·m]")
            ax.set_title(title, loc="left")
            figures.legend_above(ax, ncol=3)
        axes[0].set_xlim(t[phase][0], t[phase][-1])
        fig.suptitle("Force-angle measure of the same wrench data on scaled end-effectors "
                     "(grey: sliding window)", fontsize=9)
        return figures.save_figure(fig, path, quick)


def run(out_dir: Path, *, log_path: Path | None = None, quick: bool = False,
        rules: Rules = Rules(), sliding: tuple[float, float] | None = None) -> dict:
    """Run the design-guidelines study: write its figure into ``out_dir`` and return its numbers.

    Parameters
    ----------
    out_dir : Path
        Folder for the figure (created if needed).
    log_path : Path, optional
        Log whose commanded wrench is re-evaluated; the embedded virtual experiment by default.
    quick : bool
        Lower-resolution figure (the numbers are identical).
    rules : Rules
        Event rules (as in the force-angle study).
    sliding : (float, float), optional
        Sliding window [s] for the median; derived from the log's references when None.

    Returns
    -------
    dict
        JSON-serializable numbers per variant; ``figures`` and ``command``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = load_log(log_path)
    res = analyse(log, rules, sliding)
    t, phase = res["t"], res["phase"]
    fig = plot_alpha(res, out_dir / "design-guidelines-alpha.png", quick)
    window = [float(x) for x in res["sliding"]] if res["sliding"] is not None else None
    notes = [
        "Same commanded wrench (f_r = f_a − g^B, m_r = τ_a) on each geometry; only r_d or h changes.",
        f"min alpha, fraction below zero and tip-over intervals over the pushing phase "
        f"({res['phase_source']}: t = {t[phase][0]:.2f} to {t[phase][-1]:.2f} s); intervals merged "
        f"across gaps <= {rules.merge_gap:g} s as in the force-angle study.",
        f"Sliding window for the medians ({res['sliding_source']}): "
        + (f"t = {window[0]:.2f} to {window[1]:.2f} s." if window else "none."),
    ]
    return {
        "log": str(log_path) if log_path is not None else f"embedded:{DEFAULT_LOG}",
        "pushing_phase_s": [float(t[phase][0]), float(t[phase][-1])] if phase.any() else None,
        "sliding_window_s": window,
        "sliding_window_source": res["sliding_source"],
        "variants": res["metrics"],
        "notes": notes,
        "figures": [fig],
        "command": study_command(NAME, out_dir, log_path, quick),
    }
