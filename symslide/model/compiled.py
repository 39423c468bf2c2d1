"""Derived casadi Functions compiled to C shared libraries with batch loops, loaded with ctypes."""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import RunError

__all__ = [
    "AUTO_MIN_SAMPLES",
    "CFLAGS",
    "CompilerNotFoundError",
    "build_library",
    "FORCE_ANGLE_OUTPUTS",
    "BatchedFunction",
    "ForceAngleKernel",
    "cache_dir",
    "compiler_command",
    "compiler_available",
    "compile_count",
    "compile_batched",
    "compiled_force_angle",
    "load_kernel",
    "restricted_function",
]

#: ``stability.force_angle(backend="auto")`` uses the compiled kernel from this many samples on.
AUTO_MIN_SAMPLES = 2000

#: Compiler flags. None of them changes a floating-point result: ``-ffp-contract=off`` forbids
#: fused multiply-adds, ``-fno-math-errno`` lets ``sqrt`` inline (errno only),
#: ``-fno-trapping-math`` lets the loops be if-converted and vectorized (no trap handlers are
#: installed), ``-fvisibility=hidden`` lets the generated helpers inline. No ``-march``: the
#: baseline instruction set of the target, plus an explicit AVX2 variant (see
#: :func:`compiled_force_angle`), which performs the same IEEE operations in the same order.
CFLAGS = ("-O3", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math",
          "-fvisibility=hidden", "-fPIC", "-shared")

# Outputs of ``edge_measure`` that the force-angle kernel computes, in its output order.
FORCE_ANGLE_OUTPUTS = ("theta", "sigma", "d_norm", "f_star_norm", "measure")
_BLOCK = 256  # samples per block: the block's outputs stay in cache for the min over edges

_LOCK = threading.RLock()
_LOADED: dict[Path, ctypes.CDLL] = {}
_COMPILES = 0
_NUMPY_REMEDY = "install gcc or clang, or use the numpy backend (force_angle(..., backend='numpy'))"


class CompilerNotFoundError(RunError):
    """No C compiler to build a kernel with (and no cached build of it)."""


