"""Straight-line symbolic programs: named intermediate quantities, as a derivation is written.

A derivation builds a :class:`Program` one equation at a time (``let``), each intermediate
getting a symbol of its own. The same program is then expanded to a single sympy expression,
evaluated exactly, translated to a casadi Function, printed as a vectorized numpy module and
written out as Markdown with LaTeX: one source, several faces.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import casadi as ca
import sympy as sp

from .to_casadi import Translator
from .to_numpy import NumpyPrinter

__all__ = ["Program"]

_SUFFIX3 = ("x", "y", "z")


def _as_matrix(value) -> sp.Matrix:
    return sp.Matrix(value) if isinstance(value, (sp.MatrixBase, list, tuple)) else sp.Matrix([value])


@dataclass
class Program:
    """A named sequence of assignments from input symbols to outputs.

    Parameters
    ----------
    name : str
        Function name used for the casadi Function and the numpy function.
    inputs : sequence of (str, sympy.Matrix)
        Named inputs, each a column of symbols.
    doc : str
        One-paragraph description, copied into generated code and documents.
    """

    name: str
    inputs: Sequence[tuple[str, sp.Matrix]]
    doc: str = ""
    steps: list[tuple[sp.Symbol, sp.Expr, str]] = field(default_factory=list)
    outputs: list[tuple[str, sp.Matrix]] = field(default_factory=list)
    notes: dict[str, str] = field(default_factory=dict)

    # --- building ----------------------------------------------------------------------
    def let(self, name: str, value, note: str = "", latex: str | None = None):
        """Define the intermediate ``name = value``; returns its symbol(s) in value's shape.

        ``note`` opens a new paragraph of the document; without one (or a ``latex`` group name)
        the equation joins the previous paragraph.
        """
        if latex is None:
            latex = name if (note or not self.steps) else self.steps[-1][2]
        mat = _as_matrix(value)
        if mat.shape == (1, 1) and not isinstance(value, sp.MatrixBase):
            sym = sp.Symbol(name, real=True)
            self.steps.append((sym, sp.sympify(mat[0]), latex))
            if note:
                self.notes[latex] = note
            return sym
        syms = []
        for k in range(len(mat)):
            if mat.cols == 1 and mat.rows == 3:
                sname = f"{name}_{_SUFFIX3[k]}"
            elif mat.cols == 1:
                sname = f"{name}_{k}"
            else:
                sname = f"{name}_{k // mat.cols}{k % mat.cols}"
            sym = sp.Symbol(sname, real=True)
            self.steps.append((sym, sp.sympify(mat[k]), latex))
            syms.append(sym)
        if note:
            self.notes[latex] = note
        return sp.Matrix(mat.rows, mat.cols, syms)

    def output(self, name: str, value) -> None:
        """Declare an output (scalar, vector or matrix expression in defined symbols)."""
        self.outputs.append((name, _as_matrix(value)))

    # --- faces -------------------------------------------------------------------------
    def input_symbols(self) -> list[sp.Symbol]:
        """Return every input symbol, in input order."""
        return [s for _, m in self.inputs for s in m]

    def expand(self, expr):
        """Substitute every intermediate: the expression in input symbols only."""
        for sym, value, _ in reversed(self.steps):
            expr = expr.xreplace({sym: value})
        return expr

    def evaluate(self, values: Mapping[str, Sequence[float]], precision: int = 40) -> dict[str, sp.Matrix]:
        """Evaluate step by step in ``precision``-digit arithmetic (the sympy reference)."""
        env: dict[sp.Symbol, sp.Expr] = {}
        for name, syms in self.inputs:
            vals = list(values[name])
            for s, v in zip(syms, vals):
                env[s] = sp.Float(v, precision)
        for sym, expr, _ in self.steps:
            env[sym] = sp.N(expr.xreplace(env), precision)
        return {name: mat.xreplace(env).evalf(precision) for name, mat in self.outputs}

    def casadi(self) -> ca.Function:
        """Return the program as a named ``ca.Function`` (inputs and outputs keep names and shapes)."""
        sx_in, mapping = [], {}
        for in_name, syms in self.inputs:
            sx = ca.SX.sym(in_name, len(syms))
            for k, s in enumerate(syms):
                mapping[s] = sx[k]
            sx_in.append(sx)
        tr = Translator(mapping)
        for sym, expr, _ in self.steps:
            tr.memo[sym] = tr(expr)
        sx_out = []
        for _, mat in self.outputs:
            cells = [tr(mat[i, j]) for j in range(mat.cols) for i in range(mat.rows)]
            sx_out.append(ca.reshape(ca.vertcat(*cells), mat.rows, mat.cols))
        return ca.Function(
            self.name, sx_in, sx_out, [n for n, _ in self.inputs], [n for n, _ in self.outputs]
        )

    def numpy_source(self) -> str:
        """Source of a vectorized numpy function: inputs broadcast, components on the last axis.

        Vector outputs get a trailing axis; matrix outputs two.
        """
        printer = NumpyPrinter()
        args = [n for n, _ in self.inputs]
        doc = self.doc.strip().replace('"""', "'''")
        lines = [f"def {self.name}({', '.join(args)}):", f'    """{doc}"""']
        for name in args:
            lines.append(f"    {name} = numpy.asarray({name}, dtype=float)")
        shapes = ", ".join(f"{n}.shape[:-1]" for n in args)
        lines.append(f"    _shape = numpy.broadcast_shapes({shapes})")
        for name, syms in self.inputs:
            for k, s in enumerate(syms):
                lines.append(f"    {s.name} = {name}[..., {k}]")
        for sym, expr, _ in self.steps:
            lines.append(f"    {sym.name} = {printer.doprint(expr)}")
        names = []
        for name, mat in self.outputs:
            cells = [f"numpy.broadcast_to({printer.doprint(e)}, _shape)" for e in mat]
            if mat.shape == (1, 1):
                lines.append(f"    {name} = numpy.array({cells[0]}, dtype=float)")
            elif mat.cols == 1:
                lines.append(f"    {name} = numpy.stack([{', '.join(cells)}], axis=-1)")
            else:
                lines.append(
                    f"    {name} = numpy.stack([{', '.join(cells)}], axis=-1)"
                    f".reshape(_shape + ({mat.rows}, {mat.cols}))"
                )
            names.append(name)
        lines.append(f"    return {', '.join(names)}")
        return "\n".join(lines)

    def markdown(self) -> str:
        """Return the program as a Markdown section with one LaTeX equation per quantity."""
        out = [f"## `{self.name}`", "", self.doc.strip(), ""]
        ins = ", ".join(
            f"${sp.latex(sp.Symbol(n))}$ = $({', '.join(sp.latex(s) for s in m)})$" for n, m in self.inputs
        )
        out += [f"Inputs: {ins}", ""]
        grouped: dict[str, list[tuple[sp.Symbol, sp.Expr]]] = {}
        order: list[str] = []
        for sym, expr, group in self.steps:
            if group not in grouped:
                grouped[group] = []
                order.append(group)
            grouped[group].append((sym, expr))
        for group in order:
            items = grouped[group]
            note = self.notes.get(group, "")
            if note:
                out.append(f"{note}")
                out.append("")
            out.append("$$")
            out.append(r"\begin{aligned}")
            out.append(" \\\\\n".join(f"{sp.latex(s)} &= {sp.latex(e)}" for s, e in items))
            out.append(r"\end{aligned}")
            out.append("$$")
            out.append("")
        out += ["Outputs:", "", "$$", r"\begin{aligned}"]
        rows = []
        for n, m in self.outputs:
            label = n.replace("_", r"\_")
            rows.append(f"\\mathrm{{{label}}} &= {sp.latex(m if m.shape != (1, 1) else m[0])}")
        out.append(" \\\\\n".join(rows))
        out += [r"\end{aligned}", "$$", ""]
        return "\n".join(out)
