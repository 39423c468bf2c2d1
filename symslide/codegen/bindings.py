"""ctypes bindings of the generated C controller, and the ``generated-c`` controller block for the closed loop."""

from __future__ import annotations

import ctypes
import hashlib
import threading
from pathlib import Path

import numpy as np

from ..control.base import Controller, ControlOutput, Measurements
from ..control.gains import Gains
from ..geometry import EndEffector
from ..model.compiled import build_library
from ..vocabulary import Vehicle
from . import generator, layout
from .layout import MEASUREMENTS, OUTPUTS, PARAMS

__all__ = ["BIND_CFLAGS", "c_unpack", "ControllerLibrary", "GeneratedController", "build_shared", "load_library"]

#: Flags of the shared library the bindings load: the Makefile's, plus -fPIC.
BIND_CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-ffp-contract=off", "-fPIC",
               "-shared")
_LOCK = threading.RLock()
_LIBS: dict[str, "ControllerLibrary"] = {}


def _flat(fields):
    """Yield each of ``fields`` with the index of its first double in their flat packing."""
    k = 0
    for f in fields:
        yield f, k
        k += f.size


def c_unpack(fields, var: str, src: str, to_int: str = "symslide_bind_int", access: str = "->") -> str:
    """Return C statements that fill the struct ``*var`` from a flat double array.

    The fields are read from ``src`` in the order of ``fields`` (``layout.PARAMS`` or
    ``MEASUREMENTS``); an ``int`` field goes through ``to_int``; the loops use an ``int i`` the
    caller declares. ``access`` joins ``var`` and a member: ``"->"`` for a pointer, ``"."``
    for a struct.
    """
    lines = []
    for f, k in _flat(fields):
        member = f"{var}{access}{f.name}"
        if f.ctype == "int":
            lines.append(f"  {member} = {to_int}({src}[{k}]);")
        elif f.size == 1:
            lines.append(f"  {member} = {src}[{k}];")
        else:
            lines.append(f"  for (i = 0; i < {f.size}; ++i) {member}[i] = {src}[{k} + i];")
    return "\n".join(lines)


