"""The plant's hot path generated and compiled: the same step as :mod:`symslide.sim.plant`, in C.

``CompiledSpatialPlant`` and ``CompiledPlanarPlant`` are the Python plants (same constructor,
parameters, validation, ``resting_state``, ``rotation``) whose ``step`` runs in C:

* the model terms (M, bias = C nu + g, gaps, frames, J_n, J_t) are casadi's generated C of the
  plant's own packed Function ``plant._packed.fn``, and the position rate the generated C of the
  derived kinematics: no equation is copied by hand. The tables that pick the blocks out of the
  packed vector are made by running the plant's own ``_terms`` on a vector of indices;
* the wheel geometry is an input of the packed Function (the plant's wheel vector: per wheel
  its centre in B, rim radius and, spatial, rolling direction; ``SpatialPlant.wheel_vector``),
  carried in each instance's parameter vector, so one library serves every geometry with the
  same number of wheels and a batch may give each vehicle its own wheel distance;
* the hand-written C in ``symslide/sim/csrc`` mirrors ``_Plant.step``,
  ``ContactProblem.solve``/``_lcp``/``_reduced`` (the velocity-level LCP, rigid and compliant)
  and ``lcp.lemke``/``solve_lcp`` (lexicographic pivoting, the tie-tolerance retries, the
  verification), and the plants' ``_integrate``;
* a warm start tries the previous step's complementary basis first: the linear system of that
  basis is solved (reduced by the sliding wheels' slacks: a sliding wheel's normal impulse is
  the sum of its basic friction impulses) and every complementarity condition of the full LCP
  verified to round-off (``WARM_TOLERANCE`` relative to the problem's scale); only if that
  fails does Lemke run. The results agree with the Python plant to round-off, not bit for bit
  (other summation orders).

``step_many(x, wrench, n)`` holds the wrench for n steps inside C. :class:`BatchedPlant`
advances B independent vehicles (one time step; each vehicle with its own mass properties,
surface, wheel geometry, contact parameters, friction and wrench: inputs of the model terms or
of the solver) in one C call, on up to ``threads`` POSIX threads (a persistent pool).

A solver failure raises the plant's :class:`~symslide.sim.plant.SimulationError` with the step,
the state, the wrench and the failing problem's data (its ``__cause__`` is the
:class:`~symslide.sim.lcp.LCPError` carrying ``M`` and ``q``), as the Python plant does.

The library is built once per machine per model (the plant's packed Function: plant kind and
number of wheels; vehicle, surface, dt and the wheel geometry are its inputs) and number of
friction directions (the plants' own, its loops unrolled; a batch whose instances differ in it
gets a library for any number) with :mod:`symslide.model.compiled`'s cache and compiler (about
15 s for the 3-wheel plant with gcc -O3); building needs a C compiler
(:class:`~symslide.model.compiled.CompilerNotFoundError` otherwise).
"""

from __future__ import annotations

import copy
import ctypes
import dataclasses
import functools
import inspect
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import casadi as ca
import numpy as np

from ..model import compiled as _compiled
from . import lcp as _lcp
from .contact import ContactParams, Surface, friction_polygon
from .lcp import LCPError
from .plant import PlanarPlant, SimulationError, SpatialPlant, StepInfo, _Packed

__all__ = ["CompiledSpatialPlant", "CompiledPlanarPlant", "BatchedPlant", "BatchStepInfo", "PlantKernel",
           "compiled_plant", "MAX_WHEELS", "MAX_DIRECTIONS", "WARM_TOLERANCE"]

CSRC = Path(__file__).resolve().parent / "csrc"
MAX_WHEELS = 6  #: the C buffers' bound on wheels
MAX_DIRECTIONS = 8  #: the C buffers' bound on friction directions per wheel
#: A warm-start basis is accepted when it verifies to round-off, each quantity in its own units:
#: its basic z >= -tol max |z|, nonbasic w >= -tol s_w and basic |w| <= tol s_w, with
#: tol = WARM_TOLERANCE and s_w the largest |q| or |LM z| over the rows (solve_lcp accepts
#: 1e-9 max(1, |q|)).
WARM_TOLERANCE = 1e-12
_WARM_PIVOT_TOL = 1e-13  # relative pivot below which a warm-start basis counts as singular
#: Principal pivots tried on a warm-start basis that fails (the most violated pair flipped),
#: compliant contact only: rigid contact with friction can have several LCP solutions (the
#: matrix is not monotone) and a repaired basis may land on another one than Lemke's, so rigid
#: contact tries the previous basis alone.
WARM_REPAIRS = 4
_LEMKE_ITER_FACTOR = 50  # lcp.lemke: max_iterations = 50 (n + 1)

# Parameter vector of one instance (names -> offsets are generated into the C source).
_P_SCALARS = ("DT", "RIGID", "K", "STAB", "MARGIN", "MAXIT", "WARM")
_STATS = ("steps", "lcp_steps", "warm_tried", "warm_accepted", "lemke", "reduced", "pivots", "warm_repaired")
_LOCK = threading.RLock()
_MODELS: dict[str, "_Model"] = {}

# Outcome codes of one Lemke attempt, as in csrc/lcp.h, and lcp.py's messages for them.
_ATTEMPT_MESSAGES = {1: "lemke: ray termination (no solution reachable from this start)",
                     2: "lemke: iteration limit reached", 3: "lemke: non-finite problem data"}


def _base(plant) -> type[SpatialPlant] | type[PlanarPlant]:
    """Return the Python plant class of ``plant`` (compiled or not)."""
    for cls in (SpatialPlant, PlanarPlant):
        if isinstance(plant, cls):
            return cls
    raise TypeError(f"expected a SpatialPlant or PlanarPlant, got {type(plant).__name__}")


class _FixedPacked:
    """Stands in for a plant's ``_Packed``: returns the blocks of a given flat vector."""

    __call__ = _Packed.__call__

    def __init__(self, packed: _Packed, flat: np.ndarray):
        self.layout = packed.layout
        self.fn = lambda *_: flat


def _terms_of_flat(plant, flat: np.ndarray):
    """Return the plant's own ``_terms`` applied to a given packed vector (no casadi evaluation)."""
    proxy = SimpleNamespace(_packed=_FixedPacked(plant._packed, flat), geometry=plant.geometry,
                            wheels=plant.wheels, env=plant.env)
    # the proxy duck-types the few plant attributes ``_terms`` reads
    return _base(plant)._terms(cast(Any, proxy), None)


def _constant_block(fn: ca.Function, index: np.ndarray) -> bool:
    """Tell whether entries of the packed Function's output depend on the vehicle alone.

    Whether the entries ``index`` of the packed Function's output depend neither on the state
    nor on the wheels (the body-frame mass matrix: a function of the instance's vehicle, the
    environment input, alone).
    """
    if not fn.is_a("SXFunction"):
        return False
    sym = fn.sx_in()
    out = fn.call(sym)[0]
    block = ca.vertcat(*[out[int(i)] for i in np.asarray(index).ravel()])
    return not ca.depends_on(block, ca.vertcat(*[ca.vec(s) for s in sym[:2]]))


def _c_double(x: float) -> str:
    return f"{float(x).hex()} /* {float(x)!r} */"


