"""Plotting helpers shared by the studies: paper-style stacked time series with interval bands."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence, TypedDict

import numpy as np
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from ..output import save_figure as atomic_save_figure

if TYPE_CHECKING:
    from matplotlib.typing import RcKeyType

__all__ = [
    "Band",
    "PAPER_RC",
    "PREDICTED_BAND",
    "TRUE_BAND",
    "paper_style",
    "stacked_axes",
    "shade_intervals",
    "plot_series",
    "band_legend_handles",
    "legend_above",
    "save_figure",
]

# Close to the paper's figures: serif text, thin lines, light grid, a column-wide layout.
PAPER_RC: dict[RcKeyType, Any] = {
    "font.family": "serif",
    "font.serif": ["DejaVu Serif"],
    "mathtext.fontset": "dejavuserif",
    "font.size": 9,
    "axes.labelsize": 9,
    "axes.titlesize": 9,
    "legend.fontsize": 7.5,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "lines.linewidth": 1.0,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.5,
    "axes.linewidth": 0.6,
    "legend.frameon": False,
}

# The paper's fig:measure: predicted tip-overs as yellow rectangles, observed ones shaded grey.
class Band(TypedDict):
    """The style of an interval band: its colour, opacity and legend label."""

    color: str
    alpha: float
    label: str


PREDICTED_BAND: Band = {"color": "#f2d024", "alpha": 0.45, "label": "predicted tip-over (α < 0)"}
TRUE_BAND: Band = {"color": "0.35", "alpha": 0.25, "label": "true contact loss"}


@contextmanager
def paper_style() -> Iterator[None]:
    """Apply the paper-like rc settings for the duration of the block only."""
    with rc_context(PAPER_RC):
        yield


def stacked_axes(n_rows: int, width: float = 7.0, row_height: float = 1.9,
                 height_ratios: Sequence[float] | None = None) -> tuple[Figure, list]:
    """Return a figure with ``n_rows`` panels sharing the time axis (no pyplot, hence no GUI backend)."""
    fig = Figure(figsize=(width, row_height * n_rows), layout="constrained")
    FigureCanvasAgg(fig)  # render with Agg whatever backend pyplot may be set to elsewhere
    axes = fig.subplots(n_rows, 1, sharex=True, squeeze=False,
                        gridspec_kw={"height_ratios": height_ratios} if height_ratios else None)[:, 0]
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    axes[-1].set_xlabel("time [s]")
    return fig, list(axes)


def shade_intervals(ax, spans, *, color: str, alpha: float = 0.3, label: str | None = None,
                    ymin: float = 0.0, ymax: float = 1.0, zorder: float = 0.5) -> None:
    """Shade time spans (K, 2) as vertical bands over the full height (axes fraction) of ``ax``."""
    for k, (t0, t1) in enumerate(np.asarray(spans, dtype=float).reshape(-1, 2)):
        ax.axvspan(t0, t1, ymin=ymin, ymax=ymax, color=color, alpha=alpha, lw=0,
                   zorder=zorder, label=label if k == 0 else None)


def plot_series(ax, t, ys, labels: Sequence[str], ylabel: str,
                colors: Sequence[str] | None = None, **kw) -> None:
    """Plot the columns of ``ys`` (T, K) against ``t`` with labels and a y label."""
    ys = np.asarray(ys, dtype=float)
    ys = ys[:, None] if ys.ndim == 1 else ys
    for k in range(ys.shape[1]):
        color = colors[k] if colors is not None else None
        ax.plot(t, ys[:, k], label=labels[k], color=color, **kw)
    ax.set_ylabel(ylabel)


def band_legend_handles(*bands: Band) -> list[Patch]:
    """Legend entries for band styles such as ``PREDICTED_BAND`` (bands may be absent in a view)."""
    return [Patch(facecolor=b["color"], alpha=b["alpha"], label=b["label"]) for b in bands]


def legend_above(ax, **kw) -> None:
    """Legend in a row just above the panel's right end, clear of the data and of a left title."""
    ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), borderaxespad=0.1, **kw)


def save_figure(fig: Figure, path: Path, quick: bool = False) -> str:
    """Write ``fig`` as PNG (lower resolution when ``quick``) and return its file name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save_figure(fig, path, dpi=80 if quick else 160)  # through a temporary file, renamed
    return path.name
