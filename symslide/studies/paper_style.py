"""The paper's validation figures in its style, at the identified level and the paper-level point.

The paper-level point: the axial error about the push (:data:`symslide.studies.phase.PAPER_AXIAL_SCALE`).

* "Force difference error" and "Contact conditions": e_n and beta per case (a)-(d), one line per
  approach, one column per level;
* Fig. "3w": (I) tip-over recovery of the planar system from delta_beta = 0, 10 and 20 deg under
  case (d), (II) the three-wheel system approaching at -5 deg about y_B and 15 deg about x_B,
  e_n1, e_n2, e_n3.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .phase import PAPER_AXIAL_SCALE, axial_variant
from .simruns import Run, RunResult

__all__ = ["LEVELS", "RECOVERY_ANGLES", "paper_level_runs", "paper_level_summary", "traces_figure",
           "recovery_figure"]

#: The two levels drawn side by side: label -> axial error scale.
LEVELS = {"identified level": 1.0, f"paper level (axial error x{PAPER_AXIAL_SCALE:g})": PAPER_AXIAL_SCALE}
#: The initial contact angles of the recovery test (deg).
RECOVERY_ANGLES = (0, 10, 20)


def paper_level_runs(cells: dict, scenario) -> list[Run]:
    """Build the runs of the paper-style figures.

    At the paper-level point: every (case, approach) cell
    (``cells`` maps it to (scenario, controller)), the recovery from each initial contact angle
    and the three-wheel approach (``scenario(name)`` loads a preset as the study does). Labels:
    ``paper/<case>/<approach>``, ``paper/recovery/<deg>``, ``paper/three-wheel``; the same with
    ``identified/`` for the recovery and three-wheel runs at the identified level.
    """
    runs = [Run(f"paper/{case}/{approach}", axial_variant(sc, PAPER_AXIAL_SCALE), ctrl)
            for (case, approach), (sc, ctrl) in cells.items()]
    for level, scale in (("identified", 1.0), ("paper", PAPER_AXIAL_SCALE)):
        runs += [Run(f"{level}/recovery/{b}", axial_variant(scenario(f"paper-recovery-{b}"), scale), "normal-force")
                 for b in RECOVERY_ANGLES]
        runs.append(Run(f"{level}/three-wheel", axial_variant(scenario("paper-3wheel"), scale), "normal-force"))
    return runs


def _outcome(r: RunResult) -> dict:
    s = r.summary
    return {"tipover": bool(s["tipover"]), "unstable": bool(s["unstable"]), "max_abs_en": s["max_abs_en"],
            "full_contact_reached": bool(s["full_contact_reached"]), "error": s["error"]}


def paper_level_summary(results: dict[str, RunResult], cells: dict, axial_error: float) -> dict:
    """Summarize the paper-level runs' outcomes.

    ``cases`` (case -> approach -> outcome), ``recovery`` (deg -> outcome with ``recovered``),
    ``three_wheel`` and the axial scale and mean error.
    """
    cases: dict = {}
    for case, approach in cells:
        cases.setdefault(case, {})[approach] = _outcome(results[f"paper/{case}/{approach}"])
    recovery = {f"{b}deg": {**_outcome(results[f"paper/recovery/{b}"]),
                            "recovered": bool(results[f"paper/recovery/{b}"].summary["full_contact_reached"])}
                for b in RECOVERY_ANGLES}
    return {"axial_scale": PAPER_AXIAL_SCALE, "mean_axial_error_N": float(PAPER_AXIAL_SCALE * axial_error),
            "cases": cases, "recovery": recovery, "three_wheel": _outcome(results["paper/three-wheel"])}


def _trace(r: RunResult, quantity: str) -> np.ndarray:
    return r.e_n[:, 0] if quantity == "e_n" else np.asarray(r.beta, dtype=float)


def traces_figure(identified: dict[str, RunResult], paper: dict[str, RunResult], cells: dict, path: Path,
                  quantity: str, colors: dict, labels: dict) -> str:
    """Draw e_n (``quantity="e_n"``) or beta (``"beta"``) per case (rows) at both levels (columns).

    ``identified`` keyed ``<case>/<approach>``, ``paper`` keyed ``paper/<case>/<approach>``.
    """
    import matplotlib.pyplot as plt

    from ..output import save_figure

    cases = sorted({c for c, _ in cells})
    fig, grid = plt.subplots(len(cases), 2, figsize=(10, 1.9 * len(cases) + 0.8), sharex=True, sharey="row",
                             squeeze=False)
    for col, (level, source, prefix) in enumerate(zip(LEVELS, (identified, paper), ("", "paper/"))):
        for row, case in enumerate(cases):
            ax = grid[row, col]
            for c, a in cells:
                if c != case:
                    continue
                r = source[f"{prefix}{case}/{a}"]
                draw = ax.step if quantity == "beta" else ax.plot
                draw(r.t, _trace(r, quantity), color=colors[a], lw=0.9, label=labels[a],
                     **({"where": "post"} if quantity == "beta" else {}))
            ax.set_title(f"({case}) {level}", loc="left", fontsize=8)
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel("$e_n$ [N]" if quantity == "e_n" else r"$\beta$")
            if quantity == "beta":
                ax.set_yticks([-2, -1, 0, 1])
    grid[0, 0].legend(fontsize=7, ncol=3, loc="upper right")
    for ax in grid[-1]:
        ax.set_xlabel("t [s]")
    title = ("Force difference error $e_n = f_{n1} - f_{n2}$" if quantity == "e_n" else
             r"Contact conditions $\beta$ (-2 free flight, $\pm$1 tip-over, 0 full contact)")
    fig.suptitle(f"{title}: the paper's cases, identified level and paper level", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path.name


def recovery_figure(results: dict[str, RunResult], path: Path) -> str:
    """Draw the paper's Fig. "3w" at both levels.

    (I) recovery e_n from each delta_beta (case (d)), (II) the three-wheel e_n1..3 at (-5 deg
    about y_B, 15 deg about x_B).
    """
    import matplotlib.pyplot as plt

    from ..output import save_figure

    fig, grid = plt.subplots(2, 2, figsize=(10, 5.4), sharex="row", squeeze=False)
    shades = ("tab:blue", "tab:orange", "tab:green")
    for col, (level, prefix) in enumerate(zip(LEVELS, ("identified", "paper"))):
        ax = grid[0, col]
        for b, color in zip(RECOVERY_ANGLES, shades):
            r = results[f"{prefix}/recovery/{b}"]
            ax.plot(r.t, r.e_n[:, 0], color=color, lw=0.9, label=f"$\\delta\\beta$ = {b} deg")
        ax.set_title(f"(I) recovery, case (d), {level}", loc="left", fontsize=8)
        ax = grid[1, col]
        r = results[f"{prefix}/three-wheel"]
        for i, color in enumerate(shades):
            ax.plot(r.t, r.e_n[:, i], color=color, lw=0.9, label=f"$e_{{n{i + 1}}}$")
        ax.set_title(f"(II) three wheels at (-5, 15) deg about ($y_B$, $x_B$), {level}", loc="left", fontsize=8)
        ax.set_xlabel("t [s]")
    for ax in grid.ravel():
        ax.grid(alpha=0.3)
        ax.set_ylabel("[N]")
    grid[0, 0].legend(fontsize=7)
    grid[1, 0].legend(fontsize=7)
    fig.suptitle("Tip-over recovery and avoidance with normal-force control (the paper's Fig. 3w)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path.name
