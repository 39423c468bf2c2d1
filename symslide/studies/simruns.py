"""Batches of closed-loop simulations for the validation studies.

The compiled closed loop for the symslide plant (one batch per library kind), a local process
pool for the Python backend (the MuJoCo peer): the campaigns' batch runner.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..loop.python import simulate
from ..sim.scenario import Scenario
from ..stability import planar_contact_condition

__all__ = ["Run", "RunResult", "run_batch", "quick_version", "paper_plane_errors"]


@dataclass(frozen=True)
class Run:
    """One simulation of a study: a labelled scenario, its controller and its plant."""

    label: str
    scenario: Scenario
    controller: str
    plant: str = "symslide"  # "symslide": the compiled closed loop; "mujoco": the Python loop on the peer


@dataclass
class RunResult:
    """The outcome of a :class:`Run`: its summary and the time series the studies plot."""

    label: str
    summary: dict
    t: np.ndarray
    true_fn: np.ndarray  # (T, N) ground-truth normal forces
    beta: np.ndarray | None  # planar: discretized beta from the true forces (paper's Table)
    e_n: np.ndarray  # (T, planes): planar f1 - f2; N wheels: the paper's e_ni order
    extra: dict = field(default_factory=dict)


def paper_plane_errors(fn: np.ndarray) -> np.ndarray:
    """Return the paper's force difference errors, (T, planes).

    Planar e_n = f1 - f2; three wheels e_n1 = f3 - f2, e_n2 = f1 - f3, e_n3 = f2 - f1 (plane i
    is the side opposite wheel i); N wheels: f_{i+1} - f_i per edge starting at wheel 2.
    """
    if fn.shape[1] == 2:
        return (fn[:, 0] - fn[:, 1])[:, None]
    edges = np.roll(fn, -1, axis=1) - fn  # edge i: wheel i -> i+1
    return np.roll(edges, -1, axis=1)


def _one(run: Run) -> RunResult:
    return _result(run, simulate(run.scenario, controller=run.controller, plant=run.plant))


def _result(run: Run, res) -> RunResult:
    log = res.log
    fn = log.normal_forces(true=True)
    beta = planar_contact_condition(fn, run.scenario.gains.delta_F) if fn.shape[1] == 2 else None
    return RunResult(run.label, res.summary, log.t, fn, beta, paper_plane_errors(fn))


def run_batch(runs: Sequence[Run], workers: int | None = None, progress: bool = True) -> dict[str, RunResult]:
    """Run every simulation, in parallel when more than one core is there; keyed by label.

    The campaigns' batch runner: the symslide plant's runs on the compiled closed loop
    (:func:`symslide.campaign.simulate_compiled`), the others (the MuJoCo peer) on a local
    process pool (:func:`symslide.campaign.pool_map`).
    """
    from ..campaign import pool_map, simulate_compiled

    compiled = [r for r in runs if r.plant == "symslide"]
    done = simulate_compiled([r.scenario.replace(controller={"name": r.controller}) for r in compiled],
                             progress=progress)
    out = {r.label: _result(r, res) for r, res in zip(compiled, done)}
    others = [r for r in runs if r.plant != "symslide"]
    if not others:
        return out
    bar = None
    if progress and min(len(others), workers or os.cpu_count() or 1) > 1:
        from symslide.progress import progress_bar

        bar = progress_bar(total=len(others), desc="simulations", unit="run", leave=False)
    try:
        results = pool_map(_one, others, workers, None if bar is None else (lambda _: bar.update()))
    finally:
        if bar is not None:
            bar.close()
    return {**out, **{r.label: r for r in results}}


def quick_version(sc: Scenario) -> Scenario:
    """Return a shorter scenario: one sliding cycle per axis instead of the full run."""
    ref = sc.reference
    end = ref.slide_start + len(ref.slide_axes) * ref.period + 0.5
    return sc.replace(reference={"cycles": 1}, scenario={"duration": end})
