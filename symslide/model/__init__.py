"""The derived model: serialized casadi Functions and generated numpy modules, loaded once.

Everything here is produced by the scripts in ``derivations/`` (``symslide derive``); nothing is
derived at import time.
"""

from __future__ import annotations

import functools
import importlib
from pathlib import Path

import casadi as ca

__all__ = ["DATA_DIR", "function", "numpy_module", "available_functions"]

DATA_DIR = Path(__file__).resolve().parent / "data"


def available_functions() -> list[str]:
    """Return the names of the derived casadi Functions shipped with the package."""
    return sorted(p.stem for p in DATA_DIR.glob("*.casadi"))


@functools.lru_cache(maxsize=None)
def function(name: str) -> ca.Function:
    """Return the derived casadi Function ``name`` (e.g. ``wheel_contact_spatial``)."""
    path = DATA_DIR / f"{name}.casadi"
    if not path.exists():
        raise KeyError(
            f"model function {name!r} not found in {DATA_DIR}; available: {available_functions()}; "
            "run `symslide derive` to regenerate the model"
        )
    return ca.Function.deserialize(path.read_text())


@functools.lru_cache(maxsize=None)
def numpy_module(name: str):
    """Return the generated numpy module ``name`` (``force_angle``, ``planar``, ``spatial``)."""
    return importlib.import_module(f"symslide.model.generated.{name}")
