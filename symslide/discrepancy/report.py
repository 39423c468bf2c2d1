"""Figures and an HTML page of a discrepancy run."""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..output import atomic_write_text
from ..report.figures import paper_style, save_figure

__all__ = ["write_report", "figure_gaps", "figure_localization", "figure_residuals", "figure_candidates"]


def _figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_gaps(d, path: Path, quick: bool = False) -> str:
    """Held-out gap / noise floor per channel, before and after augmentation."""
    b, a = d.localization_before_["overall"], d.localization_after_["overall"]
    ch = list(b)
    with paper_style():
        fig = _figure(7.0, 2.6)
        ax = fig.subplots()
        x = np.arange(len(ch))
        ax.bar(x - 0.2, [b[c] for c in ch], 0.4, label="null model (nominal + nuisance)", color="tab:red")
        ax.bar(x + 0.2, [a[c] for c in ch], 0.4, label="augmented", color="tab:green")
        ax.axhline(d.z_unexplained, color="k", ls="--", lw=0.8, label="unexplained threshold")
        ax.axhline(1.0, color="0.5", ls=":", lw=0.8, label="noise floor")
        ax.set_yscale("log")
        ax.set_xticks(x, ch, rotation=45, ha="right")
        ax.set_ylabel("held-out gap / noise floor")
        ax.legend(fontsize=7)
        return save_figure(fig, path, quick)


def figure_localization(d, path: Path, quick: bool = False, which: str = "before") -> str:
    """Heat map: gap / noise floor per region (rows) and channel (columns)."""
    loc = d.localization_before_ if which == "before" else d.localization_after_
    table = loc["table"]
    regions = list(table)
    ch = list(next(iter(table.values()))) if table else []
    M = np.array([[table[r][c] for c in ch] for r in regions]) if table else np.zeros((1, 1))
    with paper_style():
        fig = _figure(7.0, 0.3 * len(regions) + 1.6)
        ax = fig.subplots()
        im = ax.imshow(np.log10(np.maximum(M, 1e-3)), aspect="auto", cmap="magma", vmin=-1, vmax=2)
        ax.set_xticks(range(len(ch)), ch, rotation=45, ha="right")
        ax.set_yticks(range(len(regions)), regions)
        for i in range(M.shape[0]):
            for j in range(M.shape[1]):
                if table and M[i, j] > loc["threshold"]:
                    ax.text(j, i, f"{M[i, j]:.0f}", ha="center", va="center", fontsize=6, color="w")
        fig.colorbar(im, ax=ax, label="log10 gap / floor")
        ax.set_title(f"where the model disagrees ({which}); numbers: significant (> {loc['threshold']:g})")
        return save_figure(fig, path, quick)


def figure_residuals(d, path: Path, quick: bool = False, n_channels: int = 4) -> str:
    """Held-out residuals over time of the worst channels, before and after."""
    ratio = d.localization_before_["overall"]
    worst = sorted(ratio, key=ratio.get, reverse=True)[:n_channels]
    t = d.log_.t[d.samples_]
    with paper_style():
        fig = _figure(7.0, 1.6 * len(worst) + 0.4)
        axes = np.atleast_1d(fig.subplots(len(worst), 1, sharex=True))
        for ax, c in zip(axes, worst):
            for w in range(t.shape[0]):
                ax.plot(t[w], d.residuals_before_[c][w], color="tab:red", lw=0.8,
                        label="nominal" if w == 0 else None)
                ax.plot(t[w], d.residuals_after_[c][w], color="tab:green", lw=0.8,
                        label="augmented" if w == 0 else None)
            ax.axhspan(-d.floors_[c], d.floors_[c], color="0.85", zorder=0)
            ax.set_ylabel(f"{c} [{d.units_[c]}]")
        axes[0].legend(fontsize=7, loc="upper right")
        axes[-1].set_xlabel("time [s] (held-out windows; grey: noise floor)")
        return save_figure(fig, path, quick)


