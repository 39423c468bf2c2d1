"""Translate sympy expressions into casadi SX graphs, node by node, sharing common subtrees."""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import casadi as ca
import sympy as sp

__all__ = ["to_casadi", "casadi_function", "Translator"]

_UNARY = {
    sp.sin: ca.sin,
    sp.cos: ca.cos,
    sp.tan: ca.tan,
    sp.asin: ca.asin,
    sp.acos: ca.acos,
    sp.atan: ca.atan,
    sp.exp: ca.exp,
    sp.log: ca.log,
    sp.sinh: ca.sinh,
    sp.cosh: ca.cosh,
    sp.tanh: ca.tanh,
    sp.Abs: ca.fabs,
    sp.sign: ca.sign,
    sp.floor: ca.floor,
    sp.ceiling: ca.ceil,
}


class Translator:
    """Translate sympy expressions to casadi SX, memoized per subexpression."""

    def __init__(self, symbols: Mapping[sp.Symbol, ca.SX]):
        self.memo: dict[sp.Basic, ca.SX] = dict(symbols)

    def __call__(self, expr: sp.Basic) -> ca.SX:
        """Return the casadi counterpart of ``expr``."""
        hit = self.memo.get(expr)
        if hit is not None:
            return hit
        out = self._node(expr)
        self.memo[expr] = out
        return out

    def _node(self, e: sp.Basic) -> ca.SX:
        if e.is_Symbol:
            raise KeyError(f"to_casadi: free symbol {e} has no casadi counterpart")
        if e.is_Integer or e.is_Rational or e.is_Float:
            return ca.SX(float(e))
        if e is sp.pi:
            return ca.SX(float(sp.pi))
        if e is sp.E:
            return ca.SX(float(sp.E))
        if e in (sp.true, sp.false):
            return ca.SX(1.0 if e is sp.true else 0.0)
        if isinstance(e, sp.Piecewise):
            return self._piecewise(e)
        args = [self(a) for a in e.args]
        if isinstance(e, sp.Add):
            return _sum(args)
        if isinstance(e, sp.Mul):
            return _product(args)
        if isinstance(e, sp.Pow):
            base, expo = e.args
            if expo == sp.Rational(1, 2):
                return ca.sqrt(args[0])
            if expo == -sp.Rational(1, 2):
                return 1 / ca.sqrt(args[0])
            if expo.is_Integer:
                n = int(expo)
                if n == -1:
                    return 1 / args[0]
                return args[0] ** n
            return ca.power(args[0], args[1])
        if isinstance(e, sp.atan2):
            return ca.atan2(args[0], args[1])
        if isinstance(e, (sp.Max,)):
            return _fold(ca.fmax, args)
        if isinstance(e, (sp.Min,)):
            return _fold(ca.fmin, args)
        if isinstance(e, sp.StrictGreaterThan):
            return args[0] > args[1]
        if isinstance(e, sp.GreaterThan):
            return args[0] >= args[1]
        if isinstance(e, sp.StrictLessThan):
            return args[0] < args[1]
        if isinstance(e, sp.LessThan):
            return args[0] <= args[1]
        if isinstance(e, sp.And):
            return _fold(ca.logic_and, args)
        if isinstance(e, sp.Or):
            return _fold(ca.logic_or, args)
        if isinstance(e, sp.Not):
            return ca.logic_not(args[0])
        fn = _UNARY.get(e.func)
        if fn is not None:
            return fn(args[0])
        raise NotImplementedError(f"to_casadi: no translation for {e.func.__name__} in {e}")

    def _piecewise(self, e: sp.Piecewise) -> ca.SX:
        # Build from the last branch backwards: the first true condition wins, as in sympy.
        out: ca.SX | None = None
        for value, cond in reversed(e.args):
            v = self(value)
            if cond is sp.true:
                out = v
                continue
            if out is None:
                raise ValueError(f"to_casadi: Piecewise without a default branch: {e}")
            out = ca.if_else(self(cond), v, out)
        if out is None:
            raise ValueError(f"to_casadi: Piecewise without branches: {e}")
        return out


def _sum(args: Sequence[ca.SX]) -> ca.SX:
    out = args[0]
    for a in args[1:]:
        out = out + a
    return out


def _product(args: Sequence[ca.SX]) -> ca.SX:
    out = args[0]
    for a in args[1:]:
        out = out * a
    return out


def _fold(op, args: Sequence[ca.SX]) -> ca.SX:
    out = args[0]
    for a in args[1:]:
        out = op(out, a)
    return out


def to_casadi(exprs: Iterable[sp.Basic], symbols: Mapping[sp.Symbol, ca.SX]) -> list[ca.SX]:
    """Translate sympy expressions to casadi SX, given the SX for each free symbol."""
    tr = Translator(symbols)
    return [tr(sp.sympify(e)) for e in exprs]


def casadi_function(
    name: str,
    inputs: Sequence[tuple[str, sp.Matrix | Sequence[sp.Symbol]]],
    outputs: Sequence[tuple[str, sp.Matrix]],
) -> ca.Function:
    """Return a named ``ca.Function`` from sympy inputs (symbol vectors) and matrix outputs.

    Inputs and outputs keep their names and shapes (column vectors stay vectors, matrices stay
    matrices), so that the generated function reads like the derivation.
    """
    sx_in, mapping = [], {}
    for in_name, syms in inputs:
        syms = list(sp.Matrix(syms))
        sx = ca.SX.sym(in_name, len(syms))
        for k, s in enumerate(syms):
            if not isinstance(s, sp.Symbol):
                raise TypeError(f"casadi_function {name}: input {in_name}[{k}] = {s} is not a symbol")
            mapping[s] = sx[k]
        sx_in.append(sx)
    tr = Translator(mapping)
    sx_out = []
    for out_name, mat in outputs:
        mat = sp.Matrix(mat)
        cells = [tr(mat[i, j]) for j in range(mat.cols) for i in range(mat.rows)]
        sx_out.append(ca.reshape(ca.vertcat(*cells), mat.rows, mat.cols) if cells else ca.SX(mat.rows, mat.cols))
    return ca.Function(
        name, sx_in, sx_out, [n for n, _ in inputs], [n for n, _ in outputs]
    )
