"""The front door's own functions (re-exported by :mod:`symslide`).

What needs more than one layer below it. Heavy modules are imported on first call, so ``import symslide`` stays fast.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

__all__ = ["simulate"]


def _scenario(item):
    from .sim.scenario import Scenario, load_scenario

    if isinstance(item, Scenario):
        return item
    if isinstance(item, (str, os.PathLike)):
        return load_scenario(item)
    raise TypeError(f"scenario: expected a Scenario, a preset name or a TOML path, got {type(item).__name__}")


def simulate(scenario, backend: str = "compiled", controller: str | None = None, plant: str = "symslide",
             duration: float | None = None, threads: int | None = None, progress: bool = False):
    """Run a scenario, or a batch of them, in closed loop.

    Parameters
    ----------
    scenario : Scenario, str, path-like, or a list of them
        A scenario (:func:`symslide.load_scenario`), a preset name (``paper-a`` ...
        ``paper-d``, ``paper-recovery-0``/``10``/``20``, ``paper-3wheel``,
        ``ceiling-push-3wheel``) or a scenario TOML file. A list (or tuple) is a batch: on the
        compiled backend it runs through :func:`symslide.loop.simulate_batch`, grouped by
        library kind, across ``threads``.
    backend : {"compiled", "python"}
        ``compiled`` (default): the whole loop in C; ``python``: the Python blocks, the
        reference the compiled loop is tested against (slower; needed for ``plant`` other
        than ``symslide`` and for the ``generated-c`` controller).
    controller : str, optional
        Overrides the scenario's controller: ``normal-force`` or ``impedance`` (and
        ``generated-c`` on the Python backend).
    plant : {"symslide", "compiled", "mujoco"}
        The Python backend's plant; the compiled backend steps its own (only ``symslide``).
    duration : float, optional
        Simulated time, s; default each scenario's own.
    threads : int, optional
        Threads of a compiled batch; default min(2, CPUs available). Ignored for one scenario.
    progress : bool
        A progress bar.

    Returns
    -------
    SimulationResult or list of SimulationResult
        One result (``.log``, ``.summary``, ``.error``, ``.to_pandas()``, ``.plot()``) per
        scenario; a list, in order, for a batch. A run that diverged is returned, not raised:
        its ``summary["status"]`` is ``"diverged"`` and ``error`` says why.

    See Also
    --------
    symslide.loop.CompiledLoop : the batch itself, with per-instance arrays (``arrays_``).

    Examples
    --------
    >>> import symslide as ss
    >>> res = ss.simulate("paper-a", duration=1.0)
    >>> res.summary["status"], res.log.n_samples
    ('completed', 100)

    A batch: the same case under both controllers.

    >>> sc = ss.load_scenario("paper-a")
    >>> runs = ss.simulate([sc, sc.replace(controller={"name": "impedance"})], duration=1.0)
    >>> [r.summary["controller"] for r in runs]
    ['normal-force', 'impedance']
    """
    from . import loop

    if isinstance(scenario, Sequence) and not isinstance(scenario, str):
        scenarios = [_scenario(item) for item in scenario]
        if controller is not None:
            scenarios = [sc.replace(controller={"name": controller}) for sc in scenarios]
        if backend != "compiled":
            return [loop.simulate(sc, backend=backend, plant=plant, progress=progress, duration=duration)
                    for sc in scenarios]
        if plant != "symslide":
            raise ValueError(f"plant: the compiled backend steps its own plant; got plant={plant!r} "
                             "(use backend='python' for the MuJoCo peer)")
        return loop.simulate_batch(scenarios, duration=duration, threads=threads, progress=progress)
    return loop.simulate(_scenario(scenario), backend=backend, controller=controller, plant=plant, progress=progress,
                         duration=duration)
