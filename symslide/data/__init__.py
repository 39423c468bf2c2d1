"""The data sets embedded in symslide.

``virtual_experiment()`` is the push-and-slide log of ``README-virtual-experiment.md``: 40 s of
a three-wheel vehicle on a ceiling board, produced by an independent physics engine (MuJoCo),
with low-level effects the nominal model lacks. It is what the uncertainty identification, the
force-angle study and the discrepancy workflow run on by default.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["VIRTUAL_EXPERIMENT", "path", "virtual_experiment"]

#: File name of the virtual experiment's table (its metadata is ``push-and-slide-1.meta.json``).
VIRTUAL_EXPERIMENT = "push-and-slide-1.csv"


def path(name: str = VIRTUAL_EXPERIMENT) -> Path:
    """Return the file of an embedded data set.

    Parameters
    ----------
    name : str
        A file of ``symslide/data`` (default the virtual experiment's table).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    FileNotFoundError
        If symslide embeds no such file.

    Examples
    --------
    >>> import symslide as ss
    >>> ss.data.path().name
    'push-and-slide-1.csv'
    """
    target = Path(str(resources.files(__name__) / name))
    if not target.is_file():
        raise FileNotFoundError(f"{name}: not an embedded data set of symslide.data")
    return target


def virtual_experiment():
    """Return the embedded virtual push-and-slide experiment as a log.

    Returns
    -------
    symslide.io.Log
        4000 samples at 100 Hz of a 4.04 kg vehicle with three wheels (r_d = 0.084 m,
        h = 0.3 m): pose, twist, commanded and estimated wrenches, FT sensor, noisy pressure
        sensors, references, and the ground truth only a simulation has (``true_fn_*``,
        ``true_gap_*``). Read fresh on every call (change it freely).

    Examples
    --------
    >>> import symslide as ss
    >>> log = ss.data.virtual_experiment()
    >>> log.n_samples, log.n_wheels, log.meta["sample_rate_hz"]
    (4000, 3, 100.0)
    >>> round(float(log.t[-1]), 2)
    39.99
    """
    from ..io.log import read_log

    return read_log(path())
