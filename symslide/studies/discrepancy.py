"""Study 'discrepancy': the model-gap workflow on the embedded virtual experiment.

The log was made with an independent engine (MuJoCo) and a low level with effects the nominal
model lacks; the study runs :class:`symslide.discrepancy.Discrepancy` on it with the model that the
log's metadata implies (contact and surface estimated as nuisance) and reports what it names,
how much of the held-out gap that closes per channel, and what stays unexplained.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from symslide.studies.force_angle import DEFAULT_LOG, load_log, study_command

__all__ = ["NAME", "TITLE", "Setup", "QUICK", "FULL", "run"]

NAME = "discrepancy"
TITLE = "Model gap: where simulation and measurement disagree, and the missing effects"


@dataclass(frozen=True)
class Setup:
    """A run of the study: the log up to ``t1`` (None: all of it) and the estimator's settings."""

    t1: float | None
    settings: dict[str, Any]  # keyword arguments of Discrepancy


#: Quick mode: the push-and-slide part up to 20 s, 20 windows (12 fit: with fewer, the cluster-robust
#: CIs of nuisance + effect have almost no degrees of freedom and nothing can be named), one effect,
#: short fits (< 1 min).
QUICK = Setup(t1=20.0, settings={"max_windows": 20, "max_effects": 1, "screen_iterations": 1, "n_full": 1,
                                  "max_iterations": 3})
FULL = Setup(t1=None, settings={"max_windows": 60, "max_effects": 3})


def run(out_dir: Path, *, log_path: Path | None = None, quick: bool = False) -> dict:
    """Run the workflow on the log (the embedded virtual experiment by default).

    Returns
    -------
    dict
        ``effects``, ``gap_before``, ``gap_after``, ``unexplained``, ``nuisance``, the shrink per
        channel, ``figures``, ``command`` and ``notes``.
    """
    from symslide.discrepancy import Discrepancy
    from symslide.discrepancy.report import write_report

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = load_log(log_path)
    setup = QUICK if quick else FULL
    if setup.t1 is not None and log.t[-1] > setup.t1:
        log = log.slice(log.t[0], setup.t1)
    d = Discrepancy(**setup.settings).fit(log)
    res = d.to_dict()
    # The report is a page of its own (discrepancy/index.html): the study's folder is shared with the
    # other studies of `symslide reproduce`, whose index.html would otherwise replace it.
    report_dir = out_dir / "discrepancy"
    report = write_report(d, report_dir, quick=quick,
                          extra_note="Quick mode: the log up to 20 s, 20 windows, one effect." if quick else "")
    for name in report["figures"]:
        shutil.copy(report_dir / name, out_dir / name)
    d.config_.write(out_dir / "discrepancy-augmented.toml")
    shrink = {c: 1 - res["gap_after"][c] / res["gap_before"][c] for c in res["gap_before"] if res["gap_before"][c] > 0}
    notes = [
        "Full report: discrepancy/index.html.",
        "Gap: RMS of the multi-step-ahead prediction error (0.25 s windows from measured states, logged "
        "command) on the held-out windows (the latest 40 % of the windows of each contact regime: touch-down "
        "/ lift-off, static contact, sliding, load change; whole windows, never random); ratios are gap / "
        "noise floor estimated from the data. Held-out scores compress a window's cost above the median window's "
        "(logarithmically), so that a window the model cannot predict at all (an impact a sample early) does "
        "not decide the selection alone; such windows are listed as outlier windows.",
        "Nuisance first: " + res["nuisance_note"],
        "Confidence intervals are cluster-robust over windows and do not include model-form bias. An "
        "effect parameter whose CI contains its nominal value is pinned to it (not carried over as a chance "
        "fit), and so is one whose fit ends on a bound of its admissible range (no interior optimum: the data "
        "want a value the effect cannot take, the signature of another effect on the same channels; listed in "
        "effects[].pinned_at_bound); an effect left with every parameter pinned is not named.",
        "Candidates are fitted jointly with the nuisance contact parameters; a candidate that passes and "
        "scores within the significance margin of the named one held out is listed as confounded with it "
        "(effects[].confounded_with).",
        "It cannot tell apart effects that act alike on the logged channels: a CoM offset in the tip plane "
        "and a torque bias or a surface tilt under quasi-static pushing; a pitch-inertia error and a CoM offset "
        "(held-out tie, broken by the information criterion, reported as confounded); a force-production scale "
        "and a mass error along z_B are told apart only through the x_B (inertia) channels; a pressure gain and "
        "bias at a nearly constant load. An effect acting only in a regime the held-out part does not visit is "
        "fitted but not confirmed, and listed as unconfirmed, not named (the regime-aware split holds out a "
        "touch-down, so contact damping can be confirmed when the log has at least two touch-down windows). "
        "A wheel-distance error shows in the rocking at touch-downs and in the pressure difference per torque; "
        "it is fitted as a per-instance geometry of the batched plant (named from about 6 mm on the planar test "
        "logs; smaller errors are fitted and listed as unconfirmed).",
    ]
    return {
        "log": str(log_path) if log_path is not None else f"embedded:{DEFAULT_LOG}",
        "quick": quick,
        "effects": res["effects"], "gap_before": res["gap_before"], "gap_after": res["gap_after"],
        "gap_shrink": shrink, "unexplained": res["unexplained"], "nuisance": res["nuisance"],
        "held_out_cost": res["held_out_cost"], "seconds": res["seconds"],
        "figures": report["figures"], "notes": notes,
        "command": study_command(NAME, out_dir, log_path, quick),
    }
