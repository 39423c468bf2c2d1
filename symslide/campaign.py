"""Campaigns: many closed-loop simulations (scenarios x parameters x seeds).

They run on a local process pool or a Dask cluster, are resumable, and are aggregated into
tip-over rates and margins.

``symslide campaign SPEC --json OUT`` runs :func:`run_campaign` on a TOML spec.

Spec
----
.. code-block:: toml

    [campaign]
    name = "kn-vs-stiffness"
    scenarios = ["paper-a", "paper-3wheel"]  # presets or TOML files (relative to the spec)
    design = "grid"           # "grid": every combination; "random": `samples` draws
    samples = 100             # random only: parameter points drawn
    seed = 0                  # random only: seed of the draws
    seeds = [0, 1, 2]         # simulation seeds (sensor noise) per point; or replicates = 3
    controller = "normal-force"  # optional: override the scenarios' controller
    plant = "compiled"        # "compiled" (default: the compiled closed loop, in batches), "symslide"
                              # (the Python loop and plant) or "mujoco" (the Python loop on the peer)
    duration = 4.0            # optional: override the scenarios' duration, s

    [overrides]               # optional: fixed changes to every scenario, by section
    reference = { approach_time = 0.5, push_start = 0.5 }

    [parameters]              # grid: a list of values per parameter
    k_n = [0.1, 0.3, 0.5]
    stiffness = { values = [1e3, 1e4] }
    # random: { low = .., high = .. } uniform, with log = true log-uniform, or
    # { values = [...] } drawn uniformly from the list
    # push_force = { low = 5.0, high = 20.0 }

Parameter names are shortcuts (:data:`PARAMETERS`: ``r_d``, ``h``, ``k_n``, ``tau_max``,
``delta_F``, ``stiffness``, ``damping``, ``mu``, ``push_force``, ``a_max``, ``delay_steps``,
``time_constant``, ``uncertainty_scale``, ``pressure_noise``) or any scenario key as
``"section.key"`` (see :mod:`symslide.sim.scenario`). Every run is validated before anything
runs; a bad value is an error naming the spec, the parameter and the scenario.

Runs and results
----------------
Each run is a :class:`CampaignRun` (plain data, picklable) with a content hash ``run_id`` over
the scenario it simulates (after overrides), the controller, the plant and the duration. The
per-run function :func:`run_one` returns one row (a dict):

- ``status``: ``ok``; ``error`` (the simulation ended early, e.g. a solver failure: the
  outcome of the run, kept); ``failed`` (an exception: not kept, redone on resume)
- ``tipover``, ``detached``, ``unstable``, ``full_contact_reached``, ``tipover_seconds``
- margins: ``min_fn_margin`` (min over wheels and time, after the first full contact, of the
  true normal force minus delta_F, N; negative where a wheel lost contact), ``max_abs_en``
  (max |e_n| over the same window, N), ``alpha_min`` (force-angle measure of the commanded
  wrench over the same window), ``max_tilt_deg``
- ``wall_seconds``, ``steps``, ``error``; and the run's parameters by name.

``out_dir/runs/<run_id>.json`` stores each finished row as soon as it arrives (atomically), so
a campaign killed at any point and started again redoes only the missing runs. Each row carries
the :func:`code_fingerprint` of the simulator and model it came from; rows from other code are
redone (``stale`` in the summary) unless ``reuse_stale=True``.
``out_dir/results.parquet`` (one row per run, in design order) and ``out_dir/summary.json``
(overall, per scenario, per parameter level (grid) or quartile bin (random): run counts,
tip-over rate with a 95 % Wilson interval, unstable and detached rates, margin statistics)
are written at the end. The aggregate depends only on the rows, in design order: the local
pool and Dask give the same numbers for the same spec.

Python API
----------
``run_campaign(spec_or_runs, out_dir, scheduler=None, workers=None, progress=True, fresh=False)
-> CampaignResult``: ``spec_or_runs`` is a spec (TOML path or dict) or a list of
:class:`CampaignRun` (e.g. ``CampaignRun.from_scenario(sc, params={"k_n": 0.3})`` for a
Monte Carlo over scenarios built in code). ``scheduler``: None (local process pool of
``workers``; ``workers=1`` runs in this process), a Dask scheduler address, or a
``dask.distributed.Client``. :func:`run_one` is the per-run function, importable by workers;
:func:`aggregate` computes the summary of any list of rows.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import os
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from .errors import InputError, check_keys, check_tables, read_tables
from .output import write_json

__all__ = [
    "CampaignError",
    "CampaignRun",
    "CampaignResult",
    "PARAMETERS",
    "CAMPAIGN_KEYS",
    "METRICS",
    "load_spec",
    "expand",
    "run_one",
    "run_batch",
    "simulate_compiled",
    "pool_map",
    "result_row",
    "aggregate",
    "wilson_interval",
    "run_campaign",
    "code_fingerprint",
]

# The parameter shortcuts by scenario section: shortcut -> the key or keys of the section it sets.
_SHORTCUTS: dict[str, dict[str, tuple[str, ...]]] = {
    "geometry": {"r_d": ("wheel_distance",), "h": ("tip_height",)},
    "controller": {"k_n": ("k_n",), "tau_max": ("tau_max",), "delta_F": ("delta_F",)},
    "contact": {"stiffness": ("stiffness",), "contact_stiffness": ("stiffness",), "damping": ("damping",),
                "mu": ("mu_roll", "mu_lateral")},
    "reference": {"push_force": ("push_force",), "a_max": ("a_max",)},
    "actuator": {"delay_steps": ("delay_steps",), "time_constant": ("time_constant",)},
    "uncertainty": {"uncertainty_scale": ("scale",)},
    "sensors": {"pressure_noise": ("pressure_noise",)},
}
#: Shortcut -> (section, key or keys) of the scenario it sets.
PARAMETERS: dict[str, tuple[str, tuple[str, ...]]] = {
    shortcut: (section, keys) for section, shortcuts in _SHORTCUTS.items() for shortcut, keys in shortcuts.items()}

#: Per-run outcome columns (besides the identification and the parameters).
METRICS = ("status", "tipover", "detached", "unstable", "full_contact_reached", "first_full_contact_t",
           "tipover_seconds", "min_fn_margin", "max_abs_en", "alpha_min", "max_tilt_deg",
           "complementarity_residual_max", "steps", "wall_seconds", "error")
_ID_COLUMNS = ("run_id", "index", "scenario", "seed", "controller", "plant", "duration")
_HASH_VERSION = 1  # bump when run_one's outputs change meaning: old stored rows are then redone

#: The keys of a spec's ``[campaign]`` table (docs/campaign-format.md documents each).
CAMPAIGN_KEYS = {"name", "scenarios", "design", "samples", "seed", "seeds", "replicates", "controller", "plant",
                  "duration", "description"}


class CampaignError(InputError):
    """A campaign spec or run list is invalid; the message names the file and the key."""


# --- runs -----------------------------------------------------------------------------------


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_plain)


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


_CODE_PARTS = ("sim", "model", "control", "data", "stability.py", "geometry.py", "campaign.py")
_CODE_SUFFIXES = {".py", ".c", ".h", ".casadi", ".json", ".toml", ".csv"}


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """Hash of the sources that decide a run's numbers (simulator, model data, controllers, ...).

    Stored with every row; a stored row from other code is *stale* and is redone on resume
    (unless ``reuse_stale``), so a campaign never mixes numbers from two versions of the model.
    """
    root = Path(__file__).resolve().parent
    h = hashlib.sha1()
    for part in _CODE_PARTS:
        base = root / part
        files = [base] if base.is_file() else sorted(
            f for f in base.rglob("*") if f.is_file() and f.suffix in _CODE_SUFFIXES and "__pycache__" not in f.parts)
        for f in files:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class CampaignRun:
    """One simulation of a campaign: plain data, so it pickles to any worker.

    Parameters
    ----------
    scenario_raw : dict
        The scenario as nested dicts (parsed TOML, overrides applied; ``scenario.seed`` set).
    scenario : str
        The scenario's name, for the table.
    params : dict
        The design point (parameter name -> value), for the table.
    seed : int
    controller : str or None
        None: the scenario's controller.
    plant : str
    duration : float or None
        None: the scenario's duration.
    source : str
        Where the scenario came from (relative paths inside it resolve against the cwd).
    index : int
        Position in the design (the table's order).
    """

    scenario_raw: dict
    scenario: str
    params: dict = field(default_factory=dict)
    seed: int = 0
    controller: str | None = None
    plant: str = "compiled"
    duration: float | None = None
    source: str = "<campaign>"
    index: int = 0

    @property
    def run_id(self) -> str:
        """Content hash: the same simulation has the same id in any campaign."""
        key = {"v": _HASH_VERSION, "scenario": self.scenario_raw, "controller": self.controller,
               "plant": self.plant, "duration": self.duration}
        return hashlib.sha1(_canonical(key).encode()).hexdigest()[:16]

    def build(self):
        """Build the validated :class:`~symslide.sim.scenario.Scenario`."""
        from .sim.scenario import scenario_from_dict

        return scenario_from_dict(copy.deepcopy(self.scenario_raw), source=self.source)

    @classmethod
    def from_scenario(cls, sc, params: Mapping[str, Any] | None = None, seed: int | None = None,
                      controller: str | None = None, plant: str = "compiled", duration: float | None = None,
                      index: int = 0) -> "CampaignRun":
        """Make a run of a Scenario built in code (its ``raw`` dict); ``seed`` overrides its seed."""
        raw = copy.deepcopy(sc.raw)
        if seed is not None:
            raw.setdefault("scenario", {})["seed"] = int(seed)
        raw.setdefault("scenario", {}).setdefault("name", sc.name)
        return cls(scenario_raw=raw, scenario=sc.name, params=dict(params or {}),
                   seed=int(raw["scenario"].get("seed", 0)), controller=controller, plant=plant,
                   duration=duration, source=sc.source, index=index)


def _margins(log, delta_F: float, first_full_contact_t: float | None) -> dict[str, float | None]:
    """Min normal-force margin and min force-angle measure from the first full contact on."""
    from . import stability

    if first_full_contact_t is None:
        return {"min_fn_margin": None, "alpha_min": None}
    k0 = int(np.searchsorted(log.t, first_full_contact_t - 1e-12))
    fn = log.normal_forces(true=True)[k0:]
    f_r, m_r = stability.resultant_wrench(log)
    fa = stability.force_angle(log.geometry.contact_points, f_r[k0:], m_r[k0:])
    return {"min_fn_margin": float(fn.min() - delta_F), "alpha_min": float(np.min(fa.alpha))}


def run_one(run: CampaignRun) -> dict[str, Any]:
    """Simulate one run and return its row (see the module docstring); never raises.

    Parameters
    ----------
    run : CampaignRun
        One point of the design: its scenario, the parameters set on it, the seed and the plant.

    Returns
    -------
    dict
        Identification, parameters and metrics; ``status = "failed"`` with the traceback in
        ``error`` where something raised.
    """
    row = _new_row(run)
    t0 = time.perf_counter()
    try:
        from .loop import simulate

        sc = run.build()
        backend = "compiled" if run.plant == "compiled" else "python"
        res = simulate(sc, backend=backend, controller=run.controller,
                       plant="symslide" if backend == "compiled" else run.plant, duration=run.duration)
        _fill_row(row, sc, res)
    except Exception as exc:  # noqa: BLE001 - a campaign reports failures, it does not stop on them
        row.update(status="failed", error=f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}")
    row["wall_seconds"] = time.perf_counter() - t0
    return row


def simulate_compiled(scenarios: Sequence[Any], durations: Sequence[float | None] | None = None,
                      threads: int | None = None, progress: bool = False) -> list[Any]:
    """Simulate scenarios on the compiled closed loop, one batch per duration; results in order.

    The batch runner of campaigns (:func:`run_batch`) and of the validation studies
    (:func:`symslide.studies.simruns.run_batch`): :func:`symslide.loop.simulate_batch` groups
    the scenarios by library kind and time step, this groups them by duration (None: each
    scenario's own).
    """
    from .loop import simulate_batch

    groups: dict[float | None, list[int]] = {}
    for j, duration in enumerate(durations if durations is not None else [None] * len(scenarios)):
        groups.setdefault(duration, []).append(j)
    results: list[Any] = [None] * len(scenarios)
    for duration, idx in groups.items():
        batch = simulate_batch([scenarios[j] for j in idx], duration=duration, threads=threads, progress=progress)
        for j, res in zip(idx, batch):
            results[j] = res
    return results


def pool_map(func: Callable[[Any], Any], items: Sequence[Any], workers: int | None = None,
             on_result: Callable[[Any], None] | None = None) -> list[Any]:
    """``[func(item) for item in items]`` on a local process pool of ``workers`` (default: the cores).

    ``on_result`` is called in this process with each result as it finishes (completion order);
    the list returned is in the order of ``items``. One worker (or one item) runs in this process.
    """
    n = min(len(items), workers or os.cpu_count() or 1)
    results: list[Any] = [None] * len(items)
    if n <= 1:
        for i, item in enumerate(items):
            results[i] = func(item)
            if on_result is not None:
                on_result(results[i])
        return results
    pool = ProcessPoolExecutor(max_workers=n)
    try:
        pending = {pool.submit(func, item): i for i, item in enumerate(items)}
        waiting = set(pending)
        while waiting:
            finished, waiting = wait(waiting, return_when=FIRST_COMPLETED)
            for fut in finished:
                results[pending[fut]] = fut.result()
                if on_result is not None:
                    on_result(results[pending[fut]])
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return results


def run_batch(runs: Sequence[CampaignRun], threads: int | None = None) -> list[dict[str, Any]]:
    """Return the rows of runs on the compiled closed loop, simulated as batches, in the order given.

    The batches are those of :func:`simulate_compiled` (one per library kind, time step and
    duration); a run whose scenario cannot be built or simulated gets a ``failed`` row, as in
    :func:`run_one`.
    """
    rows: list[dict[str, Any] | None] = [None] * len(runs)
    built = []
    for i, run in enumerate(runs):
        try:
            sc = run.build()
            if run.controller is not None:
                sc = sc.replace(controller={"name": run.controller})
            built.append((i, sc))
        except Exception as exc:  # noqa: BLE001 - reported in the row, as run_one does
            row = _new_row(run)
            row.update(status="failed", error=f"{type(exc).__name__}: {exc}", wall_seconds=0.0)
            rows[i] = row
    try:
        results = simulate_compiled([sc for _, sc in built], [runs[i].duration for i, _ in built], threads=threads)
    except Exception:  # noqa: BLE001 - a failing batch: each run alone, so the failure is its own row
        return [row if row is not None else run_one(run) for row, run in zip(rows, runs)]
    for (i, sc), res in zip(built, results):
        rows[i] = result_row(runs[i], sc, res)
    return [row for row in rows if row is not None]


def _new_row(run: CampaignRun) -> dict[str, Any]:
    row: dict[str, Any] = {"run_id": run.run_id, "index": run.index, "scenario": run.scenario, "seed": run.seed,
                           "controller": run.controller, "plant": run.plant, "duration": run.duration}
    row.update({m: None for m in METRICS})
    row["params"] = dict(run.params)
    row["code"] = code_fingerprint()
    return row


def result_row(run: CampaignRun, sc, res) -> dict[str, Any]:
    """Return the row of ``run`` from a finished simulation ``res`` of its scenario ``sc``.

    ``res`` is a :class:`~symslide.loop.python.SimulationResult` of either closed-loop backend.
    """
    row = _new_row(run)
    _fill_row(row, sc, res)
    row["wall_seconds"] = float(res.summary.get("wall_seconds", 0.0))
    return row


def _fill_row(row: dict, sc, res) -> None:
    s = res.summary
    row.update(
        status="ok" if res.error is None else "error", controller=s["controller"],
        duration=float(s["duration"]), tipover=bool(s["tipover"]), detached=bool(s["detached"]),
        unstable=bool(s["unstable"]), full_contact_reached=bool(s["full_contact_reached"]),
        first_full_contact_t=s["first_full_contact_t"],
        tipover_seconds=float(sum(b - a for a, b in s["tipover_intervals"])),
        max_abs_en=s["max_abs_en"], max_tilt_deg=s.get("max_tilt_deg"),
        complementarity_residual_max=float(s["complementarity_residual_max"]), steps=int(s["steps"]),
        error=res.error)
    row.update(_margins(res.log, sc.gains.delta_F, s["first_full_contact_t"]))


# --- the spec -------------------------------------------------------------------------------


@dataclass
class Spec:
    """A parsed campaign spec."""

    name: str
    source: str
    runs: list[CampaignRun]
    design: str
    parameters: list[str]
    description: str = ""
    raw: dict = field(default_factory=dict)


def _err(where: str, key: str, msg: str) -> CampaignError:
    return CampaignError(f"{where}: {key}: {msg}")


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _levels(name: str, value: Any, design: str, where: str) -> Any:
    key = f"parameters.{name}"
    if isinstance(value, list):
        value = {"values": value}
    if not isinstance(value, Mapping):
        raise _err(where, key, f"expected a list of values or a table {{values = [..]}} / {{low, high}}, got {value!r}")
    check_keys(value, ("values", "low", "high", "log"), where, key, CampaignError)
    if "values" in value:
        if set(value) - {"values"}:
            raise _err(where, key, "give values or low/high, not both")
        vals = value["values"]
        if not isinstance(vals, list) or not vals:
            raise _err(where, f"{key}.values", f"expected a non-empty list, got {vals!r}")
        return {"values": vals}
    if design == "grid":
        raise _err(where, key, "a grid needs a list of values; low/high ranges are for design = 'random'")
    lo: Any = value.get("low")  # parsed TOML: checked below
    hi: Any = value.get("high")
    if not (_is_num(lo) and _is_num(hi)) or not hi > lo:
        raise _err(where, key, f"low and high must be numbers with high > low, got low={lo!r}, high={hi!r}")
    log = value.get("log", False)
    if not isinstance(log, bool):
        raise _err(where, f"{key}.log", f"expected true or false, got {log!r}")
    if log and lo <= 0:
        raise _err(where, f"{key}.low", f"log = true needs low > 0, got {lo!r}")
    return {"low": float(lo), "high": float(hi), "log": log}


def _target(name: str, where: str) -> tuple[str, tuple[str, ...]]:
    from .sim.scenario import SECTIONS

    if name in PARAMETERS:
        return PARAMETERS[name]
    if "." in name:
        section, key = name.split(".", 1)
        if section in SECTIONS and key in SECTIONS[section]:
            return section, (key,)
        raise _err(where, f"parameters.{name}", f"no scenario key {key!r} in [{section}]" if section in SECTIONS
                   else f"no scenario section [{section}]; sections: {sorted(SECTIONS)}")
    raise _err(where, f"parameters.{name}", f"unknown parameter; shortcuts: {sorted(PARAMETERS)}, "
                                            "or any scenario key as 'section.key'")


def _apply(raw: dict, overrides: Mapping[str, Mapping[str, Any]]) -> dict:
    raw = copy.deepcopy(raw)
    for section, values in overrides.items():
        raw.setdefault(section, {}).update(copy.deepcopy(dict(values)))
    return raw


def _scenario_raw(entry: Any, base: Path, where: str, i: int) -> tuple[str, dict, str]:
    from .sim.scenario import PRESET_NAMES, ScenarioError, load_scenario

    if not isinstance(entry, str) or not entry:
        raise _err(where, f"campaign.scenarios[{i}]", f"expected a preset name or a TOML path, got {entry!r}")
    path = Path(entry)
    if not path.is_absolute() and (base / path).exists():
        path = base / path
    try:
        sc = load_scenario(path if path.exists() else entry)
    except ScenarioError as exc:
        raise _err(where, f"campaign.scenarios[{i}]", f"{exc}") from None
    raw = copy.deepcopy(sc.raw)
    raw.setdefault("scenario", {})["name"] = sc.name
    return sc.name, raw, sc.source if entry not in PRESET_NAMES else f"preset {entry}"


def _read_spec(spec: str | Path | Mapping[str, Any], source: str | None) -> tuple[dict, str, Path]:
    """Return the parsed spec, its name for messages, and the folder its scenario paths are relative to."""
    raw, where = read_tables(spec, "campaign spec", source, CampaignError)
    return raw, where, Path(spec).parent if isinstance(spec, (str, Path)) else Path.cwd()


def _whole(camp: Mapping[str, Any], key: str, where: str, least: int, message: str) -> int:
    """``camp[key]`` as a whole number >= ``least``, or an error naming ``campaign.key``."""
    value = camp.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or value < least:
        raise _err(where, f"campaign.{key}", f"{message}, got {value!r}")
    return value


def _seeds(camp: Mapping[str, Any], where: str) -> list[int]:
    """Return the simulation seeds of every point: ``seeds = [...]`` or ``replicates = n`` (0 .. n-1)."""
    if "seeds" in camp and "replicates" in camp:
        raise _err(where, "campaign.seeds", "give seeds or replicates, not both")
    if "replicates" in camp:
        return list(range(_whole(camp, "replicates", where, 1, "a whole number >= 1")))
    seeds = camp.get("seeds", [0])
    if (not isinstance(seeds, list) or not seeds
            or any(not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in seeds)):
        raise _err(where, "campaign.seeds", f"a list of whole numbers >= 0, got {seeds!r}")
    return seeds


@dataclass(frozen=True)
class _Settings:
    """The validated ``[campaign]`` table."""

    design: str
    scenarios: list
    seeds: list[int]
    plant: str
    controller: str | None
    duration: float | None


def _campaign_settings(camp: Mapping[str, Any], where: str) -> _Settings:
    """Check the values of the ``[campaign]`` table (its keys are checked already)."""
    design = camp.get("design", "grid")
    if design not in ("grid", "random"):
        raise _err(where, "campaign.design", f"expected 'grid' or 'random', got {design!r}")
    scenarios = camp.get("scenarios")
    if isinstance(scenarios, str):
        scenarios = [scenarios]
    if not isinstance(scenarios, list) or not scenarios:
        raise _err(where, "campaign.scenarios", f"expected a list of presets or TOML files, got {scenarios!r}")
    seeds = _seeds(camp, where)
    plant = camp.get("plant", "compiled")
    if plant not in ("compiled", "symslide", "mujoco"):
        raise _err(where, "campaign.plant", f"expected 'compiled', 'symslide' or 'mujoco', got {plant!r}")
    controller = camp.get("controller")
    if controller is not None and controller not in ("normal-force", "impedance"):
        raise _err(where, "campaign.controller", f"expected 'normal-force' or 'impedance', got {controller!r}")
    duration = camp.get("duration")
    if duration is not None and (not _is_num(duration) or duration <= 0):
        raise _err(where, "campaign.duration", f"a number > 0 (s), got {duration!r}")
    return _Settings(design, scenarios, seeds, plant, controller, None if duration is None else float(duration))


def _points(camp: Mapping[str, Any], names: list[str], levels: Mapping[str, Any], design: str,
            where: str) -> list[dict[str, Any]]:
    """Return the parameter points: every combination (grid) or ``samples`` seeded draws (random)."""
    if design == "grid":
        return [dict(zip(names, combo)) for combo in product(*(levels[n]["values"] for n in names))]
    samples = _whole(camp, "samples", where, 1, "design = 'random' needs samples = a whole number >= 1")
    rng = np.random.default_rng(_whole({"seed": camp.get("seed", 0)}, "seed", where, 0, "a whole number >= 0"))
    draws = {}
    for n in names:  # one stream per parameter, in spec order: adding samples keeps the first ones
        lv = levels[n]
        if "values" in lv:
            draws[n] = [lv["values"][int(i)] for i in rng.integers(0, len(lv["values"]), samples)]
        elif lv["log"]:
            draws[n] = np.exp(rng.uniform(math.log(lv["low"]), math.log(lv["high"]), samples)).tolist()
        else:
            draws[n] = rng.uniform(lv["low"], lv["high"], samples).tolist()
    return [{n: draws[n][k] for n in names} for k in range(samples)]


def _scenario_runs(entry: Any, i: int, base: Path, where: str, settings: _Settings,
                   overrides: Mapping[str, Mapping[str, Any]], points: list[dict[str, Any]],
                   targets: Mapping[str, tuple[str, tuple[str, ...]]], first_index: int) -> list[CampaignRun]:
    """Return the runs of one scenario of the spec (point, then seed), each built once to check it."""
    from .sim.scenario import ScenarioError, scenario_from_dict

    sc_name, sc_raw, sc_source = _scenario_raw(entry, base, where, i)
    try:
        base_raw = _apply(sc_raw, overrides)
    except (TypeError, ValueError) as exc:
        raise _err(where, "overrides", str(exc)) from None
    runs: list[CampaignRun] = []
    for point in points:
        changes: dict[str, dict[str, Any]] = {}
        for n, value in point.items():
            section, keys = targets[n]
            for k in keys:
                changes.setdefault(section, {})[k] = value
        for s in settings.seeds:
            run_raw = _apply(base_raw, changes)
            run_raw.setdefault("scenario", {})["seed"] = int(s)
            run = CampaignRun(scenario_raw=run_raw, scenario=sc_name, params=dict(point), seed=int(s),
                              controller=settings.controller, plant=settings.plant, duration=settings.duration,
                              source=sc_source, index=first_index + len(runs))
            try:
                scenario_from_dict(copy.deepcopy(run_raw), source=sc_source)
            except (ScenarioError, ValueError, TypeError) as exc:
                at = ", ".join(f"{k} = {v!r}" for k, v in point.items()) or "no parameters"
                raise CampaignError(f"{where}: scenario {sc_name!r} with {at}: {exc}") from None
            runs.append(run)
    return runs


def load_spec(spec: str | Path | Mapping[str, Any], source: str | None = None) -> Spec:
    """Parse and validate a campaign spec; every run's scenario is built once to check it.

    Parameters
    ----------
    spec : str, path or mapping
        The campaign TOML (``docs/campaign-format.md``), or its tables as dicts; the scenario files
        it names are relative to its folder (to the working folder for dicts).
    source : str, optional
        Name for messages when ``spec`` is a dict (default ``<campaign spec>``).

    Returns
    -------
    Spec
        The runs in design order (scenario, then point, then seed) and the spec's names.

    Raises
    ------
    CampaignError
        Naming the spec file and the key (and the scenario where a value does not fit it).
    """
    raw, where, base = _read_spec(spec, source)
    check_tables(raw, {"campaign": CAMPAIGN_KEYS, "overrides": None, "parameters": None}, where, CampaignError)
    if "campaign" not in raw:
        raise _err(where, "campaign", "missing: a [campaign] table with at least scenarios = [...]")
    camp = raw["campaign"]
    settings = _campaign_settings(camp, where)
    overrides = raw.get("overrides", {})
    if not all(isinstance(v, Mapping) for v in overrides.values()):
        raise _err(where, "overrides", "expected tables by scenario section, e.g. [overrides.reference]")
    params_raw = raw.get("parameters", {})
    names = list(params_raw)
    for name in names:
        if name in METRICS or name in _ID_COLUMNS or name == "params":
            raise _err(where, f"parameters.{name}", "clashes with a result column; use 'section.key'")
    levels = {n: _levels(n, params_raw[n], settings.design, where) for n in names}
    targets = {n: _target(n, where) for n in names}
    points = _points(camp, names, levels, settings.design, where)
    runs: list[CampaignRun] = []
    for i, entry in enumerate(settings.scenarios):
        runs += _scenario_runs(entry, i, base, where, settings, overrides, points, targets, len(runs))
    return Spec(name=str(camp.get("name", Path(where).stem)), source=where, runs=runs, design=settings.design,
                parameters=names, description=str(camp.get("description", "")), raw=raw)


def expand(spec: str | Path | Mapping[str, Any]) -> list[CampaignRun]:
    """Return the runs of a spec, in design order (scenario, then point, then seed)."""
    return load_spec(spec).runs


# --- aggregation ----------------------------------------------------------------------------


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> list[float] | None:
    """Return the Wilson score interval [low, high] of a rate of k in n (95 % by default), None if n = 0."""
    if n == 0:
        return None
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    # At k = 0 (k = n) the bound is 0 (1) exactly; rounding would leave it a hair inside.
    low = 0.0 if k == 0 else max(0.0, c - h)
    high = 1.0 if k == n else min(1.0, c + h)
    return [low, high]


def _stats(values: Sequence[float | None]) -> dict[str, float | None]:
    v = np.array([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {"n": 0, "min": None, "p05": None, "median": None, "p95": None, "max": None, "mean": None}
    return {"n": int(v.size), "min": float(v.min()), "p05": float(np.quantile(v, 0.05)),
            "median": float(np.median(v)), "p95": float(np.quantile(v, 0.95)), "max": float(v.max()),
            "mean": float(v.mean())}


def _group(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    done = [r for r in rows if r["status"] in ("ok", "error")]
    n = len(done)
    k = sum(bool(r["tipover"]) for r in done)

    def rate(key: str) -> float | None:
        return sum(bool(r[key]) for r in done) / n if n else None

    return {
        "n_runs": len(rows), "n_finished": n, "n_failed": len(rows) - n,
        "n_error": sum(r["status"] == "error" for r in done),
        "tipovers": k, "tipover_rate": k / n if n else None, "tipover_ci95": wilson_interval(k, n),
        "unstable_rate": rate("unstable"), "detached_rate": rate("detached"),
        "full_contact_rate": rate("full_contact_reached"),
        "min_fn_margin": _stats([r["min_fn_margin"] for r in done]),
        "max_abs_en": _stats([r["max_abs_en"] for r in done]),
        "alpha_min": _stats([r["alpha_min"] for r in done]),
        "tipover_seconds": _stats([r["tipover_seconds"] for r in done]),
    }


def _level_key(value: Any) -> str:
    return json.dumps(value) if not isinstance(value, str) else value


def aggregate(rows: Sequence[Mapping[str, Any]], parameters: Sequence[str] = (),
              design: str = "grid") -> dict[str, Any]:
    """Tip-over rates and margins of rows: overall, per scenario, per parameter.

    Parameters
    ----------
    rows : sequence of dict
        Rows from :func:`run_one`, in design order.
    parameters : sequence of str
        Parameter names to group by.
    design : {"grid", "random"}
        Grid: one group per level; random: numeric parameters in quartile bins.

    Returns
    -------
    dict
        ``overall``, ``by_scenario``, ``by_parameter`` (each group: counts, ``tipover_rate`` with
        ``tipover_ci95``, rates, and ``min``/``p05``/``median``/``p95``/``max``/``mean`` of the
        margins).
    """
    rows = sorted(rows, key=lambda r: r["index"])
    out: dict[str, Any] = {"overall": _group(rows), "by_scenario": {}, "by_parameter": {}}
    for name in dict.fromkeys(r["scenario"] for r in rows):
        out["by_scenario"][name] = _group([r for r in rows if r["scenario"] == name])
    for p in parameters:
        values = [r["params"].get(p) for r in rows]
        numeric = all(_is_num(v) for v in values)
        groups: dict[str, list] = {}
        if design == "random" and numeric and len(set(values)) > 4:
            edges = np.quantile(np.asarray(values, float), [0.0, 0.25, 0.5, 0.75, 1.0])
            for r, v in zip(rows, values):
                b = min(3, int(np.searchsorted(edges[1:-1], v, side="right")))
                groups.setdefault(f"[{edges[b]:.6g}, {edges[b + 1]:.6g}{']' if b == 3 else ')'}", []).append(r)
            groups = dict(sorted(groups.items(), key=lambda kv: float(kv[0][1:].split(",")[0])))
        else:
            for r, v in zip(rows, values):
                groups.setdefault(_level_key(v), []).append(r)
        out["by_parameter"][p] = {level: _group(g) for level, g in groups.items()}
    return out


# --- execution ------------------------------------------------------------------------------


@dataclass
class CampaignResult:
    """What :func:`run_campaign` produced.

    Attributes
    ----------
    rows : list of dict
        One per run, in design order.
    summary : dict
        The aggregate plus bookkeeping (``computed``, ``reused``, ``failed``, ``scheduler``).
    out_dir, table_path, summary_path : pathlib.Path
    """

    rows: list[dict]
    summary: dict
    out_dir: Path
    table_path: Path
    summary_path: Path

    def table(self):
        """Return the results as a pandas DataFrame (parameters as columns)."""
        import pandas as pd

        return pd.read_parquet(self.table_path)


def _load_rows(runs_dir: Path, wanted: Mapping[str, CampaignRun], reuse_stale: bool = False
               ) -> tuple[dict[str, dict], int]:
    """Return stored rows of the wanted runs, and how many were dropped as stale (other code)."""
    done: dict[str, dict] = {}
    stale = 0
    if not runs_dir.is_dir():
        return done, stale
    for p in runs_dir.glob("*.json"):
        if p.stem not in wanted:
            continue  # a run of another version of the spec: kept, not used
        try:
            row = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue  # unreadable (e.g. a disk filled up): redo the run
        if row.get("run_id") == p.stem and row.get("status") in ("ok", "error"):
            if row.get("code") != code_fingerprint() and not reuse_stale:
                stale += 1
                continue
            done[p.stem] = row
    return done, stale


def _finite_or_none(row: dict) -> dict:
    for k, v in row.items():
        if isinstance(v, float) and not math.isfinite(v):
            row[k] = None
    return row


#: Most runs per batch of the compiled closed loop (a campaign's progress and resume granularity).
_BATCH = 32


def _batch_size(n: int) -> int:
    """Return the runs per batch for n compiled runs: up to _BATCH, and at least eight batches.

    So a small campaign still writes its rows (and can be resumed) as it goes.
    """
    return max(1, min(_BATCH, n // 8))


def _execute(todo: list[CampaignRun], scheduler: Any, workers: int | None,
             on_row: Callable[[dict], None]) -> str:
    """Run ``todo``, calling ``on_row`` in this process as each finishes; the scheduler's name."""
    if not todo:
        return "none (all runs reused)"
    if scheduler is not None:
        try:
            from dask.distributed import Client, as_completed
        except ImportError:
            raise CampaignError(f"scheduler {scheduler!r}: Dask needs dask[distributed]; "
                                "install symslide[campaign]") from None
        if isinstance(scheduler, Client):
            client = scheduler
        else:
            try:
                client = Client(scheduler, timeout=30)
            except (OSError, TimeoutError, ValueError) as exc:
                raise CampaignError(f"scheduler {scheduler!r}: cannot connect: {exc}") from None
        try:
            # Compiled runs go to the workers as batches (one task a batch), the rest one by one.
            compiled = [r for r in todo if r.plant == "compiled"]
            size = _batch_size(len(compiled))
            chunks = [compiled[i:i + size] for i in range(0, len(compiled), size)]
            futures = (client.map(run_batch, chunks, pure=False)
                       + client.map(run_one, [r for r in todo if r.plant != "compiled"], pure=False))
            try:
                for fut in as_completed(futures):
                    out = fut.result()
                    for row in (out if isinstance(out, list) else [out]):
                        on_row(row)
            except BaseException:
                client.cancel(futures)
                raise
            return f"dask {client.scheduler.address}"
        finally:
            if client is not scheduler:
                client.close()
    compiled = [r for r in todo if r.plant == "compiled"]
    if compiled:  # batches of the compiled closed loop, in this process, across its threads
        size = _batch_size(len(compiled))
        for start in range(0, len(compiled), size):
            for row in run_batch(compiled[start:start + size], threads=workers):
                on_row(row)
        todo = [r for r in todo if r.plant != "compiled"]
        if not todo:
            return f"compiled closed loop, batches of {size}"
    n = min(len(todo), workers or os.cpu_count() or 1)
    pool_map(run_one, todo, n, on_row)
    return "serial" if n <= 1 else f"local pool of {n}"


def _warm_up(runs: Iterable[CampaignRun]) -> None:
    """Build the compiled plants once here, so that workers do not all compile at the start."""
    from .loop.python import build_loop

    seen = set()
    for run in runs:
        if run.plant != "compiled":
            continue
        sc = run.build()
        key = (sc.model, sc.geometry.n_wheels)
        if key not in seen:
            seen.add(key)
            build_loop(sc, run.controller, plant="compiled")


def _write_table(path: Path, rows: list[dict], parameters: Sequence[str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns: dict[str, list] = {c: [r[c] for r in rows] for c in _ID_COLUMNS}
    for p in parameters:
        vals = [r["params"].get(p) for r in rows]
        columns[p] = [json.dumps(v) for v in vals] if any(isinstance(v, (list, dict)) for v in vals) else vals
    for m in METRICS:
        columns[m] = [r[m] for r in rows]
    table = pa.table(columns)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def run_campaign(spec_or_runs: str | Path | Mapping[str, Any] | Sequence[CampaignRun], out_dir: str | Path,
                 scheduler: Any = None, workers: int | None = None, progress: bool = True,
                 fresh: bool = False, name: str | None = None, reuse_stale: bool = False) -> CampaignResult:
    """Run a campaign, resuming from the rows already in ``out_dir/runs``.

    Parameters
    ----------
    spec_or_runs : str, path, mapping or sequence of CampaignRun
        A spec (TOML file or dict) or the runs themselves.
    out_dir : str or path
        Where ``runs/<run_id>.json``, ``results.parquet`` and ``summary.json`` go.
    scheduler : None, str or dask.distributed.Client
        None: a local process pool; an address (``tcp://host:8786``) or a Client: Dask.
    workers : int, optional
        Local pool size (default: all cores); 1 runs in this process.
    progress : bool
        Show progress (a bar on a terminal, whole lines in a log).
    fresh : bool
        Discard the stored rows of this campaign's runs first.
    name : str, optional
        Campaign name for a run list (a spec has its own).
    reuse_stale : bool
        Reuse stored rows computed by other code (another :func:`code_fingerprint`); by default
        they are redone, and counted as ``stale`` in the summary.

    Returns
    -------
    CampaignResult

    Raises
    ------
    CampaignError
        For an invalid spec or run list; nothing runs then.
    """
    if isinstance(spec_or_runs, (str, Path, Mapping)):
        spec = load_spec(spec_or_runs)
    else:
        runs = list(spec_or_runs)
        if not runs or not all(isinstance(r, CampaignRun) for r in runs):
            raise CampaignError("run_campaign: expected a spec or a non-empty list of CampaignRun")
        runs = [r if r.index == i else dataclasses.replace(r, index=i) for i, r in enumerate(runs)]
        params = list(dict.fromkeys(k for r in runs for k in r.params))
        spec = Spec(name=name or "campaign", source="<runs>", runs=runs, design="grid", parameters=params)
    runs = spec.runs
    by_id: dict[str, CampaignRun] = {}
    for r in runs:
        if r.run_id in by_id:
            other = by_id[r.run_id]
            raise CampaignError(f"{spec.source}: runs {other.index} and {r.index} simulate the same thing "
                                f"(scenario {r.scenario!r}, {r.params}, seed {r.seed}): a parameter has no effect "
                                "or is listed twice")
        by_id[r.run_id] = r
    out = Path(out_dir)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    if fresh:
        for rid in by_id:
            (runs_dir / f"{rid}.json").unlink(missing_ok=True)
    write_json(out / "campaign.json", {
        "name": spec.name, "source": spec.source, "design": spec.design, "parameters": spec.parameters,
        "runs": [{"run_id": r.run_id, "index": r.index, "scenario": r.scenario, "seed": r.seed, "params": r.params}
                 for r in runs]}, indent=1)
    done, stale = _load_rows(runs_dir, by_id, reuse_stale)
    todo = [r for r in runs if r.run_id not in done]
    reused = len(done)
    rows: dict[str, dict] = {rid: {**row, "index": by_id[rid].index} for rid, row in done.items()}
    bar = None
    if progress:
        from .progress import progress_bar

        bar = progress_bar(total=len(runs), initial=reused, desc=f"campaign {spec.name}", unit="run")
    counts = {"computed": 0, "failed": 0}

    def on_row(row: dict) -> None:
        row = _finite_or_none(row)
        rows[row["run_id"]] = row
        if row["status"] == "failed":
            counts["failed"] += 1
        else:
            counts["computed"] += 1
            write_json(runs_dir / f"{row['run_id']}.json", row, indent=1)
        if bar is not None:
            bar.update()
            bar.set_postfix(tipovers=sum(bool(r.get("tipover")) for r in rows.values()), failed=counts["failed"])

    t0 = time.perf_counter()
    try:
        if todo and scheduler is None and (workers or os.cpu_count() or 1) > 1:
            _warm_up(todo)
        where = _execute(todo, scheduler, workers, on_row)
    finally:
        if bar is not None:
            bar.close()
    ordered = [rows[r.run_id] for r in runs]
    summary = {
        "name": spec.name, "spec": spec.source, "description": spec.description, "design": spec.design,
        "parameters": spec.parameters, "n_runs": len(runs), "computed": counts["computed"], "reused": reused,
        "failed": counts["failed"], "stale": stale, "code": code_fingerprint(), "scheduler": where,
        "wall_seconds": time.perf_counter() - t0,
        **aggregate(ordered, spec.parameters, spec.design),
    }
    failures = [{"run_id": r["run_id"], "scenario": r["scenario"], "params": r["params"], "seed": r["seed"],
                 "error": r["error"]} for r in ordered if r["status"] == "failed"]
    if failures:
        summary["failures"] = failures[:20]
    table_path, summary_path = out / "results.parquet", out / "summary.json"
    _write_table(table_path, ordered, spec.parameters)
    write_json(summary_path, summary, indent=1)
    return CampaignResult(ordered, summary, out, table_path, summary_path)