# --- compiler and cache -----------------------------------------------------------------------
def cache_dir() -> Path:
    """Directory of the compiled kernels: ``$SYMSLIDE_CACHE`` or ``~/.cache/symslide/kernels``."""
    env = os.environ.get("SYMSLIDE_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "symslide" / "kernels"


def compiler_command() -> list[str]:
    """Return the C compiler command: ``$CC`` split like a shell would, else ``cc``."""
    return shlex.split(os.environ.get("CC") or "") or ["cc"]


def compiler_available() -> bool:
    """Return True when the compiler of :func:`compiler_command` is on ``PATH``."""
    return shutil.which(compiler_command()[0]) is not None


def compile_count() -> int:
    """How many kernels this process has compiled (cache hits do not count)."""
    return _COMPILES


def build_library(stem: str, files: Mapping[str, str], *, flags: Sequence[str] = CFLAGS,
                  libraries: Sequence[str] = ("-lm", "-lpthread"), keep_source: str | None = None,
                  what: str | None = None, remedy: str = _NUMPY_REMEDY) -> Path:
    """Build the shared library of the C ``files`` once per machine, into :func:`cache_dir`.

    The file name is ``stem``-HASH.so, the hash covering the files (name -> text), the compiler
    command, the flags, the libraries and the platform, so each distinct build happens once per
    machine. The library is compiled in a private temporary directory next to its final place
    and renamed into place atomically, so concurrent processes never see a partial file (the
    last rename wins; all are identical).

    Parameters
    ----------
    stem : str
        Prefix of the library's file name.
    files : mapping of str to str
        Relative file name -> text; every ``.c`` file is compiled, the rest are headers found
        through ``-I`` the build folder.
    flags, libraries : sequence of str
        Compiler flags and link libraries.
    keep_source : str, optional
        One of ``files`` to keep next to the library (``.c`` suffix), for inspection.
    what : str, optional
        What is built, for error messages; default ``kernel 'stem'``.
    remedy : str
        What to do without a compiler, for the error message.

    Returns
    -------
    Path
        The shared library.

    Raises
    ------
    CompilerNotFoundError
        When the library is not in the cache and the compiler is not on ``PATH``.
    RuntimeError
        When the cache is not writable or the compiler fails (its output is in the message).
    """
    global _COMPILES
    what = what or f"kernel {stem!r}"
    cc = compiler_command()
    key = hashlib.sha256("\0".join(
        [*(f"{k}\0{v}" for k, v in sorted(files.items())), " ".join(cc), " ".join(flags),
         " ".join(libraries), platform.system(), platform.machine()]
    ).encode()).hexdigest()[:20]
    directory = cache_dir()
    target = directory / f"{stem}-{key}.so"
    if target.exists():
        return target
    exe = shutil.which(cc[0])
    if exe is None:
        origin = "from $CC" if os.environ.get("CC") else "the default; set $CC to choose another"
        raise CompilerNotFoundError(
            f"no C compiler: {cc[0]!r} ({origin}) is not on PATH, so {what} cannot be built; {remedy}"
        )
    try:
        directory.mkdir(parents=True, exist_ok=True)
        tmpdir = tempfile.TemporaryDirectory(dir=directory, prefix=f".{stem}-")
    except OSError as exc:
        raise RuntimeError(f"cannot write the kernel cache {directory} ({exc}); "
                           "set $SYMSLIDE_CACHE to a writable directory") from exc
    with tmpdir as tmp:
        for name, text in files.items():
            (Path(tmp) / name).write_text(text)
        so_file = Path(tmp) / f"{stem}.so"
        sources = [str(Path(tmp) / name) for name in sorted(files) if name.endswith(".c")]
        cmd = [exe, *cc[1:], *flags, f"-I{tmp}", "-o", str(so_file), *sources, *libraries]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0 or not so_file.exists():
            raise RuntimeError(
                f"compiling {what} failed (exit {proc.returncode}): {shlex.join(cmd)}\n"
                f"{proc.stderr[-4000:]}"
            )
        if keep_source is not None:
            os.replace(Path(tmp) / keep_source, target.with_suffix(".c"))
        os.replace(so_file, target)
    _COMPILES += 1
    return target


def load_kernel(stem: str, source: str, extra: dict[str, str] | None = None) -> tuple[ctypes.CDLL, Path]:
    """Load the shared library of the C ``source``, built once per machine.

    The source is the file ``stem``.c, with the further files ``extra`` (name -> text); the
    library is built by :func:`build_library` (kept with its source) and loaded once per process.

    Returns
    -------
    tuple of (ctypes.CDLL, Path)
        The loaded library and its path.
    """
    with _LOCK:
        path = build_library(stem, {**(extra or {}), f"{stem}.c": source}, keep_source=f"{stem}.c")
        lib = _LOADED.get(path)
        if lib is None:
            lib = _LOADED[path] = ctypes.CDLL(str(path))
        return lib, path


# --- C source ---------------------------------------------------------------------------------
def _derive_atan_polynomial(degree: int = 10, u_max: float = 0.415) -> tuple[float, ...]:
    """Coefficients c_k of atan(u) ~ u + u z sum_k c_k z^k, z = u^2, |u| <= u_max.

    Interpolation of (atan(u) - u) / u^3 at the Chebyshev nodes of [0, u_max^2] in 60-digit
    arithmetic, rounded to double (near-minimax; 0.04 ulp truncation error). ``u_max`` is just
    above tan(pi/8), the reduced range. The constants in the generated C are these; a test
    checks it.
    """
    import mpmath as mp

    with mp.workdps(60):
        zmax = mp.mpf(u_max) ** 2
        nodes = [zmax / 2 * (1 + mp.cos(mp.pi * (k + mp.mpf(1) / 2) / (degree + 1)))
                 for k in range(degree + 1)]

        def g(z):
            u = mp.sqrt(z)
            return (mp.atan(u) - u) / (u * z)

        A = mp.matrix([[z ** j for j in range(degree + 1)] for z in nodes])
        c = mp.lu_solve(A, mp.matrix([g(z) for z in nodes]))
        return tuple(float(c[j]) for j in range(degree + 1))


_ATAN_POLY = tuple(float.fromhex(c) for c in (
    "-0x1.5555555555555p-2", "0x1.9999999999312p-3", "-0x1.2492492433345p-3",
    "0x1.c71c71836888fp-4", "-0x1.745d0ade5d4a6p-4", "0x1.3b125c4bb593ap-4",
    "-0x1.10fa19174b544p-4", "0x1.dfdfe0fcab88ap-5", "-0x1.a07823f5950bbp-5",
    "0x1.41023d5d68a24p-5", "-0x1.3945c11393fddp-6",
))
_PI_LO = float.fromhex("0x1.1a62633145c07p-53")  # pi - math.pi
_TAN_PI_8 = float.fromhex("0x1.a827999fcef32p-2")


def _prelude() -> str:
    """Portable, branch-free ``atan2`` and ``fmax``/``fmin``, then casadi's code calls them.

    Only + - * / sqrt and bit operations, so results are bit-identical on every IEEE machine
    (the platform libm may differ by machine: glibc picks an FMA variant of atan2 at run time),
    and the sample loops vectorize. atan2 follows C99 for signed zeros, infinities and NaN and is
    within 2.5 ulp of the exact value (2.06 ulp worst seen; tests/test_compiled.py).
    """
    c = [x.hex() for x in _ATAN_POLY]
    h = lambda x: float(x).hex()  # noqa: E731
    return f"""\
/* ---- symslide prelude: portable math ---- */
#include <math.h>
#include <stdint.h>
#define SYMSLIDE_EXPORT __attribute__((visibility("default")))
static inline double symslide_fmax(double a, double b) {{ return (a > b) | (b != b) ? a : b; }}
static inline double symslide_fmin(double a, double b) {{ return (a < b) | (b != b) ? a : b; }}
static inline double symslide_atan2(double y, double x) {{
  double ax = fabs(x), ay = fabs(y);
  double both_inf = (ax == INFINITY) & (ay == INFINITY) ? 1.0 : 0.0;
  ax = both_inf != 0.0 ? 1.0 : ax;
  ay = both_inf != 0.0 ? 1.0 : ay;
  double mx = ay > ax ? ay : ax, mn = ay > ax ? ax : ay;        /* t = mn / mx in [0, 1] */
  double big = mn > {h(_TAN_PI_8)} * mx ? 1.0 : 0.0;            /* t > tan(pi/8) */
  double sc = mx > 0x1p1000 ? 0x1p-8 : 1.0;                      /* keep mn + mx finite */
  double smn = mn * sc, smx = mx * sc;
  double num = big != 0.0 ? smn - smx : mn;                      /* u = (t - 1) / (t + 1) */
  double den = big != 0.0 ? smn + smx : (mx == 0.0 ? 1.0 : mx);  /* or u = t */
  double u = num / den, z = u * u, z2 = z * z, z4 = z2 * z2, z8 = z4 * z4;
  double p = (({c[0]} + {c[1]} * z) + ({c[2]} + {c[3]} * z) * z2)
           + (({c[4]} + {c[5]} * z) + ({c[6]} + {c[7]} * z) * z2) * z4
           + (({c[8]} + {c[9]} * z) + {c[10]} * z2) * z8;
  double r = u + (u * z) * p;                                    /* atan(u), |u| <= tan(pi/8) */
  double at1 = {h(math.pi / 4)} + ({h(_PI_LO / 4)} + r);
  double at = big != 0.0 ? at1 : r;                              /* atan(mn / mx) */
  /* atan(|y| / |x|) = pi/2 - at when |y| > |x|; then pi - that when x < 0; in one rounding: */
  double swap = ay > ax ? 1.0 : 0.0, xneg = copysign(1.0, x) < 0.0 ? 1.0 : 0.0;
  double bhi = swap != 0.0 ? {h(math.pi / 2)} : (xneg != 0.0 ? {h(math.pi)} : 0.0);
  double blo = swap != 0.0 ? {h(_PI_LO / 2)} : (xneg != 0.0 ? {h(_PI_LO)} : 0.0);
  double v = bhi + (blo + (swap != xneg ? -at : at));
  v = copysign(v, y);
  return (x != x) | (y != y) ? x + y : v;
}}
#define atan2 symslide_atan2
#define fmax symslide_fmax
#define fmin symslide_fmin
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define SYMSLIDE_X86_64 1
SYMSLIDE_EXPORT int symslide_cpu_has_avx2(void) {{
  __builtin_cpu_init(); return __builtin_cpu_supports("avx2") ? 1 : 0;
}}
#else
SYMSLIDE_EXPORT int symslide_cpu_has_avx2(void) {{ return 0; }}
#endif
SYMSLIDE_EXPORT void symslide_atan2_array(int64_t n, const double* y, const double* x, double* out) {{
  for (int64_t i = 0; i < n; ++i) out[i] = symslide_atan2(y[i], x[i]);
}}
/* ---- casadi CodeGenerator output ---- */
"""


def _casadi_source(fn: ca.Function) -> str:
    cg = ca.CodeGenerator(fn.name(), {"with_header": False, "casadi_int": "long long int",
                                      "casadi_real": "double", "with_mem": False})
    cg.add(fn)
    return cg.dump()


def restricted_function(fn: ca.Function, outputs, name: str) -> ca.Function:
    """``fn`` with only the named outputs (dead code of the others eliminated for SX)."""
    idx = [fn.index_out(o) for o in outputs]
    if fn.is_a("SXFunction"):
        sx = fn.sx_in()
        sx_out = fn.call(sx)
        return ca.Function(name, sx, [sx_out[i] for i in idx], fn.name_in(), list(outputs))
    mx = fn.mx_in()
    mx_out = fn.call(mx)
    return ca.Function(name, mx, [mx_out[i] for i in idx], fn.name_in(), list(outputs))


def _sizes(fn: ca.Function) -> str:
    return "".join(
        f"#define SYMSLIDE_{k.upper()} {max(1, int(getattr(fn, k)()))}\n"
        for k in ("sz_arg", "sz_res", "sz_iw", "sz_w")
    )


_FORCE_ANGLE_LOOP = """
/* ---- symslide batch loop: samples in blocks x edges, then min / argmin over edges ---- */
@SIZES@#define SYMSLIDE_BLOCK @BLOCK@
#define SYMSLIDE_FA_ARGS int64_t T, int64_t E, const double* restrict q0, \\
  const double* restrict q1, const double* restrict fr, int64_t sfr, \\
  const double* restrict mr, int64_t smr, double* restrict theta, double* restrict sigma, \\
  double* restrict d_norm, double* restrict f_star_norm, double* restrict measure, \\
  double* restrict alpha, int64_t* restrict critical
#define SYMSLIDE_FA_PASS T, E, q0, q1, fr, sfr, mr, smr, theta, sigma, d_norm, f_star_norm, \\
  measure, alpha, critical

static inline __attribute__((always_inline)) int64_t symslide_fa_loop(SYMSLIDE_FA_ARGS) {
  const casadi_real* arg[SYMSLIDE_SZ_ARG];
  casadi_real* res[SYMSLIDE_SZ_RES];
  casadi_int iw[SYMSLIDE_SZ_IW];
  casadi_real w[SYMSLIDE_SZ_W];
  double p0[3], p1[3], f[3], m[3], o[5];
  int64_t t0, t, e, k;
  for (k = 0; k < SYMSLIDE_SZ_ARG; ++k) arg[k] = 0;
  for (k = 0; k < SYMSLIDE_SZ_RES; ++k) res[k] = 0;
  arg[0] = p0; arg[1] = p1; arg[2] = f; arg[3] = m;
  for (k = 0; k < 5; ++k) res[k] = o + k;
  for (t0 = 0; t0 < T; t0 += SYMSLIDE_BLOCK) {
    int64_t t1 = t0 + SYMSLIDE_BLOCK < T ? t0 + SYMSLIDE_BLOCK : T;
    for (e = 0; e < E; ++e) {
      for (k = 0; k < 3; ++k) { p0[k] = q0[3 * e + k]; p1[k] = q1[3 * e + k]; }
      for (t = t0; t < t1; ++t) {
        for (k = 0; k < 3; ++k) { f[k] = fr[t * sfr + k]; m[k] = mr[t * smr + k]; }
        @F0@(arg, res, iw, w, 0);
        k = t * E + e;
        theta[k] = o[0]; sigma[k] = o[1]; d_norm[k] = o[2]; f_star_norm[k] = o[3];
        measure[k] = o[4];
      }
    }
    /* alpha = min over edges, critical = first index attaining it; NaN wins, as numpy.argmin */
    for (t = t0; t < t1; ++t) { alpha[t] = measure[t * E]; critical[t] = 0; }
    for (e = 1; e < E; ++e) {
      for (t = t0; t < t1; ++t) {
        double v = measure[t * E + e], b = alpha[t];
        int better = (v < b) | ((v != v) & (b == b));
        alpha[t] = better ? v : b;
        critical[t] = better ? e : critical[t];
      }
    }
  }
  return 0;
}

SYMSLIDE_EXPORT __attribute__((flatten)) int64_t symslide_force_angle_default(SYMSLIDE_FA_ARGS) {
  return symslide_fa_loop(SYMSLIDE_FA_PASS);
}
#ifdef SYMSLIDE_X86_64
SYMSLIDE_EXPORT __attribute__((flatten, target("avx2")))
int64_t symslide_force_angle_avx2(SYMSLIDE_FA_ARGS) {
  return symslide_fa_loop(SYMSLIDE_FA_PASS);
}
#endif
"""


@functools.lru_cache(maxsize=None)
def _force_angle_source() -> str:
    from . import function

    fn = restricted_function(function("edge_measure"), FORCE_ANGLE_OUTPUTS, "symslide_edge_measure")
    loop = (_FORCE_ANGLE_LOOP.replace("@SIZES@", _sizes(fn))
            .replace("@BLOCK@", str(_BLOCK)).replace("@F0@", fn.name()))
    header = ("/* symslide force-angle kernel, generated by symslide.model.compiled from the "
              "derived casadi Function edge_measure; do not edit. */\n")
    return header + _prelude() + _casadi_source(fn) + loop


# --- the force-angle kernel -------------------------------------------------------------------
def _pointer(arr: np.ndarray) -> int:
    return arr.ctypes.data


class ForceAngleKernel:
    """The compiled force-angle measure over T samples and E tip-over axes.

    Call it as ``kernel(edge_start, edge_end, f_r, m_r)``; see :meth:`__call__`. Built by
    :func:`compiled_force_angle`.

    Attributes
    ----------
    path : Path
        The shared library (its generated C source sits next to it, ``.c``).
    isa : str
        The instruction-set variant in use, ``"default"`` or ``"avx2"``.
    """

    _ARGTYPES = [ctypes.c_int64, ctypes.c_int64] + [ctypes.c_void_p] * 3 + [ctypes.c_int64] \
        + [ctypes.c_void_p, ctypes.c_int64] + [ctypes.c_void_p] * 7

    def __init__(self, lib: ctypes.CDLL, path: Path, isa: str):
        self.path, self.isa = path, isa
        self._fn = getattr(lib, f"symslide_force_angle_{isa}")
        self._fn.argtypes, self._fn.restype = self._ARGTYPES, ctypes.c_int64
        self._atan2 = lib.symslide_atan2_array
        self._atan2.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * 3
        self._atan2.restype = None

    def __repr__(self) -> str:
        return f"ForceAngleKernel(isa={self.isa!r}, path={str(self.path)!r})"

    def __call__(self, edge_start, edge_end, f_r, m_r) -> dict[str, np.ndarray]:
        """Evaluate the force-angle terms for every sample and edge.

        Parameters
        ----------
        edge_start, edge_end : (E, 3) array_like
            End points q0, q1 of each tip-over axis in B (``geometry.support_edges``).
        f_r, m_r : (T, 3) or (3,) array_like
            Resultant force and moment at the CoM in B; a single row is broadcast.

        Returns
        -------
        dict of ndarray
            ``theta``, ``sigma``, ``d_norm``, ``f_star_norm``, ``measure`` as (T, E);
            ``alpha`` (T,), the min over edges of ``measure``; ``critical_edge`` (T,) int64, the
            first edge attaining it (a NaN measure wins, as with ``numpy.argmin``).
        """
        q0 = np.ascontiguousarray(edge_start, dtype=np.float64)
        q1 = np.ascontiguousarray(edge_end, dtype=np.float64)
        if q0.ndim != 2 or q0.shape[1:] != (3,) or q0.shape != q1.shape or len(q0) == 0:
            raise ValueError(f"edge_start, edge_end: expected two (E, 3) arrays with E >= 1, "
                             f"got {np.shape(edge_start)} and {np.shape(edge_end)}")
        rows = []
        for name, value in (("f_r", f_r), ("m_r", m_r)):
            arr = np.ascontiguousarray(value, dtype=np.float64)
            if arr.ndim == 1:
                arr = arr[None, :]
            if arr.ndim != 2 or arr.shape[1] != 3:
                raise ValueError(f"{name}: expected shape (T, 3) or (3,), got {np.shape(value)}")
            rows.append(arr)
        fr, mr = rows
        if len(fr) != len(mr) and 1 not in (len(fr), len(mr)):
            raise ValueError(f"f_r has {len(fr)} samples but m_r has {len(mr)}")
        T, E = (max(len(fr), len(mr)) if len(fr) and len(mr) else 0), len(q0)
        out: dict[str, np.ndarray] = {name: np.empty((T, E)) for name in FORCE_ANGLE_OUTPUTS}
        out["alpha"], out["critical_edge"] = np.empty(T), np.empty(T, dtype=np.int64)
        if T:
            self._fn(T, E, _pointer(q0), _pointer(q1),
                     _pointer(fr), 3 if len(fr) > 1 else 0, _pointer(mr), 3 if len(mr) > 1 else 0,
                     *(_pointer(out[name]) for name in FORCE_ANGLE_OUTPUTS),
                     _pointer(out["alpha"]), _pointer(out["critical_edge"]))
        return out

    def atan2(self, y, x) -> np.ndarray:
        """Return the kernel's portable ``atan2`` elementwise (for testing it against the libm one)."""
        y, x = np.broadcast_arrays(np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64))
        shape = y.shape
        y, x = np.ascontiguousarray(y.ravel()), np.ascontiguousarray(x.ravel())
        out = np.empty_like(y)
        self._atan2(y.size, _pointer(y), _pointer(x), _pointer(out))
        return out.reshape(shape)


