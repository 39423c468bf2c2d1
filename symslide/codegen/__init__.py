"""The generated C controller: generation from the derived casadi Functions, build, ctypes bindings, verification.

:mod:`symslide.codegen.verify` (C against Python, block and closed loop) and
:mod:`symslide.codegen.cost` (time per step in a recorded closed loop) run the closed loop of
:mod:`symslide.loop`, a layer above this package: they sit with the studies
(``tests/test_layers.py``), and the package does not re-export them.

The package itself is callable: ``symslide.codegen(out)`` is :func:`generate` (so that
``import symslide as ss; ss.codegen(out)`` writes the controller while ``ss.codegen.generator``
and the other submodules stay reachable under the same name).
"""

from __future__ import annotations

import importlib
import sys
import types
from pathlib import Path

__all__ = ["generate", "BUILD_PRODUCTS", "CodegenError", "render", "write", "stale", "MAX_WHEELS", "SUPPORTED_WHEELS",
           "GeneratedController", "load_library"]

# Loaded on first use: the CLI parser reads verify's defaults without importing casadi.
_WHERE = {"CodegenError": "generator", "render": "generator", "write": "generator", "stale": "generator",
          "MAX_WHEELS": "layout", "SUPPORTED_WHEELS": "layout", "GeneratedController": "bindings",
          "load_library": "bindings"}


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Files ``make`` builds in a generated folder: an output folder may hold them (not foreign).
BUILD_PRODUCTS = ("*.o", "*.a", "*.so", "tests/test_controller", "tests/test_controller_san", "*.dSYM/*")


def generate(out, wheels=None, *, force: bool = False) -> list[Path]:
    """Write the normal-force controller as C99 into a folder (``symslide codegen --out``).

    Parameters
    ----------
    out : str or path-like
        The folder (created). One that holds files symslide did not write, or that were changed
        since, is refused unless ``force``; the files written are listed in
        ``out/.symslide-manifest.json``.
    wheels : sequence of int, optional
        Wheel counts to serve (2 is the planar model); default every supported one, 2 to 6.
    force : bool
        Write into a folder with foreign or changed files.

    Returns
    -------
    list of pathlib.Path
        The files written: the controller's C sources and header, a Makefile, its C tests and
        ``symslide_controller.json`` (the wheel counts and the hashes of the derived sources).

    Raises
    ------
    CodegenError
        A wheel count the derived controllers do not serve.
    symslide.errors.InputError
        An output folder that cannot be used.

    Examples
    --------
    >>> import tempfile
    >>> import symslide as ss
    >>> with tempfile.TemporaryDirectory() as out:
    ...     files = ss.codegen(out, wheels=[3])
    ...     for name in sorted(str(p.relative_to(out)) for p in files):
    ...         print(name)
    Makefile
    README.md
    symslide_controller.c
    symslide_controller.h
    symslide_controller.json
    symslide_controller_gen.c
    tests/test_controller.c

    Build it with ``make -C out`` (``make -C out check`` runs its C tests).
    """
    from ..output import OutputFolder
    from .generator import function_for, write
    from .layout import SUPPORTED_WHEELS

    wheels = SUPPORTED_WHEELS if wheels is None else tuple(wheels)
    for n in wheels:  # a bad count is found before the folder is looked at
        function_for(n)
    with OutputFolder(out, "out", force=force, ignore=BUILD_PRODUCTS):
        written = write(out, wheels)
    return written


class _CallablePackage(types.ModuleType):
    """The package's type: calling it calls :func:`generate`."""

    def __call__(self, out, wheels=None, *, force: bool = False) -> list[Path]:
        return generate(out, wheels, force=force)

    __call__.__doc__ = generate.__doc__


sys.modules[__name__].__class__ = _CallablePackage