# --- the generated library -------------------------------------------------------------------
class _Model:
    """The compiled step of one model for a fixed number of friction directions.

    The model is the plant kind and number of wheels; ``k_fixed`` is the number of friction
    directions per wheel (0: any, read from each instance's parameters).
    """

    def __init__(self, plant, k_fixed: int):
        self.k_fixed = int(k_fixed)
        base = _base(plant)
        self.spatial = base is SpatialPlant
        n = plant.geometry.n_wheels
        if n > MAX_WHEELS:
            raise ValueError(f"geometry: the compiled plant supports up to {MAX_WHEELS} wheels, got {n}")
        self.n_wheels, self.n_dof = n, plant.n_dof
        self.n_wheel_params = plant.n_wheel_params
        self.n_wheel_vector = n * plant.n_wheel_params
        self.wheel_vector = type(plant).wheel_vector  # (points, radius, rolling) -> the vector
        self.n_x = 13 if self.spatial else 6
        fn = plant._packed.fn
        self.n_terms = int(fn.nnz_out(0))
        # Index tables: the plant's _terms on the vector (1, 2, ...); 0 marks a structural zero.
        M, bias, gaps, J_n, J_t, (points, normals, tangents) = _terms_of_flat(
            plant, np.arange(1, self.n_terms + 1, dtype=float))
        self.n_t = J_t.shape[1]
        self.gather = {k: np.asarray(v, dtype=np.intp) for k, v in
                       dict(gaps=gaps, points=points, normals=normals, tangents=tangents).items()}
        idx = {k: np.asarray(v, dtype=np.int64) - 1 for k, v in
               dict(M=M, bias=bias, gap=gaps, Jn=J_n, Jt=J_t).items()}
        if any(np.any(v < 0) for v in idx.values()):
            raise RuntimeError("compiled plant: a model term is a structural zero of the packed vector")
        # Frames for StepInfo (-1: a structural zero, e.g. the planar plant's y components).
        idx.update(points=self.gather["points"] - 1, normals=self.gather["normals"] - 1,
                   tangents=self.gather["tangents"] - 1)
        # Layouts shared with C.
        self.P = {k: i for i, k in enumerate(_P_SCALARS)}
        off = len(_P_SCALARS)
        self.P["STIFF"], self.P["DAMP"], self.P["DIRS"] = off, off + n, off + 2 * n
        self.P["WHEELS"] = off + 2 * n + n * MAX_DIRECTIONS * self.n_t  # the packed Function's wheel input
        self.P["ENV"] = self.P["WHEELS"] + self.n_wheel_vector  # its environment input (vehicle, surface, dt)
        self.n_env = plant.n_env
        self.n_p = self.P["ENV"] + self.n_env
        # Output of a step: normal forces, friction forces, modes, gaps, residual, iterations,
        # warm start used, contact points and contact forces (the StepInfo).
        T = self.n_t
        self.O = {"LAM": 0, "FRIC": n, "MODE": n + n * T, "GAP": 2 * n + n * T, "RES": 3 * n + n * T,
                  "ITER": 3 * n + n * T + 1, "WARM": 3 * n + n * T + 2, "POINTS": 3 * n + n * T + 3,
                  "FORCES": 6 * n + n * T + 3}
        self.n_out = 9 * n + n * T + 3
        # Instance memory: the warm-start basis (a bit mask per wheel), then the M of the cached
        # inverse, M^-1 and its flags (valid, diagonal).
        self.n_mem = n + 2 * self.n_dof ** 2 + 2
        nmax = n * (MAX_DIRECTIONS + 2)
        self.nmax = nmax
        self.n_ties = len(_lcp.TIE_TOLERANCES)
        self.E = {"STAGE": 0, "NFULL": 1, "NSUB": 2, "RRES": 3, "RMINW": 4, "ATT_FULL": 5,
                  "ATT_SUB": 5 + 5 * self.n_ties}
        self.E["MFULL"] = self.E["ATT_SUB"] + 5 * self.n_ties
        self.E["QFULL"] = self.E["MFULL"] + nmax * nmax
        self.E["MSUB"] = self.E["QFULL"] + nmax
        self.E["QSUB"] = self.E["MSUB"] + nmax * nmax
        self.n_err = self.E["QSUB"] + nmax
        self.source = self._source(plant, fn, idx)
        stem = f"{self.stem}_{'spatial' if self.spatial else 'planar'}{n}_k{self.k_fixed or 'any'}"
        self.lib, self.path = _compiled.load_kernel(stem, self.source, self.extra_sources())
        self._bind()

    #: The library's file name stem.
    stem = "plant"

    def extra_functions(self, plant) -> list:
        """Return the further casadi Functions generated into the step's translation unit.

        Casadi Functions generated into the step's translation unit besides the model terms
        and the kinematics (an extension's; none here).
        """
        return []

    def tail(self, plant) -> str:
        """C appended to the step's translation unit (an extension's; none here)."""
        return ""

    def extra_sources(self) -> dict[str, str]:
        """Further files of the library (name -> text; ``.c`` files are compiled with it)."""
        return {}

    # --- C source --------------------------------------------------------------------------
    def _source(self, plant, fn: ca.Function, idx: dict) -> str:
        kin = _compiled.restricted_function(plant._kin, [plant._kin.name_out(0)], "symslide_plant_rate")
        cg = ca.CodeGenerator("symslide_plant", {"with_header": False, "casadi_int": "long long int",
                                                 "casadi_real": "double", "with_mem": False})
        cg.add(fn)
        cg.add(kin)
        extra = self.extra_functions(plant)
        for f in extra:
            cg.add(f)
        sizes = {k: max(1, *(int(getattr(f, k)()) for f in (fn, kin, *extra)))
                 for k in ("sz_arg", "sz_res", "sz_iw", "sz_w")}
        pivot_tol = inspect.signature(_lcp.lemke).parameters["pivot_tol"].default
        tolerance = inspect.signature(_lcp.solve_lcp).parameters["tolerance"].default

        def table(name, arr):
            arr = np.asarray(arr, dtype=np.int64)
            dims = "".join(f"[{d}]" for d in arr.shape)
            body = ", ".join(str(int(v)) for v in arr.ravel())
            return f"static const int {name}{dims} = {{{body}}};\n"  # C accepts the flat brace list

        defs = [
            f"#define SS_SPATIAL {1 if self.spatial else 0}",
            f"#define SS_NX {self.n_x}", f"#define SS_NDOF {self.n_dof}", f"#define SS_NW {self.n_wheels}",
            f"#define SS_NT {self.n_t}", f"#define SS_KMAX {MAX_DIRECTIONS}", f"#define SS_NTERMS {self.n_terms}",
            f"#define SS_KFIXED {self.k_fixed}",
            f"#define SS_NRATE {int(kin.nnz_out(0))}",
            f"#define SS_M_CONSTANT {1 if _constant_block(fn, idx['M']) else 0}",
            f"#define SS_KIN_POSE_OFFSET {3 if self.spatial else 2}",
            f"#define SS_TERMS {fn.name()}", f"#define SS_KIN {kin.name()}",
            *(f"#define SS_{k.upper()} {v}" for k, v in sizes.items()),
            *(f"#define SS_P_{k} {v}" for k, v in self.P.items()), f"#define SS_NP {self.n_p}",
            *(f"#define SS_O_{k} {v}" for k, v in self.O.items()), f"#define SS_NOUT {self.n_out}",
            f"#define SS_NTIES {self.n_ties}", f"#define SS_PIVOT_TOL {_c_double(pivot_tol)}",
            f"#define SS_LCP_TOLERANCE {_c_double(tolerance)}",
            f"#define SS_LEMKE_ITER_FACTOR {_LEMKE_ITER_FACTOR}",
            f"#define SS_WARM_TOLERANCE {_c_double(WARM_TOLERANCE)}",
            f"#define SS_WARM_PIVOT_TOL {_c_double(_WARM_PIVOT_TOL)}",
            f"#define SS_WARM_REPAIRS {WARM_REPAIRS}",
        ]
        ties = ", ".join(_c_double(t) for t in _lcp.TIE_TOLERANCES)
        config = ("\n".join(defs) + "\n" + f"static const double ss_tie_tolerances[{self.n_ties}] = {{{ties}}};\n"
                  + table("ss_idx_M", idx["M"]) + table("ss_idx_bias", idx["bias"]) + table("ss_idx_gap", idx["gap"])
                  + table("ss_idx_Jn", idx["Jn"]) + table("ss_idx_Jt", idx["Jt"])
                  + table("ss_idx_points", idx["points"]) + table("ss_idx_normals", idx["normals"])
                  + table("ss_idx_tangents", idx["tangents"]))
        step = (CSRC / "plant_step.c").read_text().replace('#include "lcp.h"', (CSRC / "lcp.h").read_text())
        header = (f"/* symslide compiled plant ({'spatial' if self.spatial else 'planar'}, {self.n_wheels} "
                  "wheels), generated by symslide.sim.compiled_plant from the plant's packed casadi "
                  "Function and symslide/sim/csrc; do not edit. */\n"
                  "#include <math.h>\n#include <stdint.h>\n"
                  '#define SYMSLIDE_EXPORT __attribute__((visibility("default")))\n'
                  "#define CASADI_SYMBOL_EXPORT /* the casadi functions stay internal */\n")
        return (header + "/* ---- casadi CodeGenerator output ---- */\n" + cg.dump()
                + "/* ---- generated configuration ---- */\n" + config + step + self.tail(plant))

    def _bind(self) -> None:
        vp, i64 = ctypes.c_void_p, ctypes.c_int64
        self.lib.ss_cpu_has_avx2.restype = i64
        self.has_avx2 = hasattr(self.lib, "ss_run_avx2") and bool(self.lib.ss_cpu_has_avx2())
        self.isas = ("default", "avx2") if self.has_avx2 else ("default",)
        self.c_run, self.c_run_packed = {}, {}
        for isa in self.isas:
            suffix = "" if isa == "default" else "_" + isa
            fn = getattr(self.lib, "ss_run" + suffix)
            fn.argtypes, fn.restype = [i64] + [vp] * 10, i64
            packed = getattr(self.lib, "ss_run_packed" + suffix)
            packed.argtypes, packed.restype = [i64, vp], i64
            self.c_run[isa], self.c_run_packed[isa] = fn, packed
        self.c_batch = self.lib.ss_batch
        self.c_batch.argtypes = [i64, i64] + [vp] * 7 + [i64, vp, i64]
        self.c_batch.restype = i64
        layout = np.zeros(16, np.int64)
        self.lib.ss_layout.argtypes, self.lib.ss_layout.restype = [vp], i64
        self.lib.ss_layout(layout.ctypes.data)
        expect = [self.n_x, self.n_dof, self.n_wheels, self.n_t, self.n_terms, self.n_p, self.n_out,
                  self.n_err, len(_STATS), self.n_mem]
        if list(layout[:10]) != expect:
            raise RuntimeError(f"compiled plant {self.path}: layout {list(layout[:10])} != {expect}")

    def isa(self, isa: str) -> str:
        """Resolve an instruction-set request: 'auto' (AVX2 where the CPU has it), 'default', 'avx2'."""
        if isa == "auto":
            return self.isas[-1]
        if isa not in ("default", "avx2"):
            raise ValueError(f"isa: expected 'auto', 'default' or 'avx2', got {isa!r}")
        if isa not in self.isas:
            raise RuntimeError("isa='avx2': this CPU or platform has no AVX2; use isa='default'")
        return isa

    # --- parameters ----------------------------------------------------------------------------
    def params(self, contact: ContactParams, dt: float, wheels: np.ndarray, env: np.ndarray,
               warm_start: bool = True, max_iterations: int = 0) -> np.ndarray:
        """Return the instance parameter vector of a contact, time step, wheel and environment vector.

        The vector of ``contact``, ``dt``, the wheel vector ``wheels`` (the plant's
        :meth:`~symslide.sim.plant.SpatialPlant.wheel_vector`) and the environment vector ``env``
        (:meth:`~symslide.sim.plant.SpatialPlant.env_vector`: vehicle, surface, dt; validated by
        their owners).
        """
        n = self.n_wheels
        wheels = np.asarray(wheels, dtype=float)
        if wheels.shape != (self.n_wheel_vector,):
            raise ValueError(f"wheels: expected {self.n_wheel_vector} values, got shape {wheels.shape}")
        env = np.asarray(env, dtype=float)
        if env.shape != (self.n_env,):
            raise ValueError(f"env: expected {self.n_env} values, got shape {env.shape}")
        if env[-self.n_dof ** 2 - 1] != dt:
            raise ValueError(f"env: its dt {env[-self.n_dof ** 2 - 1]!r} differs from dt {dt!r}")
        dirs = friction_polygon(contact, n, self.n_t)
        K = dirs.shape[1]
        if K > MAX_DIRECTIONS:
            raise ValueError(f"contact.friction_directions: the compiled plant supports up to "
                             f"{MAX_DIRECTIONS}, got {K}")
        if self.k_fixed and K != self.k_fixed:  # the library's loops are unrolled for k_fixed
            raise ValueError(f"contact.friction_directions: {K}, but this compiled library is built "
                             f"for {self.k_fixed} (use _model(plant, contacts))")
        p = np.zeros(self.n_p)
        P = self.P
        p[P["DT"]], p[P["RIGID"]], p[P["K"]] = dt, contact.mode == "rigid", K
        p[P["STAB"]], p[P["MARGIN"]] = contact.stabilization, contact.activation_margin
        p[P["MAXIT"]], p[P["WARM"]] = max_iterations, bool(warm_start)
        p[P["STIFF"]:P["STIFF"] + n] = contact.per_wheel("stiffness", n)
        p[P["DAMP"]:P["DAMP"] + n] = contact.per_wheel("damping", n)
        padded = np.zeros((n, self.n_t, MAX_DIRECTIONS))  # (wheel, tangent, direction) for C
        padded[:, :, :K] = dirs.transpose(0, 2, 1)
        p[P["DIRS"]:P["WHEELS"]] = padded.ravel()
        p[P["WHEELS"]:P["ENV"]] = wheels
        p[P["ENV"]:] = env
        return p

    # --- results -----------------------------------------------------------------------------
    def info(self, out: np.ndarray) -> StepInfo:
        """Return the StepInfo of a step's output vector (copied; fields are views made on access)."""
        return _CompiledStepInfo(out.copy(), self)

    def _attempts(self, att: np.ndarray) -> str:
        out = []
        for tie, (code, residual, min_w, _, _) in zip(_lcp.TIE_TOLERANCES, att.reshape(-1, 5)):
            code = int(code)
            if code == 4:
                out.append(f"tie_tol {tie:g}: residual {residual:.3g}, min w {min_w:.3g}")
            elif code in _ATTEMPT_MESSAGES:
                out.append(f"tie_tol {tie:g}: {_ATTEMPT_MESSAGES[code]}")
        return "; ".join(out)

    def lcp_error(self, err: np.ndarray) -> LCPError:
        """Return the LCPError the Python ContactProblem raises for the failure recorded in ``err``."""
        E = self.E
        stage, n_full, n_sub = int(err[E["STAGE"]]), int(err[E["NFULL"]]), int(err[E["NSUB"]])
        M = err[E["MFULL"]:E["MFULL"] + n_full * n_full].reshape(n_full, n_full)
        q = err[E["QFULL"]:E["QFULL"] + n_full]
        original = LCPError("solve_lcp: no attempt verified", M, q,
                            attempts=self._attempts(err[E["ATT_FULL"]:E["ATT_SUB"]]))
        if stage == 3:
            exc = LCPError(f"{original}\nreduced problem: residual {err[E['RRES']]:.3g}, "
                           f"min w {err[E['RMINW']]:.3g}", M, q)
            exc.__cause__ = original
            return exc
        Ms = err[E["MSUB"]:E["MSUB"] + n_sub * n_sub].reshape(n_sub, n_sub)
        qs = err[E["QSUB"]:E["QSUB"] + n_sub]
        exc = LCPError("solve_lcp: no attempt verified", Ms, qs,
                       attempts=self._attempts(err[E["ATT_SUB"]:E["MFULL"]]))
        exc.__context__ = original
        return exc

    def failure(self, code: int, err: np.ndarray | None, x, wrench, k: int, dt: float,
                where: str = "") -> SimulationError:
        x, wrench = np.array(x, dtype=float), np.array(wrench, dtype=float)
        if code == 3:
            return SimulationError(f"{where}step {k}: non-finite actuation wrench {wrench!r}")
        if code == 2:
            return SimulationError(f"{where}step {k} (t = {k * dt:.6g} s): singular mass matrix at state "
                                   f"{x!r} with wrench {wrench!r}")
        if err is None:
            raise TypeError(f"failure code {code}: the LCP failure needs its recorded problem data (err)")
        exc = self.lcp_error(err)
        error = SimulationError(f"{where}step {k} (t = {k * dt:.6g} s): contact LCP failed at state "
                                f"{x!r} with wrench {wrench!r}: {exc}")
        error.__cause__ = exc
        return error

    def diagnose(self, x, wrench, params, memory, k, dt, where="") -> SimulationError:
        """Re-run the failing step alone (deterministic) to collect its problem data."""
        x = np.ascontiguousarray(x, dtype=float)
        w = np.ascontiguousarray(wrench, dtype=float)
        par = np.ascontiguousarray(params, dtype=float)
        mem = np.array(memory, dtype=float)
        xo, out = np.empty(self.n_x), np.zeros(self.n_out)
        err, stats, code = np.zeros(self.n_err), np.zeros(len(_STATS), np.int64), np.zeros(1, np.int64)
        failed = self.c_run["default"](1, x.ctypes.data, w.ctypes.data, par.ctypes.data, mem.ctypes.data,
                                       xo.ctypes.data, out.ctypes.data, None, err.ctypes.data,
                                       stats.ctypes.data, code.ctypes.data)
        if not failed:  # pragma: no cover - the step is deterministic
            return SimulationError(f"{where}step {k} (t = {k * dt:.6g} s): the compiled step failed in a "
                                   f"batch but not alone at state {x!r} with wrench {w!r}")
        return self.failure(int(code[0]), err, x, w, k, dt, where)