def _glue() -> str:
    """Flat-array entry points (packing per ``layout``), for ctypes; not part of the flight library."""
    unpack = c_unpack

    def pack(fields, var, dst):
        return "\n".join(f"  {dst}[{k}] = (double){var}->{f.name};" if f.size == 1
                         else f"  for (i = 0; i < {f.size}; ++i) {dst}[{k} + i] = {var}->{f.name}[i];"
                         for f, k in _flat(fields))

    nm, no, ns = layout.flat_size(MEASUREMENTS), layout.flat_size(OUTPUTS), layout.flat_size(layout.STATE)
    return f"""/* symslide ctypes glue (symslide.codegen.bindings): flat double arrays <-> the structs. */
#include "symslide_controller.h"

#include <math.h>

static int symslide_bind_int(double x) {{ return (x >= -1e6 && x <= 1e6) ? (int)x : -1; }}
static void symslide_bind_params(const double* f, symslide_params_t* p) {{
  int i;
  (void)i;
{unpack(PARAMS, "p", "f")}
}}
static void symslide_bind_meas(const double* f, symslide_measurements_t* m) {{
  int i;
  (void)i;
{unpack(MEASUREMENTS, "m", "f")}
}}
static void symslide_bind_out(const symslide_output_t* o, double* f) {{
  int i;
  (void)i;
{pack(OUTPUTS, "o", "f")}
}}
int symslide_bind_sizeof(void) {{ return (int)sizeof(symslide_controller_t); }}
int symslide_bind_default(double* flat, int n_wheels) {{
  symslide_params_t p;
  int rc = symslide_params_default(&p, n_wheels), i;
  (void)i;
  if (rc != SYMSLIDE_OK) return rc;
{pack(PARAMS, "(&p)", "flat")}
  return SYMSLIDE_OK;
}}
int symslide_bind_init(symslide_controller_t* c, const double* params) {{
  symslide_params_t p;
  symslide_bind_params(params, &p);
  return symslide_controller_init(c, &p);
}}
int symslide_bind_set_params(symslide_controller_t* c, const double* params) {{
  symslide_params_t p;
  symslide_bind_params(params, &p);
  return symslide_controller_set_params(c, &p);
}}
void symslide_bind_reset(symslide_controller_t* c) {{ symslide_controller_reset(c); }}
double symslide_bind_get_integral(const symslide_controller_t* c) {{ return c->integral; }}
void symslide_bind_set_integral(symslide_controller_t* c, double v) {{ c->integral = v; }}
int symslide_bind_step(symslide_controller_t* c, const double* meas, double* out) {{
  symslide_measurements_t m;
  symslide_output_t o;
  int rc;
  symslide_bind_meas(meas, &m);
  rc = symslide_controller_step(c, &m, &o);
  symslide_bind_out(&o, out);
  return rc;
}}
/* One step per case from the given state (the differential test): a row of layout.STATE per case. */
int symslide_bind_step_many(symslide_controller_t* c, long n, const double* meas, const double* state,
                            double* out) {{
  long k;
  int i;
  for (k = 0; k < n; ++k) {{
    int rc;
    const double* s = state + k * {ns};
    c->integral = s[0];
    for (i = 0; i < SYMSLIDE_MAX_WHEELS; ++i) {{
      c->integral_n[i] = s[1 + i];
      c->contact_prev[i] = s[1 + SYMSLIDE_MAX_WHEELS + i];
    }}
    rc = symslide_bind_step(c, meas + k * {nm}, out + k * {no});
    if (rc != SYMSLIDE_OK) return rc;
  }}
  return SYMSLIDE_OK;
}}
/* repeats x n steps over measurement structs (the timing benchmark). The struct holds only
 * doubles in the flat order, so a flat row is one struct; NaN when that does not hold. */
double symslide_bind_run(symslide_controller_t* c, long n, long repeats, const double* meas) {{
  const symslide_measurements_t* m = (const symslide_measurements_t*)(const void*)meas;
  symslide_output_t o;
  double acc = 0.0;
  long k, r;
  if (sizeof(symslide_measurements_t) != {nm} * sizeof(double)) return NAN;
  for (r = 0; r < repeats; ++r)
    for (k = 0; k < n; ++k) {{ symslide_controller_step(c, &m[k], &o); acc += o.wrench[0]; }}
  return acc;
}}
const char* symslide_bind_error_string(int code) {{ return symslide_error_string(code); }}
"""


def build_shared(sources: dict[str, str], stem: str = "controller") -> Path:
    """Compile generated controller sources plus the ctypes glue into a cached shared library.

    ``sources`` maps a relative path to its text (``generator.render``); its ``.c`` and ``.h``
    files outside ``tests/`` are built with :data:`BIND_CFLAGS` by
    :func:`symslide.model.compiled.build_library` (keyed by a hash of the sources, the compiler
    and the flags; built in a private temporary folder and renamed into place).

    Raises
    ------
    CompilerNotFoundError
        When there is no C compiler and no cached build.
    RuntimeError
        When the compiler fails (its output is in the message).
    """
    files = {k: v for k, v in sources.items() if k.endswith((".c", ".h")) and not k.startswith("tests/")}
    files["symslide_bind.c"] = _glue()
    return build_library(stem, files, flags=BIND_CFLAGS, libraries=("-lm",), what="the generated controller",
                         remedy="set $CC or install gcc/clang")


