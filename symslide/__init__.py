"""symslide: contact dynamics, tip-over analysis and normal-force control for aerial robots.

For push-and-slide aerial robots with non-actuated wheels.

The front door, ``import symslide as ss``:

==========================  ==========================================================
``ss.load_scenario``        a scenario: a preset by name or a TOML file
``ss.simulate``             closed-loop runs (one, or a batch); a ``SimulationResult``
                            each, with ``.log``, ``.summary``, ``.to_pandas()``, ``.plot()``
``ss.read_log``,            the log format (CSV or Parquet plus ``.meta.json``), ``ss.Log``
``ss.write_log``
``ss.force_angle``          the force-angle stability measure (``ss.resultant_wrench``
                            gives its wrench from a log)
``ss.sliding_friction``     the friction coefficient while sliding, from the FT sensor
``ss.Discrepancy``          the model-gap estimator: ``Discrepancy(...).fit(log)``
``ss.tune``                 worst-case tuning of k_n, tau_max and the pressure filter
``ss.codegen``              the normal-force controller as C99, written to a folder
``ss.data``                 the embedded data sets: ``ss.data.virtual_experiment()``
==========================  ==========================================================

Everything but the error classes is imported on first use, so ``import symslide`` costs
milliseconds and numpy, casadi and the simulator load only when needed.

Examples
--------
>>> import symslide as ss
>>> res = ss.simulate("paper-a", duration=1.0)
>>> res.summary["status"]
'completed'
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from .errors import InputError, PlausibilityWarning, RunError, SymslideError

if TYPE_CHECKING:  # what the lazy names resolve to, for type checkers and editors
    from . import codegen, data
    from .api import simulate
    from .discrepancy import Discrepancy
    from .friction import FrictionEstimate, sliding_friction
    from .geometry import EndEffector, GeometryError, four_wheel, planar_two_wheel, preset, three_wheel
    from .io.log import Log, read_log, write_log
    from .loop.python import SimulationResult
    from .sim.scenario import Scenario, load_scenario
    from .stability import ForceAngle, force_angle, resultant_wrench
    from .synthesis.tune import tune

#: Lazily imported names: name -> (module, attribute; None for the module itself).
_LAZY = {
    "load_scenario": (".sim.scenario", "load_scenario"), "Scenario": (".sim.scenario", "Scenario"),
    "simulate": (".api", "simulate"), "SimulationResult": (".loop.python", "SimulationResult"),
    "read_log": (".io.log", "read_log"), "write_log": (".io.log", "write_log"), "Log": (".io.log", "Log"),
    "force_angle": (".stability", "force_angle"), "ForceAngle": (".stability", "ForceAngle"),
    "resultant_wrench": (".stability", "resultant_wrench"),
    "sliding_friction": (".friction", "sliding_friction"), "FrictionEstimate": (".friction", "FrictionEstimate"),
    "Discrepancy": (".discrepancy", "Discrepancy"), "tune": (".synthesis.tune", "tune"),
    "codegen": (".codegen", None), "data": (".data", None),
    "EndEffector": (".geometry", "EndEffector"), "GeometryError": (".geometry", "GeometryError"),
    "planar_two_wheel": (".geometry", "planar_two_wheel"), "three_wheel": (".geometry", "three_wheel"),
    "four_wheel": (".geometry", "four_wheel"), "preset": (".geometry", "preset"),
}

__all__ = ["load_scenario", "Scenario", "simulate", "SimulationResult", "read_log", "write_log", "Log",
           "force_angle", "ForceAngle", "resultant_wrench", "sliding_friction", "FrictionEstimate", "Discrepancy",
           "tune", "codegen", "data",
           "EndEffector", "GeometryError", "planar_two_wheel", "three_wheel", "four_wheel", "preset",
           "SymslideError", "InputError", "RunError", "PlausibilityWarning"]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = importlib.import_module(module, __name__)
        if attr is not None:
            value = getattr(value, attr)
        globals()[name] = value  # resolved once
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
