"""The paper's validation studies: robustness (cases a-d), tip-over recovery, the three-wheel test."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..sim.scenario import load_scenario
from .simruns import Run, RunResult, quick_version, run_batch

__all__ = ["ROBUSTNESS", "RECOVERY", "THREE_WHEEL", "robustness", "recovery", "three_wheel",
           "PAPER_OUTCOMES", "APPROACHES"]

CASES = ("a", "b", "c", "d")
APPROACHES = ("impedance", "impedance_2rd", "normal_force")
# The paper's Figs. "Force difference error" and "Contact conditions": tip-over (and instability).
PAPER_OUTCOMES = {
    "impedance": {c: True for c in CASES},
    "impedance_2rd": {"a": False, "b": False, "c": True, "d": True},
    "normal_force": {c: False for c in CASES},
}
COLORS = {"impedance": "tab:red", "impedance_2rd": "tab:orange", "normal_force": "tab:blue"}
LABELS = {"impedance": "impedance, $r_d$", "impedance_2rd": "impedance, $2r_d$", "normal_force": "normal-force, $r_d$"}


def _peer_available() -> bool:
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return False
    return True


def _scenario(name: str, quick: bool, uncertainty: dict | None):
    sc = load_scenario(name)
    if uncertainty is not None:
        sc = sc.replace(uncertainty=uncertainty)
    return quick_version(sc) if quick else sc


def _command(name: str, out_dir: Path, quick: bool) -> str:
    return f"symslide study {name} --out {out_dir}" + (" --quick" if quick else "")


def _outcome(r: RunResult) -> dict:
    s = r.summary
    return {"tipover": bool(s["tipover"]), "unstable": bool(s["unstable"]),
            "max_abs_en": s["max_abs_en"], "full_contact_reached": s["full_contact_reached"],
            "first_full_contact_t": s["first_full_contact_t"], "error": s["error"]}


def _figure(rows, path: Path, ylabel: str, title: str, step: bool = False) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 1, figsize=(8, 1.9 * len(rows) + 0.6), sharex=True, squeeze=False)
    for ax, (label, lines) in zip(axes[:, 0], rows):
        for name, t, y, color in lines:
            (ax.step if step else ax.plot)(t, y, color=color, lw=0.9, label=name, **({"where": "post"} if step else {}))
        ax.set_ylabel(ylabel)
        ax.set_title(label, loc="left", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, ncol=3, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def robustness(out_dir: Path, *, log_path: Path | None = None, quick: bool = False,
               uncertainty: dict | None = None) -> dict:
    """Cases (a)-(d) with impedance at r_d, impedance at 2 r_d and normal-force control at r_d."""
    runs = []
    for case in CASES:
        sc = _scenario(f"paper-{case}", quick, uncertainty)
        wide = sc.replace(geometry={"wheel_distance": 2 * sc.geometry.wheel_distance})
        runs += [Run(f"{case}/impedance", sc, "impedance"), Run(f"{case}/impedance_2rd", wide, "impedance"),
                 Run(f"{case}/normal_force", sc, "normal-force")]
    # Where the outcome disagrees with the paper, the uncertainty level is the first suspect.
    # Sweep the lateral and rotational axes (the paper's tip-over drivers: CoM offset, torque
    # errors) in case (d); the axial error stays as identified, since once it exceeds the push
    # every approach loses contact alike.
    scales = (1.0, 4.0) if quick else (1.0, 2.0, 4.0, 8.0)
    base_d = _scenario("paper-d", quick, uncertainty)
    for k in scales[1:]:
        scaled = base_d.replace(uncertainty={"scale": [k, k, 1.0, k, k, k]})
        wide = scaled.replace(geometry={"wheel_distance": 2 * scaled.geometry.wheel_distance})
        runs += [Run(f"x{k:g}/impedance", scaled, "impedance"), Run(f"x{k:g}/impedance_2rd", wide, "impedance"),
                 Run(f"x{k:g}/normal_force", scaled, "normal-force")]
    # The same cases in the MuJoCo peer plant (full runs only: it doubles the work).
    peer = not quick and _peer_available()
    if peer:
        runs += [Run(f"mujoco/{r.label}", r.scenario, r.controller, plant="mujoco")
                 for r in runs if r.label[0] in CASES]
    res = run_batch(runs)
    cases = {c: {a: _outcome(res[f"{c}/{a}"]) for a in APPROACHES} for c in CASES}
    peer_cases = ({c: {a: _outcome(res[f"mujoco/{c}/{a}"]) for a in APPROACHES} for c in CASES}
                  if peer else "skipped (quick run or mujoco not installed)")
    sweep = {"1": cases["d"]}
    sweep.update({f"{k:g}": {a: _outcome(res[f"x{k:g}/{a}"]) for a in APPROACHES} for k in scales[1:]})
    first_tip = {a: next((float(k) for k, row in sweep.items() if row[a]["tipover"] or row[a]["unstable"]), None)
                 for a in APPROACHES}
    agreement = {c: {a: cases[c][a]["tipover"] == PAPER_OUTCOMES[a][c] for a in APPROACHES} for c in CASES}
    e_rows = [(f"case ({c})", [(LABELS[a], res[f"{c}/{a}"].t, res[f"{c}/{a}"].e_n[:, 0], COLORS[a]) for a in APPROACHES])
              for c in CASES]
    b_rows = [(f"case ({c})", [(LABELS[a], res[f"{c}/{a}"].t, res[f"{c}/{a}"].beta, COLORS[a]) for a in APPROACHES])
              for c in CASES]
    figures = [_figure(e_rows, out_dir / "robustness-en.png", "$e_n$ [N]", "Force difference error $e_n = f_{n1} - f_{n2}$"),
               _figure(b_rows, out_dir / "robustness-beta.png", r"$\beta$", "Contact condition (true normal forces)", step=True)]
    matches = sum(v for row in agreement.values() for v in row.values())
    if peer:
        same = {c: {a: cases[c][a]["tipover"] == peer_cases[c][a]["tipover"] for a in APPROACHES} for c in CASES}
    else:
        same = None
    return {"cases": cases, "mujoco_cases": peer_cases, "plants_agree_on_tipover": same,
            "paper_tipover": PAPER_OUTCOMES, "agrees_with_paper": agreement,
            "uncertainty_scale_sweep_case_d": sweep, "first_failing_uncertainty_scale_case_d": first_tip,
            "agreement_count": f"{matches} of {len(CASES) * len(APPROACHES)}",
            "uncertainty": uncertainty or load_scenario("paper-a").uncertainty or {"source": "none"},
            "figures": figures, "command": _command("robustness", out_dir, quick),
            "notes": ["tip-over: some wheel below delta_F = 1 N while another is in contact, after full "
                      "contact was first held for 0.1 s (true normal forces)",
                      "unstable: solver failure, non-finite state, tilt beyond 45 deg or detached at the end",
                      "uncertainty_scale_sweep_case_d: case (d) with the identified lateral and torque "
                      "uncertainty multiplied by the scale (axial error as identified); first_failing_uncertainty_scale_case_d: the smallest scale with a "
                      "tip-over or instability (null: none in the sweep)"]}


def recovery(out_dir: Path, *, log_path: Path | None = None, quick: bool = False,
             uncertainty: dict | None = None) -> dict:
    """Tip-over recovery under case (d) from initial contact angles of 0, 10 and 20 deg."""
    angles = (0, 10, 20)
    runs = [Run(f"{b}", _scenario(f"paper-recovery-{b}", quick, uncertainty), "normal-force") for b in angles]
    peer = not quick and _peer_available()
    if peer:
        runs += [Run(f"mujoco/{r.label}", r.scenario, r.controller, plant="mujoco") for r in list(runs)]
    res = run_batch(runs)
    out = {}
    for b in angles:
        r = res[str(b)]
        o = _outcome(r)
        o["recovered"] = bool(r.summary["full_contact_reached"])
        o["peak_abs_en"] = float(np.max(np.abs(r.e_n))) if len(r.e_n) else None
        out[f"{b}deg"] = o
    rows = [(f"$\\delta\\beta$ = {b} deg",
             [("symslide", res[str(b)].t, res[str(b)].e_n[:, 0], "tab:blue")]
             + ([("MuJoCo", res[f"mujoco/{b}"].t, res[f"mujoco/{b}"].e_n[:, 0], "tab:gray")] if peer else []))
            for b in angles]
    if peer:
        out["mujoco"] = {f"{b}deg": {**_outcome(res[f"mujoco/{b}"]),
                                     "recovered": bool(res[f"mujoco/{b}"].summary["full_contact_reached"])}
                         for b in angles}
    figures = [_figure(rows, out_dir / "recovery-en.png", "$e_n$ [N]", "Tip-over recovery, case (d)")]
    return {"angles": {k: v for k, v in out.items() if k != "mujoco"},
            "mujoco": out.get("mujoco", "skipped (quick run or mujoco not installed)"),
            "all_recovered": all(v["recovered"] for k, v in out.items() if k != "mujoco"),
            "figures": figures, "command": _command("recovery", out_dir, quick)}


def three_wheel(out_dir: Path, *, log_path: Path | None = None, quick: bool = False,
                uncertainty: dict | None = None) -> dict:
    """The three-wheel system approaching at 15 deg about x_B and -5 deg about y_B."""
    sc = _scenario("paper-3wheel", quick, uncertainty)
    runs = [Run("symslide", sc, "normal-force")]
    if _peer_available():
        runs.append(Run("mujoco", sc, "normal-force", plant="mujoco"))
    res = run_batch(runs)
    out = {}
    rows = []
    for label, r in res.items():
        o = _outcome(r)
        tail = r.t > r.t[-1] - 1.0
        o["final_abs_en"] = [float(np.mean(np.abs(r.e_n[tail, i]))) for i in range(3)]
        o["converged"] = bool(o["full_contact_reached"] and max(o["final_abs_en"]) < 2.0)
        spans = r.summary["tipover_intervals"]
        o["tipover_intervals"] = spans
        o["tipover_seconds"] = float(sum(b - a + 0.01 for a, b in spans))
        out[label] = o
        rows.append((f"{label} plant", [(f"$e_{{n{i + 1}}}$", r.t, r.e_n[:, i], c)
                                        for i, c in enumerate(("tab:blue", "tab:orange", "tab:green"))]))
    figures = [_figure(rows, out_dir / "three-wheel-en.png", "$e_{ni}$ [N]",
                       "Three wheels: 15 deg about $x_B$, -5 deg about $y_B$, case (d)")]
    return {"plants": out, "figures": figures, "command": _command("three-wheel", out_dir, quick),
            "notes": ["e_n1 = f3 - f2, e_n2 = f1 - f3, e_n3 = f2 - f1 (paper's planes); converged: "
                      "full contact reached and mean |e_ni| over the last second below 2 N; tip-over "
                      "intervals: some wheel below delta_F while another carries load, after full contact"]}


class _Module:
    def __init__(self, name, title, func):
        self.NAME, self.TITLE, self.run = name, title, func


ROBUSTNESS = _Module("robustness", "Robustness for tip-over avoidance (paper Table Testing Scenarios)", robustness)
RECOVERY = _Module("recovery", "Tip-over recovery from initial contact angles", recovery)
THREE_WHEEL = _Module("three-wheel", "Three-wheel system", three_wheel)