def compiled_force_angle(isa: str = "auto") -> ForceAngleKernel:
    """Return the force-angle kernel compiled from the derived ``edge_measure`` Function.

    casadi's CodeGenerator writes the body (``edge_measure`` restricted to theta, sigma, d_norm,
    f_star_norm and measure); a generated loop runs it over blocks of samples and every edge and
    takes the min / argmin over edges. The library is compiled once per machine into
    :func:`cache_dir` and loaded once per process.

    Parameters
    ----------
    isa : {"auto", "default", "avx2"}
        Instruction-set variant. ``"default"`` is the compiler's baseline (SSE2 on x86-64);
        ``"avx2"`` is the same code vectorized four-wide and gives bit-identical results (no
        FMA, no reassociation); ``"auto"`` picks AVX2 where the CPU has it.

    Returns
    -------
    ForceAngleKernel

    Raises
    ------
    CompilerNotFoundError
        When the kernel is not in the cache and there is no C compiler.
    RuntimeError
        When the compiler fails.
    """
    if isa not in ("auto", "default", "avx2"):
        raise ValueError(f"isa: expected 'auto', 'default' or 'avx2', got {isa!r}")
    lib, path = load_kernel("force_angle", _force_angle_source())
    has_avx2 = hasattr(lib, "symslide_force_angle_avx2") and bool(lib.symslide_cpu_has_avx2())
    if isa == "avx2" and not has_avx2:
        raise RuntimeError("isa='avx2': this CPU or platform has no AVX2; use isa='default'")
    if isa == "auto":
        isa = "avx2" if has_avx2 else "default"
    return ForceAngleKernel(lib, path, isa)


