"""The generated C controller: generation from the derived casadi Functions, build, ctypes bindings, verification."""

from .generator import CodegenError, render, stale, write
from .layout import MAX_WHEELS, SUPPORTED_WHEELS

__all__ = ["CodegenError", "render", "write", "stale", "MAX_WHEELS", "SUPPORTED_WHEELS", "GeneratedController",
           "load_library"]


def __getattr__(name):
    # The bindings import the control and sim packages; load them on first use only.
    if name in ("GeneratedController", "load_library"):
        from . import bindings

        return getattr(bindings, name)
    raise AttributeError(name)