#: The compiled step of one plant kind: what an extension (the compiled closed loop) builds on,
#: through the hooks ``stem``, ``extra_functions``, ``tail`` and ``extra_sources``.
PlantKernel = _Model


class _WheelView:
    """A per-wheel field of a step's output: a view into it made on first access, then kept.

    Shaped (..., N) without ``width``, else (..., N, width) (``"tangents"``: the model's number
    of tangents); ``cast`` converts the view (the mode's integers). Assignable, as the dataclass
    field it stands for.
    """

    def __init__(self, key: str, width: str | int | None = None, cast=None):
        self.key, self.width, self.cast = key, width, cast

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, objtype=None):
        if obj is None:
            return self
        value = obj.__dict__.get(self.name)
        if value is None:
            m = obj._m
            n, a = m.n_wheels, m.O[self.key]
            if self.width is None:
                value = obj._o[..., a:a + n]
            else:
                width = m.n_t if self.width == "tangents" else int(self.width)
                value = obj._o[..., a:a + n * width].reshape(obj._lead + (n, width))
            if self.cast is not None:
                value = self.cast(value)
            obj.__dict__[self.name] = value
        return value

    def __set__(self, obj, value) -> None:
        obj.__dict__[self.name] = value


class _OutputViews:
    """The per-wheel fields of a step's output, as views made on first access.

    Shared by one step (``_o`` the output vector, ``_lead`` ()) and a batch (``_o`` one row per
    instance, ``_lead`` (B,)).
    """

    _o: np.ndarray
    _m: _Model
    _lead: tuple[int, ...]

    normal_forces = _WheelView("LAM")
    friction_forces = _WheelView("FRIC", "tangents")
    gaps = _WheelView("GAP")
    mode = _WheelView("MODE", cast=lambda v: v.astype(np.int64))
    contact_points = _WheelView("POINTS", 3)
    contact_forces = _WheelView("FORCES", 3)


