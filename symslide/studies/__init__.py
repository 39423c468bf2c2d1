"""The paper's studies: a registry, and running them all into one folder with a summary page.

Each study runs as ``symslide study NAME --out DIR [--json PATH]`` (the registry's names);
``symslide reproduce --out DIR`` runs them all through :func:`run_all`.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import symslide
from symslide.studies import design_guidelines, discrepancy, force_angle, synthesis, uncertainty
from symslide.studies.validation import RECOVERY, ROBUSTNESS, THREE_WHEEL

from ..errors import RunError
from ..output import NON_FINITE_KEY, strict_json, write_json

__all__ = ["Study", "StudyError", "STUDIES", "jsonable", "run_all"]


@dataclass(frozen=True)
class Study:
    """One study: a name (the CLI's), a title (the report's) and the function that runs it.

    ``func(out_dir, *, log_path=None, quick=False)`` writes figures into ``out_dir`` and returns
    numbers with ``figures`` (file names in ``out_dir``) and ``command`` (how to regenerate).
    """

    name: str
    title: str
    func: Callable[..., dict]

    def run(self, out_dir: Path, *, log_path: Path | None = None, quick: bool = False) -> dict:
        """Run the study into ``out_dir``; return its numbers as plain JSON types."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        raw = self.func(out_dir, log_path=None if log_path is None else Path(log_path), quick=quick)
        result, replaced = strict_json(raw)  # strict JSON: an undefined number is null, and listed
        if replaced and isinstance(result, dict):
            result[NON_FINITE_KEY] = sorted(set(replaced))
        return result


class StudyError(RunError):
    """One or more studies failed; raised by ``run_all`` after it has written what it could.

    Attributes
    ----------
    failed : list of str
        Names of the studies that raised.
    summary : dict
        The summary that was written, with each error's traceback.
    """

    def __init__(self, failed: list[str], summary: dict, out_dir: Path):
        self.failed, self.summary = failed, summary
        super().__init__(f"{len(failed)} stud{'y' if len(failed) == 1 else 'ies'} failed: "
                         f"{', '.join(failed)}; tracebacks in {out_dir / 'summary.json'} "
                         f"and {out_dir / 'index.html'}")


STUDIES: dict[str, Study] = {
    module.NAME: Study(module.NAME, module.TITLE, module.run)
    for module in (force_angle, design_guidelines, uncertainty, ROBUSTNESS, RECOVERY, THREE_WHEEL, discrepancy,
                   synthesis)
}


def jsonable(value: Any) -> Any:
    """Return ``value`` as plain JSON types, NaN and inf as None (:func:`symslide.output.strict_json`)."""
    return strict_json(value)[0]


def _run_one(study: Study, out_dir: Path, log_path: Path | None, quick: bool) -> dict:
    t0 = time.perf_counter()
    entry: dict[str, Any] = {"title": study.title}
    try:
        entry.update(status="ok", result=study.run(out_dir, log_path=log_path, quick=quick))
    except Exception as exc:  # noqa: BLE001 - a failing study is recorded, then re-raised in bulk
        entry.update(
            status="error",
            command=force_angle.study_command(study.name, out_dir, log_path, quick),
            error={"type": type(exc).__name__, "message": str(exc),
                   "traceback": "".join(traceback.format_exception(exc))},
        )
    entry["seconds"] = time.perf_counter() - t0
    return entry


def run_all(out_dir: Path, quick: bool = False, log_path: Path | None = None,
            progress: bool = True) -> dict:
    """Run every registered study into ``out_dir``; write ``summary.json`` and ``index.html``.

    Parameters
    ----------
    out_dir : Path
        Folder for all figures, the summary and the page.
    quick : bool
        Pass ``quick`` to every study.
    log_path : Path, optional
        Log for the studies; the embedded virtual experiment by default.
    progress : bool
        Show progress on stderr (a bar on a terminal, whole lines in a log).

    Returns
    -------
    dict
        The summary: ``symslide_version``, ``log``, ``quick``, ``studies`` (name -> entry with
        ``status``, ``seconds`` and ``result`` or ``error``) and ``errors`` (failed names).

    Raises
    ------
    StudyError
        If any study raised; the summary and the page are written first and show the errors.
    """
    from symslide.progress import progress_bar
    from symslide.report.html import write_index

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {
        "symslide_version": symslide.__version__,
        "log": str(log_path) if log_path is not None else f"embedded:{force_angle.DEFAULT_LOG}",
        "quick": bool(quick),
        "studies": {},
        "errors": [],
    }
    bar = progress_bar(total=len(STUDIES), desc="studies", unit="study", disable=not progress)
    for study in STUDIES.values():
        bar.set_postfix_str(study.name)
        entry = _run_one(study, out_dir, log_path, quick)
        bar.update()
        summary["studies"][study.name] = entry
        if entry["status"] != "ok":
            summary["errors"].append(study.name)
    bar.close()
    summary = jsonable(summary)
    write_json(out_dir / "summary.json", summary)
    write_index(out_dir, summary)
    if summary["errors"]:
        raise StudyError(summary["errors"], summary, out_dir)
    return summary