class ControllerLibrary:
    """The loaded shared library of a generated controller, with flat-array calls.

    Attributes
    ----------
    path : Path
        The shared library.
    source_hash : str
        The generated code's source hash (``SYMSLIDE_CONTROLLER_SOURCE_HASH``).
    """

    def __init__(self, path: Path, source_hash: str):
        self.path, self.source_hash = path, source_hash
        lib = self.lib = ctypes.CDLL(str(path))
        vp, dbl, i32, lng = ctypes.c_void_p, ctypes.c_double, ctypes.c_int, ctypes.c_long
        sig = {"symslide_bind_sizeof": ([], i32), "symslide_bind_default": ([vp, i32], i32),
               "symslide_bind_init": ([vp, vp], i32), "symslide_bind_set_params": ([vp, vp], i32),
               "symslide_bind_reset": ([vp], None), "symslide_bind_get_integral": ([vp], dbl),
               "symslide_bind_set_integral": ([vp, dbl], None), "symslide_bind_step": ([vp, vp, vp], i32),
               "symslide_bind_step_many": ([vp, lng, vp, vp, vp], i32),
               "symslide_bind_run": ([vp, lng, lng, vp], dbl),
               "symslide_bind_error_string": ([i32], ctypes.c_char_p)}
        for name, (args, res) in sig.items():
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = args, res
        self.sizeof = lib.symslide_bind_sizeof()

    def new_state(self) -> np.ndarray:
        """Zeroed memory for one ``symslide_controller_t`` (8-byte aligned)."""
        return np.zeros(-(-self.sizeof // 8) + 1)

    def default_params(self, n_wheels: int) -> dict[str, np.ndarray]:
        """Return the C default parameters for ``n_wheels`` (field name -> array).

        Raises
        ------
        ValueError
            When the C controller does not serve ``n_wheels``.
        """
        flat = np.zeros(layout.flat_size(PARAMS))
        rc = self.lib.symslide_bind_default(flat.ctypes.data, n_wheels)
        if rc:
            raise ValueError(f"n_wheels: {self.error(rc)}")
        return layout.unpack_params(flat)

    def error(self, code: int) -> str:
        """Return the C message of an error code."""
        return self.lib.symslide_bind_error_string(code).decode()

    def init(self, state: np.ndarray, params: dict, *, keep_state: bool = False) -> None:
        """Initialize the controller memory ``state`` with ``params`` (field name -> array).

        With ``keep_state``, change the parameters of an initialized controller and keep its
        state (integrals, contact flags, mode).

        Raises
        ------
        ValueError
            When the C shell rejects the parameters (its message).
        """
        flat = np.ascontiguousarray(layout.pack_params(params))
        c_function = self.lib.symslide_bind_set_params if keep_state else self.lib.symslide_bind_init
        rc = c_function(state.ctypes.data, flat.ctypes.data)
        if rc:
            raise ValueError(f"generated controller: {self.error(rc)}")

    def step_many(self, state: np.ndarray, meas: np.ndarray, integral: np.ndarray) -> np.ndarray:
        """One step per row of ``meas`` (K, flat measurements); (K, flat outputs).

        ``integral`` is each case's controller state before the step: (K, flat ``layout.STATE``),
        or (K,) force integrals (the extended law's states zero).
        """
        meas = np.ascontiguousarray(meas, dtype=float)
        integral = layout.state_rows(integral, len(meas))
        out = np.zeros((len(meas), layout.flat_size(OUTPUTS)))
        rc = self.lib.symslide_bind_step_many(state.ctypes.data, len(meas), meas.ctypes.data, integral.ctypes.data,
                                              out.ctypes.data)
        if rc:
            raise RuntimeError(f"generated controller step: {self.error(rc)}")
        return out


def load_library(directory: str | Path | None = None, wheels=layout.SUPPORTED_WHEELS) -> ControllerLibrary:
    """Return the generated controller as a loaded library, built once per source (cached).

    Parameters
    ----------
    directory : path, optional
        A folder written by ``symslide codegen --out``; default: generate from the current
        derived model in memory.
    wheels : sequence of int
        Wheel counts, when generating in memory.
    """
    if directory is None:
        sources = generator.render(wheels)
    else:
        directory = Path(directory)
        names = ("symslide_controller.h", "symslide_controller.c", "symslide_controller_gen.c")
        missing = [n for n in names if not (directory / n).exists()]
        if missing:
            raise FileNotFoundError(f"{directory}: not a generated controller folder (missing {missing}); "
                                    "run `symslide codegen --out DIR`")
        sources = {n: (directory / n).read_text() for n in names}
    digest = hashlib.sha256("".join(sources[k] for k in sorted(sources) if k.endswith((".c", ".h"))).encode()
                            ).hexdigest()
    with _LOCK:
        lib = _LIBS.get(digest)
        if lib is None:
            header = sources["symslide_controller.h"]
            marker = 'SYMSLIDE_CONTROLLER_SOURCE_HASH "'
            start = header.index(marker) + len(marker)
            lib = _LIBS[digest] = ControllerLibrary(build_shared(sources), header[start:header.index('"', start)])
        return lib


class GeneratedController(Controller):
    """The generated C controller as a closed-loop block (``--controller generated-c``).

    It runs the C step on the raw measurements: sanitizing, modes and state are the C shell's.
    Same constructor as the Python blocks; ``limits`` overrides the C plausibility limits.
    """

    name = "generated-c"

    def __init__(self, geometry: EndEffector, vehicle: Vehicle = Vehicle(), gains: Gains = Gains(),
                 rate_hz: float = 100.0, library: ControllerLibrary | None = None, **limits):
        if not rate_hz > 0:
            raise ValueError(f"controller.rate_hz: must be > 0, got {rate_hz!r}")
        self.geometry, self.vehicle, self.gains, self.rate_hz = geometry, vehicle, gains, rate_hz
        self.planar = geometry.is_planar
        self.params = layout.params_from(geometry, vehicle, gains, rate_hz, **limits)
        self.library = library or load_library()
        self._state = self.library.new_state()
        self.library.init(self._state, self.params)
        self._meas = np.zeros(layout.flat_size(MEASUREMENTS))
        self._out = np.zeros(layout.flat_size(OUTPUTS))
        self._slices = layout.offsets(OUTPUTS)
        self._n = geometry.n_wheels

    @property
    def integral(self) -> float:
        """The C controller's integral state."""
        return float(self.library.lib.symslide_bind_get_integral(self._state.ctypes.data))

    @integral.setter
    def integral(self, value: float) -> None:
        self.library.lib.symslide_bind_set_integral(self._state.ctypes.data, float(value))

    def reset(self) -> None:
        """Reset the C controller's state (integral, filters, mode)."""
        if hasattr(self, "_state"):
            self.library.lib.symslide_bind_reset(self._state.ctypes.data)

    def set_params(self, **changes) -> None:
        """Change parameter fields (e.g. ``k_n=...``) at run time, keeping the state."""
        params = dict(self.params)
        for key, value in changes.items():
            if key not in params:
                raise ValueError(f"params.{key}: unknown field; known: {sorted(params)}")
            params[key] = np.broadcast_to(np.asarray(value, dtype=float), params[key].shape).copy()
        self.library.init(self._state, params, keep_state=True)
        self.params = params

    def __call__(self, meas: Measurements) -> ControlOutput:
        """Run one C control step on the raw measurements ``meas``."""
        layout.pack_measurements(meas, self._meas)
        rc = self.library.lib.symslide_bind_step(self._state.ctypes.data, self._meas.ctypes.data,
                                                 self._out.ctypes.data)
        if rc:
            raise RuntimeError(f"generated controller step: {self.library.error(rc)}")
        o, s = self._out, self._slices
        planes = 1 if self.planar else self._n
        info = {"e_n": o[s["e_n"]][:planes].copy(), "fault_bits": int(o[s["fault"]][0])}
        if self.planar:
            info["beta"] = int(o[s["beta"]][0])
        return ControlOutput(wrench=o[s["wrench"]].copy(), mode=int(o[s["mode"]][0]),
                             contact_mask=int(o[s["contact_mask"]][0]), fault=bool(o[s["fault"]][0]), info=info)