class _CompiledStepInfo(_OutputViews, StepInfo):
    """A StepInfo whose fields are views into the step's output vector, made on first access.

    Most callers read a few fields, and building all of them costs more than the C step.
    """

    def __init__(self, out: np.ndarray, model: _Model):  # noqa: D107 - no dataclass __init__
        self._o, self._m, self._lead = out, model, ()

    @functools.cached_property
    def residual(self):
        return float(self._o[self._m.O["RES"]])

    @functools.cached_property
    def lcp_iterations(self):
        return int(self._o[self._m.O["ITER"]])

    @property
    def warm_started(self) -> bool:
        """Whether the previous basis solved this step (no Lemke pivots)."""
        return bool(self._o[self._m.O["WARM"]])


def _model_key(plant) -> str:
    """Return the key of what the compiled model depends on.

    What the compiled model depends on: the plant's packed Function itself (the plant kind
    and number of wheels; the wheel geometry, vehicle, surface and dt are its inputs).
    """
    return _base(plant).__name__ + ":" + plant._packed.fn.serialize()


def _friction_k(plant, contact: ContactParams) -> int:
    """Friction directions per wheel of ``contact`` in ``plant`` (2 in the plane)."""
    n_t = 2 if _base(plant) is SpatialPlant else 1
    return friction_polygon(contact, plant.geometry.n_wheels, n_t).shape[1]