# --- generic batching -------------------------------------------------------------------------
_BATCH_LOOP = """
/* ---- symslide batch loop: one call of the function per sample ---- */
@SIZES@static const int64_t symslide_nnz_out[@N_OUT@] = {@NNZ_OUT@};

SYMSLIDE_EXPORT __attribute__((flatten)) int64_t symslide_batch(
    int64_t T, const double* const* in, const int64_t* in_stride, double* const* out,
    casadi_int* iw, casadi_real* w) {
  const casadi_real* arg[SYMSLIDE_SZ_ARG];
  casadi_real* res[SYMSLIDE_SZ_RES];
  int64_t t, i;
  for (i = 0; i < SYMSLIDE_SZ_ARG; ++i) arg[i] = 0;
  for (i = 0; i < SYMSLIDE_SZ_RES; ++i) res[i] = 0;
  for (t = 0; t < T; ++t) {
    for (i = 0; i < @N_IN@; ++i) arg[i] = in[i] + t * in_stride[i];
    for (i = 0; i < @N_OUT@; ++i) res[i] = out[i] + t * symslide_nnz_out[i];
    if (@F@(arg, res, iw, w, 0)) return t + 1;
  }
  return 0;
}
"""


def _core_shape(sp: ca.Sparsity) -> tuple[int, ...]:
    r, c = sp.size1(), sp.size2()
    if r == 1 and c == 1:
        return ()
    if c == 1:
        return (r,)
    if r == 1:
        return (c,)
    return (r, c)