def figure_candidates(d, path: Path, quick: bool = False) -> str:
    """Held-out relative improvement of every candidate, per selection round."""
    tried = d.candidates_
    rounds = sorted({c["round"] for c in tried}) or [1]
    with paper_style():
        fig = _figure(7.0, 1.9 * len(rounds) + 0.3)
        axes = np.atleast_1d(fig.subplots(len(rounds), 1))
        for ax, r in zip(axes, rounds):
            rows = [c for c in tried if c["round"] == r]
            names = [c["name"] for c in rows]
            vals = [max(c["relative_improvement"], -0.5) for c in rows]
            colors = ["tab:green" if c["selected"] else ("tab:blue" if c["fully_fitted"] else "0.6") for c in rows]
            ax.barh(range(len(rows)), vals, color=colors)
            ax.set_yticks(range(len(rows)), names, fontsize=6)
            ax.axvline(d.min_improvement, color="k", ls="--", lw=0.8)
            ax.set_title(f"round {r}: held-out relative improvement (green: selected, blue: fully fitted)")
        return save_figure(fig, path, quick)


def _table(rows: list[list], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _pin_note(effect: dict, p: str) -> str:
    if p in effect.get("pinned_at_bound", {}):
        return (f"pinned to nominal: its fit ran into {_fmt(effect['pinned_at_bound'][p])}, a bound of its "
                "admissible range (no interior optimum; another effect on the same channels?)")
    return "pinned to nominal (CI contains it)" if p in effect.get("pinned", []) else ""


def write_report(d, out_dir: Path, quick: bool = False, extra_note: str = "") -> dict:
    """Write the figures and ``index.html`` of a fitted :class:`Discrepancy` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs = [figure_gaps(d, out / "discrepancy-gaps.png", quick),
            figure_localization(d, out / "discrepancy-where.png", quick, "before"),
            figure_localization(d, out / "discrepancy-where-after.png", quick, "after"),
            figure_residuals(d, out / "discrepancy-residuals.png", quick),
            figure_candidates(d, out / "discrepancy-candidates.png", quick)]
    res = d.to_dict()
    eff_rows = [[e["name"], p, _fmt(v), e["units"][p], f"[{_fmt(e['ci'][p][0])}, {_fmt(e['ci'][p][1])}]",
                 _fmt(e["nominal"][p]), _pin_note(e, p)]
                for e in res["effects"] for p, v in e["parameters"].items()]
    conf = res.get("confounded", [])
    conf_html = (_table([[c["selected"], ", ".join(c["alternatives"]),
                          "; ".join(f"{k}: {_fmt(v)}" for k, v in c["held_out_cost"].items()), c["why"]]
                         for c in conf], ["named", "cannot be told from", "held-out cost", "why"])
                 if conf else "<p>No named effect has an alternative of the library that explains the held-out "
                 "data as well (within the significance margin).</p>")
    drop_html = (_table([[x["name"], x["round"], x["why"]] for x in res.get("dropped", [])],
                        ["effect", "round", "why dropped"]) if res.get("dropped") else "")
    unconf = res.get("unconfirmed", [])
    drop_html += (_table([[x["name"], "; ".join(f"{k} = {_fmt(v)}" for k, v in x["values"].items()),
                           _fmt(x["delta_bic"]), x["why"]] for x in unconf],
                         ["effect", "fitted values", "delta BIC (fit part)", "why not named"]) if unconf else "")
    nuis_rows = [[e["name"], p, _fmt(v), e["units"][p], f"[{_fmt(e['ci'][p][0])}, {_fmt(e['ci'][p][1])}]",
                  "on a bound of its admissible range: the CI means nothing" if p in e.get("at_bound", {}) else ""]
                 for e in res["nuisance"] for p, v in e["parameters"].items()]
    check_rows = [[c["effect"], c["parameter"], c["status"], _fmt(c["fitted"]), _fmt(c["direct"]),
                   "-" if c["direct_ci"] is None else f"[{_fmt(c['direct_ci'][0])}, {_fmt(c['direct_ci'][1])}]",
                   c["note"]] for c in res.get("nuisance_checks", [])]
    gap_rows = [[c, d.units_[c], _fmt(res["gap_before"][c]), _fmt(res["gap_after"][c]),
                 _fmt(res["gap_ratio_before"][c]), _fmt(res["gap_ratio_after"][c]),
                 f"{100 * (1 - res['gap_after'][c] / max(res['gap_before'][c], 1e-300)):.0f} %"]
                for c in res["gap_before"]]
    un = res["unexplained"]
    ident = res.get("identifiability", [])
    ident_html = (_table([[r["name"], p, _fmt(v), r["units"][p], f"[{_fmt(r['ci'][p][0])}, {_fmt(r['ci'][p][1])}]",
                           "-" if r["held_out_change"] is None else f"{100 * r['held_out_change']:+.1f} %",
                           r["verdict"], r["why"]] for r in ident for p, v in r["parameters"].items()],
                         ["effect", "parameter", "value", "unit", "95 % CI", "held-out change", "verdict", "why"])
                  if ident else "<p>No dynamics effect (actuator lag, delay, pressure delay) was in the search.</p>")
    parts = [
        "<!doctype html><meta charset='utf-8'><title>symslide discrepancy</title>",
        "<style>body{font-family:serif;max-width:60em;margin:auto}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:2px 6px;font-size:90%}</style>",
        f"<h1>Model gap: {html.escape(str(d.log_.path or 'log'))}</h1>",
        f"<p>{html.escape(res['method'])}. {html.escape(extra_note)}</p>",
        "<h2>Named effects</h2>",
        _table(eff_rows, ["effect", "parameter", "value", "unit", "95 % CI", "nominal", "note"]) if eff_rows else
        "<p>No effect: nothing in the library lowers the held-out gap significantly.</p>",
        "<h2>Confounded (what the data cannot tell apart)</h2>", conf_html, drop_html,
        "<h2>Identifiability of the dynamics effects</h2>",
        "<p>Each dynamics candidate not named, refitted on the selected model (its parameter alone): its value, "
        "the held-out cost change against the selected model (+ is worse) and why it is not named.</p>"
        + ident_html,
        "<h2>Unexplained</h2>",
        _table([[u["channel"], _fmt(u["ratio"]), _fmt(u["gap"]), u["unit"], "; ".join(u["regions"])] for u in un],
               ["channel", "gap / floor", "gap", "unit", "where"]) if un else "<p>Nothing: every channel's held-out "
        f"gap is below {d.z_unexplained:g} x its noise floor.</p>",
        "<h2>Nuisance parameters</h2>",
        f"<p>{html.escape(res['nuisance_note'])}</p>"
        + (f"<p>Surface estimated from the log ({res['surface_estimate']['samples']} samples): "
           f"{html.escape(res['surface_estimate']['how'])}.</p>" if res.get("surface_estimate") else "")
        + (_table(nuis_rows, ["effect", "parameter", "value", "unit", "95 % CI", "note"]) if nuis_rows else "")
        + (_table(check_rows, ["effect", "parameter", "check", "fitted", "direct", "direct 95 % CI", "why"])
           if check_rows else ""),
        "<h2>Held-out gap per channel</h2>",
        _table(gap_rows, ["channel", "unit", "RMS before", "RMS after", "/floor before", "/floor after", "shrink"]),
    ]
    parts += [f"<p><img src='{f}' style='max-width:100%'></p>" for f in figs]
    parts.append("<h2>Not in the search</h2>" + _table([[u["name"], u["why"]] for u in res["unavailable"]],
                                                        ["effect", "why"]))
    parts.append("<h2>All numbers</h2><pre>" + html.escape(json.dumps(_plain(res), indent=1)[:20000]) + "</pre>")
    atomic_write_text(out / "index.html", "\n".join(parts))
    return {"figures": figs, "page": str(out / "index.html")}


def _plain(v):
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v