def _model(plant, contacts=None) -> _Model:
    """Return the compiled model of ``plant`` for ``contacts``, built once per process.

    ``contacts`` defaults to the plant's own; the model is built (or loaded from the cache) once
    per process: for their number of friction directions when they
    share it, else for any.
    """
    ks = {_friction_k(plant, c) for c in (contacts or [plant.contact])}
    k_fixed = ks.pop() if len(ks) == 1 else 0
    key = f"{_model_key(plant)}:K{k_fixed}"
    with _LOCK:
        model = _MODELS.get(key)
        if model is None:
            model = _MODELS[key] = _Model(plant, k_fixed)
        return model


def _stats_dict(stats: np.ndarray) -> dict:
    return {k: int(v) for k, v in zip(_STATS, stats)}


# --- single plants -----------------------------------------------------------------------------
class _SolverCounters:
    """The solver counters of a compiled plant or batch: ``_stats``, in ``_STATS`` order."""

    _stats: np.ndarray

    @property
    def stats(self) -> dict:
        """The counters since construction or :meth:`reset_stats` (see :class:`CompiledSpatialPlant`)."""
        return _stats_dict(self._stats)

    def reset_stats(self) -> None:
        """Zero the solver counters."""
        self._stats[:] = 0


class _Compiled(_SolverCounters):
    """The compiled step, mixed into SpatialPlant / PlanarPlant.

    Attributes
    ----------
    warm_start : bool
        Try the previous step's complementary basis before Lemke (default True).
    stats : dict
        Counters since construction or :meth:`reset_stats`: ``steps``, ``lcp_steps`` (steps with
        an active wheel), ``warm_tried``, ``warm_accepted``, ``lemke`` (full problems solved by
        Lemke), ``reduced`` (fallbacks), ``pivots``.
    """

    # the Python plant's attributes (SpatialPlant / PlanarPlant, the other base)
    contact: ContactParams
    dt: float
    wheels: np.ndarray
    env: np.ndarray

    def _setup_compiled(self, warm_start: bool, isa: str = "auto") -> None:
        self._model = _model(self)
        m = self._model
        self.isa = isa
        self._warm = bool(warm_start)
        self._par = m.params(self.contact, self.dt, self.wheels, self.env, self._warm)
        self._par_contact = self.contact  # the contact the parameters were made from
        self._mem = np.zeros(m.n_mem)
        self._out = np.zeros(m.n_out)
        self._err = np.zeros(m.n_err)
        self._stats = np.zeros(len(_STATS), np.int64)
        self._code = np.zeros(1, np.int64)
        self._xin, self._win, self._xout = np.zeros(m.n_x), np.zeros(m.n_dof), np.zeros(m.n_x)
        ptr = lambda a: a.ctypes.data  # noqa: E731
        # ss_run(n, x, wrench, par, mem, x_next, out, terms, err, stats, code): fixed buffers.
        self._argv = (ctypes.c_void_p * 10)(ptr(self._xin), ptr(self._win), ptr(self._par), ptr(self._mem),
                                            ptr(self._xout), ptr(self._out), None, ptr(self._err),
                                            ptr(self._stats), ptr(self._code))
        self._argp = ctypes.addressof(self._argv)
        self._xshape, self._wshape = (m.n_x,), (m.n_dof,)

    @property
    def isa(self) -> str:
        """The instruction-set variant of the C step: 'default' or 'avx2' (bit-identical results)."""
        return self._isa

    @isa.setter
    def isa(self, value: str) -> None:
        self._isa = self._model.isa(value)
        self._c_run = self._model.c_run_packed[self._isa]

    @property
    def warm_start(self) -> bool:
        return self._warm

    @warm_start.setter
    def warm_start(self, value: bool) -> None:
        self._warm = bool(value)
        self._par[self._model.P["WARM"]] = self._warm

    @property
    def lemke_max_iterations(self) -> int:
        """Lemke's pivot budget per attempt; 0 (default) is lcp.lemke's own, 50 (n + 1).

        A test hook: a small budget makes every attempt fail, to exercise the error path.
        """
        return int(self._par[self._model.P["MAXIT"]])

    @lemke_max_iterations.setter
    def lemke_max_iterations(self, value: int) -> None:
        self._par[self._model.P["MAXIT"]] = max(0, int(value))

    def reset_warm_start(self) -> None:
        """Forget the remembered basis and the cached mass-matrix inverse.

        The next step starts from 'all wheels separated'.
        """
        self._mem[:] = 0.0

    @property
    def library(self) -> Path:
        """The shared library in use (its generated C source sits next to it, ``.c``)."""
        return self._model.path

    def _run(self, x, wrench, n_steps: int, k: int):
        x = np.asarray(x, dtype=float)
        wrench = np.asarray(wrench, dtype=float)
        if x.shape != self._xshape:
            raise ValueError(f"x: expected shape {self._xshape}, got {x.shape}")
        if wrench.shape != self._wshape:
            raise ValueError(f"wrench: expected shape {self._wshape}, got {wrench.shape}")
        m = self._model
        if self.contact is not self._par_contact:  # reassigned: as the Python plant, use the new one
            if m.k_fixed and _friction_k(self, self.contact) != m.k_fixed:
                self._model = m = _model(self)  # the library for the new number of directions
                self.isa = self._isa
            par = m.params(self.contact, self.dt, self.wheels, self.env, self._warm, int(self._par[m.P["MAXIT"]]))
            self._par[:] = par  # (in place: the C call holds its address)
            self._par_contact = self.contact
        self._xin[:] = x
        self._win[:] = wrench
        failed = self._c_run(n_steps, self._argp)
        if failed:  # the wrench check (code 3) comes first, as in the Python plant
            raise m.failure(int(self._code[0]), self._err, self._xout, wrench, k + failed - 1, self.dt)
        return self._xout.copy(), m.info(self._out)

    def step(self, x: np.ndarray, wrench: np.ndarray, k: int = 0) -> tuple[np.ndarray, StepInfo]:
        """Advance the state ``x`` by one time step under the actuation ``wrench`` (in B), in C.

        ``k`` is the step index, quoted in error messages.
        """
        return self._run(x, wrench, 1, k)

    def step_many(self, x: np.ndarray, wrench: np.ndarray, n_steps: int, k: int = 0) -> tuple[np.ndarray, StepInfo]:
        """Advance ``n_steps`` steps with the wrench held (a zero-order hold), inside C.

        Returns the final state and the StepInfo of the last step. ``k`` is the index of the
        first step; a failure names the failing step (k + j) and the state at its start.
        """
        n_steps = int(n_steps)
        if n_steps < 1:
            raise ValueError(f"n_steps: must be >= 1, got {n_steps}")
        return self._run(x, wrench, n_steps, k)

    def python_step(self, x, wrench, k: int = 0):
        """Return the Python plant's step (the reference the compiled one is tested against)."""
        # the mixin's instances are SpatialPlant / PlanarPlant: their Python step, not the override
        return _base(self).step(cast(Any, self), x, wrench, k)


