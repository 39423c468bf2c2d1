"""The assembled closed loop with two backends: the Python blocks and the compiled batch.

``simulate(sc, backend="compiled")`` runs one scenario; ``simulate_batch(scenarios)`` many, on
the compiled loop across threads (:mod:`symslide.loop.compiled`). The Python backend is
:func:`symslide.loop.python.simulate`, the reference both are tested against.
"""

from __future__ import annotations

from ..sim.scenario import Scenario
from .compiled import CompiledLoop, Replay, kernel_key, simulate_batch
from .python import SimulationResult, make_controller
from .python import simulate as simulate_python

__all__ = ["BACKENDS", "simulate", "simulate_batch", "simulate_python", "make_controller", "SimulationResult",
           "CompiledLoop", "Replay", "kernel_key"]

#: The closed-loop backends.
BACKENDS = ("compiled", "python")


def simulate(sc: Scenario, backend: str = "compiled", controller: str | None = None, plant: str = "symslide",
             progress: bool = False, duration: float | None = None) -> SimulationResult:
    """Run a scenario in closed loop: its log (the log format) and summary.

    Parameters
    ----------
    sc : Scenario
    backend : {"compiled", "python"}
        ``compiled``: the whole loop in C (:class:`CompiledLoop`); ``python``: the Python blocks
        (:func:`symslide.loop.python.simulate`), with ``plant`` ``symslide`` (the Python plant),
        ``compiled`` (its C step) or ``mujoco``.
    controller : str, optional
        Overrides the scenario's controller (``normal-force``, ``impedance``; ``generated-c``
        on the Python backend).
    duration : float, optional
        Simulated time, s; default the scenario's.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "python":
        return simulate_python(sc, controller, plant=plant, progress=progress, duration=duration)
    if plant != "symslide":
        raise ValueError(f"plant: the compiled backend steps its own plant; got plant={plant!r} "
                         "(use backend='python' for the MuJoCo peer)")
    if controller is not None:
        sc = sc.replace(controller={"name": controller})
    return CompiledLoop([sc], duration=duration).run(progress=progress)[0]