def _to_nz(arr: np.ndarray, sp: ca.Sparsity, core: tuple[int, ...]) -> np.ndarray:
    """(T, *core) values -> (T, nnz) nonzeros in casadi's (column-major) order."""
    rows, cols = (np.asarray(v, dtype=np.intp) for v in sp.get_triplet())
    if len(core) == 0:
        picked = arr.reshape(len(arr), 1)[:, :sp.nnz()]
    elif len(core) == 1:
        picked = arr[:, rows if sp.size2() == 1 else cols]
    else:
        picked = arr[:, rows, cols]
    return np.ascontiguousarray(picked).reshape(len(arr), sp.nnz())


def _from_nz(buf: np.ndarray, sp: ca.Sparsity, core: tuple[int, ...]) -> np.ndarray:
    """(T, nnz) nonzeros -> dense (T, *core) values."""
    T = len(buf)
    rows, cols = (np.asarray(v, dtype=np.intp) for v in sp.get_triplet())
    dense: np.ndarray = np.zeros((T, *core))
    if len(core) == 0:
        if sp.nnz():
            dense[:] = buf[:, 0]
    elif len(core) == 1:
        dense[:, rows if sp.size2() == 1 else cols] = buf
    else:
        dense[:, rows, cols] = buf
    return dense


class BatchedFunction:
    """A casadi Function compiled with a loop over samples.

    Inputs and outputs use the function's shapes with a leading sample axis: a scalar becomes
    (T,), a vector (n x 1 or 1 x n) becomes (T, n), a matrix (T, r, c). An input given without
    the sample axis (or with T = 1) is broadcast to every sample. Sparse outputs are returned
    dense (structural zeros filled with 0). Built by :func:`compile_batched`.

    Attributes
    ----------
    function : casadi.Function
        The compiled function.
    path : Path
        The shared library.
    """

    def __init__(self, fn: ca.Function, lib: ctypes.CDLL, path: Path):
        self.function, self.path = fn, path
        self._fn = lib.symslide_batch
        self._fn.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * 5
        self._fn.restype = ctypes.c_int64
        self._in = [(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
        self._out = [(fn.name_out(i), fn.sparsity_out(i)) for i in range(fn.n_out())]
        self._sz_iw, self._sz_w = max(1, fn.sz_iw()), max(1, fn.sz_w())

    def __repr__(self) -> str:
        return f"BatchedFunction({self.function.name()!r}, path={str(self.path)!r})"

    def __call__(self, *args) -> dict[str, np.ndarray]:
        """Evaluate every sample.

        Parameters
        ----------
        *args : array_like
            One per function input, in order, each with or without a leading sample axis.

        Returns
        -------
        dict of ndarray
            Output name -> (T, ...) array.
        """
        if len(args) != len(self._in):
            raise TypeError(f"{self.function.name()}: expected {len(self._in)} inputs "
                            f"{[n for n, _ in self._in]}, got {len(args)}")
        nz, lengths = [], []
        for (name, sp), value in zip(self._in, args):
            core = _core_shape(sp)
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape == core:
                arr = arr[None]
            if arr.ndim != len(core) + 1 or arr.shape[1:] != core:
                raise ValueError(f"{name}: expected shape (T, {', '.join(map(str, core))}) or "
                                 f"{core}, got {np.shape(value)}")
            nz.append(_to_nz(arr, sp, core))
            lengths.append(len(arr))
        T = max(lengths) if lengths else 1
        if any(n not in (1, T) for n in lengths):
            raise ValueError(f"{self.function.name()}: inputs have {lengths} samples; "
                             "each must have T or 1")
        outs = [np.zeros((T, sp.nnz())) for _, sp in self._out]
        if T and all(lengths):
            ptr = lambda arrs: (ctypes.c_void_p * max(1, len(arrs)))(  # noqa: E731
                *[_pointer(a) for a in arrs])
            strides = np.array([a.shape[1] if len(a) > 1 else 0 for a in nz] or [0], np.int64)
            iw, w = np.zeros(self._sz_iw, np.int64), np.zeros(self._sz_w)
            failed = self._fn(T, ptr(nz), _pointer(strides), ptr(outs), _pointer(iw), _pointer(w))
            if failed:
                raise RuntimeError(f"{self.function.name()}: evaluation failed at sample "
                                   f"{failed - 1}")
        return {name: _from_nz(buf, sp, _core_shape(sp)) for (name, sp), buf in zip(self._out, outs)}


def compile_batched(fn: ca.Function, outputs=None) -> BatchedFunction:
    """Compile a casadi Function with a loop over samples.

    Parameters
    ----------
    fn : casadi.Function
        A function without internal memory (an SX or MX expression graph), e.g.
        ``symslide.model.function("wheel_contact_spatial")``.
    outputs : sequence of str, optional
        Compute only these outputs (for an SX function the others' dead code is removed).

    Returns
    -------
    BatchedFunction

    Raises
    ------
    CompilerNotFoundError
        When the library is not in the cache and there is no C compiler.
    """
    name = fn.name()
    if outputs is not None:
        fn = restricted_function(fn, outputs, name)
    loop = (_BATCH_LOOP.replace("@SIZES@", _sizes(fn)).replace("@N_IN@", str(fn.n_in()))
            .replace("@N_OUT@", str(max(1, fn.n_out())))
            .replace("@NNZ_OUT@", ", ".join(str(fn.nnz_out(i)) for i in range(fn.n_out())) or "0")
            .replace("@F@", name))
    source = (f"/* {name}: batched by symslide.model.compiled; do not edit. */\n"
              + _prelude() + _casadi_source(fn) + loop)
    lib, path = load_kernel(f"batch_{name}", source)
    return BatchedFunction(fn, lib, path)