class CompiledSpatialPlant(_Compiled, SpatialPlant):
    """:class:`~symslide.sim.plant.SpatialPlant` with its step compiled to C.

    Same constructor (plus ``warm_start``), state, ``step`` and StepInfo; ``step_many`` holds the
    wrench for several steps inside C.
    """

    def __init__(self, *args, warm_start: bool = True, isa: str = "auto", **kwargs):
        super().__init__(*args, **kwargs)
        self._setup_compiled(warm_start, isa)


class CompiledPlanarPlant(_Compiled, PlanarPlant):
    """:class:`~symslide.sim.plant.PlanarPlant` with its step compiled to C."""

    def __init__(self, *args, warm_start: bool = True, isa: str = "auto", **kwargs):
        super().__init__(*args, **kwargs)
        self._setup_compiled(warm_start, isa)


def compiled_plant(plant, warm_start: bool = True):
    """Return the compiled counterpart of a Python plant (same geometry, vehicle, surface, contact, dt)."""
    cls = CompiledSpatialPlant if _base(plant) is SpatialPlant else CompiledPlanarPlant
    return cls(plant.geometry, plant.vehicle, plant.surface, plant.contact, plant.dt, warm_start=warm_start)


# --- batches -------------------------------------------------------------------------------------
@dataclass
class BatchStepInfo:
    """Diagnostics of the last step of every instance of a batch."""

    normal_forces: np.ndarray  # (B, N) N
    friction_forces: np.ndarray  # (B, N, T) N, along the wheel tangents
    gaps: np.ndarray  # (B, N) m, at the start of the step
    mode: np.ndarray  # (B, N) index into MODES
    residual: np.ndarray  # (B,)
    lcp_iterations: np.ndarray  # (B,) Lemke pivots (0: solved by the warm start, or no contact)
    warm_started: np.ndarray  # (B,) bool
    contact_points: np.ndarray  # (B, N, 3) in B
    contact_forces: np.ndarray  # (B, N, 3) force of the surface on each wheel, in B


class _BatchInfo(_OutputViews, BatchStepInfo):
    """A BatchStepInfo whose fields are views into the step's output array, made on first access.

    Building all of them costs more per call than most callers read.
    """

    def __init__(self, out: np.ndarray, model: "_Model", B: int):  # noqa: D107 - no dataclass __init__
        self._o, self._m, self._lead = out, model, (B,)

    @functools.cached_property
    def residual(self):
        return self._o[:, self._m.O["RES"]]

    @functools.cached_property
    def lcp_iterations(self):
        return self._o[:, self._m.O["ITER"]].astype(np.int64)

    @functools.cached_property
    def warm_started(self):
        return self._o[:, self._m.O["WARM"]] != 0


def _resting_state(plant, *args, **kwargs) -> np.ndarray:
    """Return the plant class's ``resting_state`` for the surface of the plant's environment vector."""
    e = plant.env
    if _base(plant) is SpatialPlant:
        point, normal = e[11:14], e[14:17]
    else:
        point, normal = (e[5], 0.0, e[6]), (e[7], 0.0, e[8])
    plant.surface = Surface((float(point[0]), float(point[1]), float(point[2])),
                            (float(normal[0]), float(normal[1]), float(normal[2])))
    return _base(plant).resting_state(plant, *args, **kwargs)


def _available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@dataclass
class _WheelGeometry:
    """Per-instance wheel geometry of a batch: the arrays and the packed Function's vectors."""

    points: np.ndarray  # (B, N, 3) m, contact points in B
    radius: np.ndarray  # (B, N) m
    rolling: np.ndarray | None  # (B, N, 3) in B (spatial), None (planar)
    vectors: np.ndarray  # (B, n_wheel_vector)

    @property
    def size(self) -> int:
        return len(self.points)

    @classmethod
    def of_plants(cls, plants) -> "_WheelGeometry":
        spatial = _base(plants[0]) is SpatialPlant
        g = [p.geometry for p in plants]
        return cls(np.stack([e.contact_points for e in g]),
                   np.stack([np.full(e.n_wheels, e.wheel_radius) for e in g]),
                   np.stack([e.rolling_directions for e in g]) if spatial else None,
                   np.stack([p.wheels for p in plants]))

    @classmethod
    def of_arrays(cls, plant, wheel_distance, wheel_points, rolling_directions, wheel_radius):
        """From from_arrays' keywords; None when none is given."""
        if wheel_distance is None and wheel_points is None and rolling_directions is None and wheel_radius is None:
            return None
        spatial = _base(plant) is SpatialPlant
        geo, n = plant.geometry, plant.geometry.n_wheels
        if wheel_distance is not None and wheel_points is not None:
            raise ValueError("from_arrays: give wheel_distance or wheel_points, not both")
        if rolling_directions is not None and not spatial:
            raise ValueError("rolling_directions: the planar plant has none (its wheels roll in the x-z plane)")
        sizes = {}
        if wheel_distance is not None:
            r_d = np.asarray(wheel_distance, dtype=float)
            if r_d.ndim != 1:
                raise ValueError(f"wheel_distance: expected shape (B,), got {r_d.shape}")
            sizes["wheel_distance"] = len(r_d)
            geos = [dataclasses.replace(geo, wheel_distance=float(r)) for r in r_d]  # validated there
            points = np.stack([e.contact_points for e in geos])
            rolling = np.stack([e.rolling_directions for e in geos]) if spatial else None
        elif wheel_points is not None:
            points = np.array(wheel_points, dtype=float)
            if points.ndim != 3 or points.shape[1:] != (n, 3):
                raise ValueError(f"wheel_points: expected shape (B, {n}, 3), got {points.shape}")
            sizes["wheel_points"] = len(points)
            rolling = None
        else:
            points, rolling = None, None
        if rolling_directions is not None:
            rolling = np.array(rolling_directions, dtype=float)
            if rolling.ndim != 3 or rolling.shape[1:] != (n, 3):
                raise ValueError(f"rolling_directions: expected shape (B, {n}, 3), got {rolling.shape}")
            sizes["rolling_directions"] = len(rolling)
        if wheel_radius is not None:
            radius = np.array(wheel_radius, dtype=float)
            if radius.ndim == 1:
                radius = np.repeat(radius[:, None], n, axis=1)
            if radius.ndim != 2 or radius.shape[1] != n:
                raise ValueError(f"wheel_radius: expected shape (B,) or (B, {n}), got {np.shape(wheel_radius)}")
            sizes["wheel_radius"] = len(radius)
        if len(set(sizes.values())) > 1:
            raise ValueError(f"from_arrays: the wheel geometry arrays disagree on B: {sizes}")
        B = next(iter(sizes.values()))
        if points is None:
            points = np.repeat(geo.contact_points[None], B, axis=0)
        if wheel_radius is None:
            radius = np.full((B, n), geo.wheel_radius)
        if spatial and rolling is None:
            rolling = np.repeat(geo.rolling_directions[None], B, axis=0)
        vectors = []
        for b in range(B):
            try:
                vectors.append(type(plant).wheel_vector(points[b], radius[b], None if rolling is None else rolling[b]))
            except ValueError as exc:
                raise ValueError(f"from_arrays: instance {b}: {exc}") from None
        return cls(points, radius, rolling, np.stack(vectors))


