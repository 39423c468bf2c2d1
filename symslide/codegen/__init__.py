"""The generated C controller: generation from the derived casadi Functions, build, ctypes bindings, verification.

:mod:`symslide.codegen.verify` (C against Python, block and closed loop) and
:mod:`symslide.codegen.cost` (time per step in a recorded closed loop) run the closed loop of
:mod:`symslide.loop`, a layer above this package: they sit with the studies
(``tests/test_layers.py``), and the package does not re-export them.
"""

from __future__ import annotations

import importlib

__all__ = ["CodegenError", "render", "write", "stale", "MAX_WHEELS", "SUPPORTED_WHEELS", "GeneratedController",
           "load_library"]

# Loaded on first use: the CLI parser reads verify's defaults without importing casadi.
_WHERE = {"CodegenError": "generator", "render": "generator", "write": "generator", "stale": "generator",
          "MAX_WHEELS": "layout", "SUPPORTED_WHEELS": "layout", "GeneratedController": "bindings",
          "load_library": "bindings"}


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
