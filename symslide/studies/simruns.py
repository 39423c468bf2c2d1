"""Batches of closed-loop simulations for the validation studies: the compiled closed loop for the
symslide plant (one batch per library kind), a local process pool for the Python backend (the
MuJoCo peer).
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..loop.python import simulate
from ..sim.scenario import Scenario
from ..stability import planar_contact_condition

__all__ = ["Run", "RunResult", "run_batch", "quick_version", "paper_plane_errors"]


@dataclass(frozen=True)
class Run:
    label: str
    scenario: Scenario
    controller: str
    plant: str = "symslide"  # "symslide": the compiled closed loop; "mujoco": the Python loop on the peer


@dataclass
class RunResult:
    label: str
    summary: dict
    t: np.ndarray
    true_fn: np.ndarray  # (T, N) ground-truth normal forces
    beta: np.ndarray | None  # planar: discretized beta from the true forces (paper's Table)
    e_n: np.ndarray  # (T, planes): planar f1 - f2; N wheels: the paper's e_ni order
    extra: dict = field(default_factory=dict)


def paper_plane_errors(fn: np.ndarray) -> np.ndarray:
    """The paper's force difference errors: planar e_n = f1 - f2; three wheels e_n1 = f3 - f2,
    e_n2 = f1 - f3, e_n3 = f2 - f1 (plane i is the side opposite wheel i); N wheels: f_{i+1} - f_i
    per edge starting at wheel 2.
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
    """Run every simulation, in parallel when more than one core is there; keyed by label."""
    from ..loop import simulate_batch

    compiled = [r for r in runs if r.plant == "symslide"]
    done = simulate_batch([r.scenario.replace(controller={"name": r.controller}) for r in compiled],
                          progress=progress)
    out = {r.label: _result(r, res) for r, res in zip(compiled, done)}
    runs = [r for r in runs if r.plant != "symslide"]
    if not runs:
        return out
    workers = workers or min(len(runs), os.cpu_count() or 1)
    if workers <= 1:
        results = [_one(r) for r in runs]
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(_one, r) for r in runs]
            results = []
            bar = None
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=len(futures), desc="simulations", unit="run", leave=False)
            for f in futures:
                results.append(f.result())
                if bar is not None:
                    bar.update()
            if bar is not None:
                bar.close()
    return {**out, **{r.label: r for r in results}}


def quick_version(sc: Scenario) -> Scenario:
    """A shorter scenario: one sliding cycle per axis instead of the full run."""
    ref = sc.reference
    end = ref.slide_start + len(ref.slide_axes) * ref.period + 0.5
    return sc.replace(reference={"cycles": 1}, scenario={"duration": end})