class BatchedPlant(_SolverCounters):
    """B independent vehicles stepped together in C, optionally on several threads.

    Parameters
    ----------
    plants : sequence of SpatialPlant or PlanarPlant (Python or compiled)
        One per instance. They must share the plant kind, number of wheels and ``dt`` (the
        batch's time grid); each keeps its own vehicle (mass, inertia, CoM offset, gravity),
        surface and geometry (wheel positions, rim radius, rolling directions: inputs of the
        model terms) and ``contact`` parameters (mode, stiffness, damping, friction,
        directions, stabilization, margin).
    threads : int, optional
        Threads to split the batch over (contiguous chunks); default min(2, CPUs available).
    warm_start : bool
        Try each instance's previous basis first.
    isa : {"auto", "default", "avx2"}
        Instruction-set variant of the C step (bit-identical results); 'auto' picks AVX2 where
        the CPU has it.

    See :meth:`from_arrays` for a batch of one plant with per-instance parameter arrays
    (contact fields and the wheel geometry).

    Attributes
    ----------
    wheel_points : (B, N, 3) ndarray
        Each instance's wheel contact points in B (m; where the wheels touch the tip plane, as
        ``EndEffector.contact_points``).
    wheel_radius : (B, N) ndarray
        Each instance's rim radii (m).
    rolling_directions : (B, N, 3) ndarray or None
        Each instance's rolling directions in B (spatial; None for the planar plant).
    """

    # set by _make, the one constructor both __init__ and from_arrays go through
    _model: _Model
    _surfaces: list
    _template: SpatialPlant | PlanarPlant
    isa: str
    n: int
    dt: float
    threads: int
    contact: list[ContactParams]
    _geometry: _WheelGeometry
    _env: np.ndarray
    _params: np.ndarray
    _mem: np.ndarray
    _stats: np.ndarray

    def __init__(self, plants, threads: int | None = None, warm_start: bool = True, isa: str = "auto"):
        plants = list(plants)
        if not plants:
            raise ValueError("plants: need at least one plant")
        p0 = plants[0]
        kind = _base(p0)
        key0 = _model_key(p0)
        for i, p in enumerate(plants[1:], start=1):
            if _base(p) is not kind:
                raise ValueError(f"plants[{i}]: a {_base(p).__name__} in a batch of {kind.__name__}")
            if p.geometry.n_wheels != p0.geometry.n_wheels:
                raise ValueError(f"plants[{i}].geometry: {p.geometry.n_wheels} wheels in a batch of "
                                 f"{p0.geometry.n_wheels}-wheel plants")
            if p.dt != p0.dt:
                raise ValueError(f"plants[{i}].dt: {p.dt} differs from plants[0].dt {p0.dt}; a batch "
                                 "shares its time step")
            if _model_key(p) != key0:  # anything else the plant bakes into its model terms
                raise ValueError(f"plants[{i}]: its model terms differ from plants[0]'s")
        geometry = _WheelGeometry.of_plants(plants)
        made = self._make(p0, [p.contact for p in plants], threads, warm_start, isa, geometry,
                          [p.vehicle for p in plants], [p.surface for p in plants])
        self.__dict__.update(made.__dict__)

    @classmethod
    def from_arrays(cls, plant, size: int | None = None, *, threads: int | None = None,
                    warm_start: bool = True, isa: str = "auto", wheel_distance=None, wheel_points=None,
                    rolling_directions=None, wheel_radius=None, vehicles=None, surfaces=None,
                    **contact) -> "BatchedPlant":
        """Return a batch of ``plant`` with per-instance ContactParams fields and wheel geometry.

        Each contact keyword (``stiffness``, ``damping``, ``mu_roll``, ``mu_lateral``, ``mode``,
        ``stabilization``, ``activation_margin``, ``friction_directions``) is an array of B
        values, or (B, N) for the per-wheel fields. ``size`` gives B when no array does. The
        time step is the plant's: its model terms depend on it (the midpoint Coriolis bias).

        The wheel geometry, per instance (default: the plant's for every instance):

        wheel_distance : (B,) array, m
            r_d: each instance's geometry is ``plant.geometry`` with this wheel distance (same
            wheel angles, tip height and rim radius; rolling directions follow the geometry's
            rule, which depends on the wheel angles only, so they do not change).
        wheel_points : (B, N, 3) array, m
            The wheel contact points in B (where each wheel touches the tip plane, as
            ``EndEffector.contact_points``; the wheel centre is the rim radius behind it along
            z_B). The planar plant uses x and z (y must be 0). Exclusive with wheel_distance.
        rolling_directions : (B, N, 3) array
            Spatial plant: each wheel's rolling direction in B (any length; the model projects
            it on the surface and normalizes it: the rolling tangent t1, and t2 = n x t1).
            Default: the plant's, unchanged when the points move (the wheels are moved, not
            turned).
        wheel_radius : (B,) or (B, N) array, m
            Rim radii; default the plant geometry's.

        vehicles, surfaces : sequences of B Vehicle / Surface, optional
            Each instance's mass properties and work surface; default the plant's.

        All instances share one compiled library: the geometry, vehicle and surface are inputs
        of the model terms.
        """
        geometry = _WheelGeometry.of_arrays(plant, wheel_distance, wheel_points, rolling_directions, wheel_radius)
        arrays = {k: (np.asarray(v) if k != "mode" else np.asarray(v, dtype=object)) for k, v in contact.items()}
        unknown = set(arrays) - {f.name for f in dataclasses.fields(ContactParams)}
        if unknown:
            raise ValueError(f"from_arrays: unknown contact field(s) {sorted(unknown)}")
        lengths = {k: len(v) for k, v in arrays.items()}
        if geometry is not None:
            lengths["wheel geometry"] = geometry.size
        for key, seq in (("vehicles", vehicles), ("surfaces", surfaces)):
            if seq is not None:
                lengths[key] = len(seq)
        B = size if size is not None else (next(iter(lengths.values())) if lengths else 1)
        bad = {k: n for k, n in lengths.items() if n != B}
        if bad:
            raise ValueError(f"from_arrays: expected {B} values per field, got {bad}")
        contacts = []
        for b in range(B):
            fields: dict[str, object] = {}
            for k, v in arrays.items():
                val = v[b]
                if np.ndim(val):
                    fields[k] = tuple(float(e) for e in val)
                elif k == "mode":
                    fields[k] = str(val)
                elif k == "friction_directions":
                    fields[k] = int(val)
                else:
                    fields[k] = float(val)
            c = dataclasses.replace(plant.contact, **fields)
            c.per_wheel("stiffness", plant.geometry.n_wheels)  # validate per-wheel lengths
            contacts.append(c)
        if geometry is None:
            geometry = _WheelGeometry.of_plants([plant] * B)
        vehicles = [plant.vehicle] * B if vehicles is None else list(vehicles)
        surfaces = [plant.surface] * B if surfaces is None else list(surfaces)
        return cls._make(plant, contacts, threads, warm_start, isa, geometry, vehicles, surfaces)

    @classmethod
    def _make(cls, plant, contacts, threads, warm_start, isa, geometry: "_WheelGeometry",
              vehicles: list, surfaces: list) -> "BatchedPlant":
        self = cls.__new__(cls)
        self._surfaces = list(surfaces)
        env = self._env_vectors(plant, vehicles, self._surfaces)
        self._model = _model(plant, contacts)
        self._template = plant
        self.isa = self._model.isa(isa)
        self.n, self.dt = len(contacts), plant.dt
        self.threads = min(2, _available_cpus()) if threads is None else max(1, int(threads))
        self.contact = list(contacts)
        self._geometry = geometry
        self._env = env
        self._params = np.stack([self._model.params(c, plant.dt, w, e, warm_start)
                                 for c, w, e in zip(contacts, geometry.vectors, env)])
        self._mem = np.zeros((self.n, self._model.n_mem))
        self._stats = np.zeros(len(_STATS), np.int64)
        return self

    @property
    def wheel_points(self) -> np.ndarray:
        """Return each instance's wheel contact points (B, N, 3) in B, m (a copy)."""
        return self._geometry.points.copy()

    @property
    def wheel_radius(self) -> np.ndarray:
        """Return each instance's rim radii (B, N), m (a copy)."""
        return self._geometry.radius.copy()

    @property
    def rolling_directions(self) -> np.ndarray | None:
        """Return each instance's rolling directions (B, N, 3) in B; None for the planar plant."""
        r = self._geometry.rolling
        return None if r is None else r.copy()

    @property
    def n_x(self) -> int:
        """Return the size of one instance's state."""
        return self._model.n_x

    def reset_warm_start(self) -> None:
        """Forget every instance's previous basis (the next step starts cold)."""
        self._mem[:] = 0.0

    @property
    def warm_start(self) -> np.ndarray:
        """Return per instance whether it tries its previous basis first (B,) bool."""
        return self._params[:, self._model.P["WARM"]] != 0

    @warm_start.setter
    def warm_start(self, value) -> None:
        self._params[:, self._model.P["WARM"]] = np.broadcast_to(np.asarray(value, dtype=bool), (self.n,))

    def set_vehicles(self, vehicles=None) -> None:
        """Give each instance a new vehicle (mass, inertia, CoM offset, gravity), keeping the rest.

        Parameters
        ----------
        vehicles : sequence of B Vehicle, optional
            Each instance's vehicle; None gives every instance the template plant's. The
            vehicle is an input of the model terms, so this is exact (the same as a batch built
            with these vehicles) and costs one environment vector per distinct vehicle object.
        """
        vehicles = [self._template.vehicle] * self.n if vehicles is None else list(vehicles)
        if len(vehicles) != self.n:
            raise ValueError(f"vehicles: expected {self.n}, got {len(vehicles)}")
        env = self._env_vectors(self._template, vehicles, self._surfaces)
        self._env = env
        self._params[:, self._model.P["ENV"]:] = env

    @staticmethod
    def _env_vectors(plant, vehicles: list, surfaces: list) -> np.ndarray:
        """Return the (B, n_env) environment vectors, one computed per distinct (vehicle, surface) pair."""
        made: dict[tuple[int, int], np.ndarray] = {}
        rows = []
        for v, s in zip(vehicles, surfaces):
            key = (id(v), id(s))
            if key not in made:
                made[key] = type(plant).env_vector(v, s, plant.dt)
            rows.append(made[key])
        return np.stack(rows)

    def resting_state(self, *args, **kwargs) -> np.ndarray:
        """Return the template plant's resting state for each instance, (B, n_x).

        (B, n_x): the template plant's ``resting_state(*args, **kwargs)`` for each
        instance's wheel geometry, vehicle and surface.
        """
        nw = self._geometry.vectors.shape[1]
        vectors = np.hstack([self._geometry.vectors, self._env])
        unique, inverse = np.unique(vectors, axis=0, return_inverse=True)
        states = []
        for row in unique:
            plant = copy.copy(self._template)
            plant.wheels, plant.env = row[:nw], row[nw:]
            states.append(_resting_state(plant, *args, **kwargs))
        return np.stack(states)[np.asarray(inverse).reshape(-1)]

    def step(self, X, W, k: int = 0) -> tuple[np.ndarray, BatchStepInfo]:
        """Advance every instance one step: X (B, n_x), W (B, n_dof) or (n_dof,) for all."""
        return self.run(X, W, 1, k)

    def run(self, X, W, n_steps: int, k: int = 0) -> tuple[np.ndarray, BatchStepInfo]:
        """Advance every instance ``n_steps`` steps with its wrench held; one C call."""
        m = self._model
        buf = self._buffers()
        X = np.asarray(X, dtype=float)
        W = np.asarray(W, dtype=float)
        if X.shape != (self.n, m.n_x):
            raise ValueError(f"X: expected shape ({self.n}, {m.n_x}), got {X.shape}")
        if W.shape != (m.n_dof,) and W.shape != (self.n, m.n_dof):
            raise ValueError(f"W: expected shape ({self.n}, {m.n_dof}) or ({m.n_dof},), got {W.shape}")
        n_steps = int(n_steps)
        if n_steps < 1:
            raise ValueError(f"n_steps: must be >= 1, got {n_steps}")
        # Inputs copied into fixed buffers whose addresses are known (cheaper than asking numpy
        # for the addresses of new arrays); a non-finite wrench is reported by C (kind 3).
        np.copyto(buf.xin, X)
        np.copyto(buf.win, W)
        threads = self.threads if self.n * n_steps >= 64 else 1
        failed = m.c_batch(self.n, n_steps, *buf.ptrs, threads, buf.stats_ptr, self.isa == "avx2")
        X_next = buf.xout.copy()
        if failed:
            b = int(np.flatnonzero(buf.status[:, 0])[0])
            j = int(buf.status[b, 0]) - 1
            # A failing step returns before it updates the instance's memory: re-running
            # it alone from the same basis reproduces the failure and collects its data.
            raise m.diagnose(X_next[b], buf.win[b].copy(), self._params[b], self._mem[b], k + j,
                             float(self.dt), where=f"instance {b}: ")
        return X_next, _BatchInfo(buf.out.copy(), m, self.n)

    def _buffers(self) -> SimpleNamespace:
        """Return the fixed buffers of the C call and their addresses.

        Fixed input and output buffers of the C call and their addresses (made again if the
        parameter, memory or statistics arrays were replaced).
        """
        buf = self.__dict__.get("_buf")
        if buf is None or buf.arrays != (self._params, self._mem, self._stats):
            m, B = self._model, self.n
            ptr = lambda a: a.ctypes.data  # noqa: E731
            buf = SimpleNamespace(xin=np.zeros((B, m.n_x)), win=np.zeros((B, m.n_dof)), xout=np.zeros((B, m.n_x)),
                                  out=np.zeros((B, m.n_out)), status=np.zeros((B, 2), np.int64),
                                  arrays=(self._params, self._mem, self._stats))
            buf.arrays = tuple(buf.arrays)
            buf.ptrs = (ptr(buf.xin), ptr(buf.win), ptr(self._params), ptr(self._mem), ptr(buf.xout),
                        ptr(buf.out), ptr(buf.status))
            buf.stats_ptr = ptr(self._stats)
            self._buf = buf
        return buf
