"""Reports: paper-style figures and the self-contained HTML page of the studies."""

from symslide.report.html import render_index, write_index

__all__ = ["render_index", "write_index"]
