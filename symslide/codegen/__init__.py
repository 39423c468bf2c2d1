"""The generated C controller: generation from the derived casadi Functions, build, ctypes bindings, verification."""

from __future__ import annotations

import importlib

__all__ = ["CodegenError", "render", "write", "stale", "MAX_WHEELS", "SUPPORTED_WHEELS", "GeneratedController",
           "load_library", "verify"]

# Loaded on first use: the CLI parser reads verify's defaults without importing casadi.
_WHERE = {"CodegenError": "generator", "render": "generator", "write": "generator", "stale": "generator",
          "MAX_WHEELS": "layout", "SUPPORTED_WHEELS": "layout", "GeneratedController": "bindings",
          "load_library": "bindings", "verify": "verify"}


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
