"""A numpy printer for generated code: broadcasting Max/Min, fully qualified numpy names."""

from __future__ import annotations

from sympy.printing.numpy import NumPyPrinter

__all__ = ["NumpyPrinter"]


class NumpyPrinter(NumPyPrinter):
    """NumPyPrinter whose Max/Min broadcast (numpy.amax over a tuple does not)."""

    def __init__(self, settings=None):
        super().__init__({"fully_qualified_modules": True, "inline": True, **(settings or {})})

    def _fold(self, fn: str, args) -> str:
        out = self._print(args[0])
        for a in args[1:]:
            out = f"numpy.{fn}({out}, {self._print(a)})"
        return out

    def _print_Max(self, expr):
        return self._fold("maximum", expr.args)

    def _print_Min(self, expr):
        return self._fold("minimum", expr.args)
