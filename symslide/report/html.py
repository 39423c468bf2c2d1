"""A self-contained HTML page of the studies' figures, numbers, commands and errors."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any, Mapping

from ..output import atomic_write_text

__all__ = ["write_index", "render_index", "format_value", "CSS"]

# Keys a study result renders in their own way rather than in the number tables.
_SPECIAL = ("figures", "command", "notes", "verdicts")

#: The style sheet of every symslide HTML report (the studies index, the gain-synthesis report).
CSS = """
body { font-family: Georgia, 'DejaVu Serif', serif; max-width: 62rem; margin: 2rem auto;
       padding: 0 1rem; color: #222; line-height: 1.45; }
h1 { font-size: 1.5rem; margin-bottom: .2rem; } h2 { font-size: 1.2rem; margin-top: 2.2rem;
     border-bottom: 1px solid #ccc; padding-bottom: .2rem; } h3 { font-size: 1rem; }
.meta { color: #666; font-size: .9rem; }
.scroll { overflow-x: auto; }
table { border-collapse: collapse; margin: .6rem 0 1rem; font-size: .85rem; }
th, td { border: 1px solid #ddd; padding: .25rem .55rem; text-align: right; }
th { background: #f4f4f4; } td.key, th.key { text-align: left; font-family: monospace; }
code, pre { font-family: 'DejaVu Sans Mono', monospace; font-size: .82rem; }
.command { background: #f6f8fa; border: 1px solid #e1e4e8; padding: .4rem .6rem; display: block; }
.error { background: #fdecea; border: 2px solid #c62828; color: #7f1d1d; padding: .8rem 1rem;
         margin: 1rem 0; } .error pre { white-space: pre-wrap; color: #5c1010; }
.ok { color: #2e7d32; } .failed { color: #c62828; font-weight: bold; }
figure { margin: 1rem 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: .8rem; color: #555; } ul.notes { font-size: .88rem; color: #333; }
.verdicts { border-left: 3px solid #2a6; padding: .2rem .8rem; background: #f6fbf7; }
"""


def format_value(value: Any) -> str:
    """Return a number or short value as table text: 4 significant digits, n/a for None."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return ", ".join(format_value(v) for v in value)
    return str(value)


def _is_scalar(value: Any) -> bool:
    return value is None or isinstance(value, (bool, int, float, str)) or (
        isinstance(value, (list, tuple)) and all(_is_scalar(v) and not isinstance(v, (list, tuple))
                                                 for v in value))


def _kv_table(items: Mapping[str, Any]) -> str:
    rows = "".join(f"<tr><td class=key>{html.escape(str(k))}</td><td>{html.escape(format_value(v))}</td></tr>"
                   for k, v in items.items())
    return f"<table>{rows}</table>" if rows else ""


def _matrix_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """Rows = entries (variants), columns = the union of their scalar keys, in first-seen order."""
    cols: list[str] = []
    for row in rows.values():
        cols += [k for k, v in row.items() if k not in cols and _is_scalar(v)]
    head = "<tr><th class=key></th>" + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "</tr>"
    body = "".join(
        f"<tr><td class=key>{html.escape(str(name))}</td>"
        + "".join(f"<td>{html.escape(format_value(row.get(c)))}</td>" for c in cols) + "</tr>"
        for name, row in rows.items())
    return f"<div class=scroll><table>{head}{body}</table></div>"


def _numbers(result: Mapping[str, Any]) -> str:
    """Scalars in one key/value table; each nested mapping in its own (matrix) table."""
    parts = [_kv_table({k: v for k, v in result.items() if k not in _SPECIAL and _is_scalar(v)})]
    for key, value in result.items():
        if key in _SPECIAL or not isinstance(value, Mapping):
            continue
        parts.append(f"<h3>{html.escape(key)}</h3>")
        if value and all(isinstance(v, Mapping) for v in value.values()):
            parts.append(_matrix_table(value))
        else:
            parts.append(_kv_table({k: v for k, v in value.items() if _is_scalar(v)}))
    return "".join(parts)


def _error_box(name: str, error: Mapping[str, Any]) -> str:
    return (f"<div class=error><strong>Study {html.escape(name)} failed: "
            f"{html.escape(str(error.get('type', 'Error')))}: {html.escape(str(error.get('message', '')))}"
            f"</strong><pre>{html.escape(str(error.get('traceback', '')))}</pre></div>")


def _study_section(name: str, entry: Mapping[str, Any]) -> str:
    title = html.escape(str(entry.get("title", name)))
    status = entry.get("status", "ok")
    badge = "<span class=ok>ok</span>" if status == "ok" else "<span class=failed>FAILED</span>"
    seconds = entry.get("seconds")
    parts = [f"<h2 id='{html.escape(name)}'>{title}</h2>",
             f"<p class=meta>study <code>{html.escape(name)}</code> · {badge}"
             + (f" · {seconds:.1f} s" if isinstance(seconds, (int, float)) else "") + "</p>"]
    if status != "ok":
        parts.append(_error_box(name, entry.get("error", {})))
        if entry.get("command"):
            parts.append(f"<p>Rerun with:<code class=command>{html.escape(entry['command'])}</code></p>")
        return "".join(parts)
    result = entry.get("result", {})
    if result.get("command"):
        parts.append(f"<p>Regenerate with:<code class=command>{html.escape(result['command'])}</code></p>")
    for fig in result.get("figures", []):
        src = html.escape(str(fig), quote=True)
        parts.append(f"<figure><img src=\"{src}\" alt=\"{src}\"><figcaption>{src}</figcaption></figure>")
    if isinstance(result.get("verdicts"), Mapping) and result["verdicts"]:
        parts.append("<div class=verdicts><h3>Verdict per case</h3>" + "".join(
            f"<p><strong>{html.escape(str(case))}</strong>: {html.escape(str(text))}</p>"
            for case, text in result["verdicts"].items()) + "</div>")
    if result.get("notes"):
        parts.append("<ul class=notes>" + "".join(f"<li>{html.escape(str(n))}</li>" for n in result["notes"])
                     + "</ul>")
    parts.append(_numbers(result))
    return "".join(parts)


def render_index(summary: Mapping[str, Any]) -> str:
    """Return the page as a string: header, an error banner if any study failed, one section per study."""
    studies = summary.get("studies", {})
    errors = summary.get("errors", [])
    toc = " · ".join(f"<a href='#{html.escape(n)}'>{html.escape(n)}</a>" for n in studies)
    banner = ""
    if errors:
        banner = (f"<div class=error><strong>{len(errors)} of {len(studies)} studies failed: "
                  f"{html.escape(', '.join(errors))}.</strong> Their tracebacks follow below and are in "
                  f"summary.json.</div>")
    meta = (f"symslide {html.escape(str(summary.get('symslide_version', '?')))} · log "
            f"<code>{html.escape(str(summary.get('log', '?')))}</code>"
            + (" · quick mode" if summary.get("quick") else ""))
    body = "".join(_study_section(n, e) for n, e in studies.items())
    return (f"<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8>"
            f"<meta name=viewport content='width=device-width, initial-scale=1'>"
            f"<title>symslide studies</title><style>{CSS}</style></head><body>"
            f"<h1>symslide: the paper's studies</h1><p class=meta>{meta}</p><p>{toc}</p>"
            f"{banner}{body}<p class=meta>Numbers also in <a href='summary.json'>summary.json</a>.</p>"
            f"</body></html>\n")


def write_index(out_dir: Path, summary: Mapping[str, Any]) -> Path:
    """Write ``out_dir/index.html`` for a ``run_all`` summary; figures are linked by file name."""
    path = Path(out_dir) / "index.html"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, render_index(summary))
    return path
