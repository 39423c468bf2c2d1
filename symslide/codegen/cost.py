"""Cost of the generated controller: instructions per step (callgrind) and time per step against the Python block."""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from . import generator, layout
from .bindings import c_unpack
from .layout import MEASUREMENTS

__all__ = ["MAKE_CFLAGS", "recorded_measurements", "instructions_per_step", "seconds_per_step"]

#: The Makefile's default flags (what a user builds with).
MAKE_CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-ffp-contract=off")

_BENCH_MAIN = """/* callgrind driver: init once, then steps over recorded measurements. */
#include "symslide_controller.h"

#include <stdio.h>

static const double data[@K@][@NM@] = {
@DATA@
};

int main(void) {
  symslide_controller_t c;
  symslide_params_t p;
  symslide_measurements_t m[@K@];
  symslide_output_t o;
  double acc = 0.0;
  int k, r, i;
  if (symslide_params_default(&p, @N@) != SYMSLIDE_OK || symslide_controller_init(&c, &p) != SYMSLIDE_OK) return 2;
  for (k = 0; k < @K@; ++k) {
@UNPACK@
  }
  for (r = 0; r < @REPEATS@; ++r)
    for (k = 0; k < @K@; ++k) { symslide_controller_step(&c, &m[k], &o); acc += o.wrench[2]; }
  printf("%.17g\\n", acc);
  return 0;
}
"""


def recorded_measurements(scenario: str = "paper-3wheel", duration: float = 4.0, count: int = 256,
                          controller: str = "normal-force") -> np.ndarray:
    """Flat measurements (count, ...) the controller saw in a closed loop, spread over the run.

    The run covers approach (free flight), touchdown (tip-over and recovery) and the push
    (full contact), so the cost is that of the modes the controller meets.
    """
    from ..loop.python import make_controller, simulate
    from ..sim.scenario import load_scenario

    sc = load_scenario(scenario)
    seen: list[np.ndarray] = []
    inner = make_controller(controller, sc.geometry, sc.vehicle, sc.gains, sc.controller_rate_hz)
    original = type(inner).__call__

    def record(self, meas):
        seen.append(layout.pack_measurements(meas))
        return original(self, meas)

    inner.__class__ = type("Recording", (type(inner),), {"__call__": record})
    simulate(sc, inner, duration=duration)
    rows = np.array(seen)
    idx = np.linspace(0, len(rows) - 1, min(count, len(rows))).round().astype(int)
    return rows[idx]


def instructions_per_step(meas: np.ndarray, n_wheels: int = 3, repeats: int = 20) -> dict:
    """Instructions per ``symslide_controller_step`` call, counted by valgrind's callgrind.

    Builds the generated sources with the Makefile's flags and a driver stepping over ``meas``
    ``repeats`` times; callgrind counts only inside the step (``--toggle-collect``, callees
    included: libm's sqrt, fmin, fmax, atan2).

    Returns
    -------
    dict
        ``instructions_per_step``, ``calls``, ``total_instructions``, ``compiler_flags``.
    """
    valgrind, cc = shutil.which("valgrind"), shutil.which("cc")
    if valgrind is None or cc is None:
        raise RuntimeError("instructions_per_step needs valgrind and a C compiler (cc) on PATH")
    files = generator.render((n_wheels,))
    K = len(meas)
    data = ",\n".join("  {" + ", ".join(repr(float(x)) for x in row) + "}" for row in meas)
    main = (_BENCH_MAIN.replace("@K@", str(K)).replace("@NM@", str(layout.flat_size(MEASUREMENTS)))
            .replace("@DATA@", data).replace("@N@", str(n_wheels)).replace("@REPEATS@", str(repeats))
            .replace("@UNPACK@", c_unpack(MEASUREMENTS, "m[k]", "data[k]", access=".")))
    with tempfile.TemporaryDirectory(prefix="symslide-cost-") as tmp:
        d = Path(tmp)
        for rel in ("symslide_controller.h", "symslide_controller.c", "symslide_controller_gen.c"):
            (d / rel).write_text(files[rel])
        (d / "bench.c").write_text(main)
        exe = d / "bench"
        subprocess.run([cc, *MAKE_CFLAGS, "-g", "-o", str(exe), str(d / "bench.c"), str(d / "symslide_controller.c"),
                        str(d / "symslide_controller_gen.c"), "-lm"], check=True, capture_output=True, text=True)
        out = d / "callgrind.out"
        proc = subprocess.run([valgrind, "--tool=callgrind", f"--callgrind-out-file={out}",
                               "--toggle-collect=symslide_controller_step", str(exe)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"callgrind failed: {proc.stderr[-2000:]}")
        total = None
        for line in out.read_text().splitlines():
            if line.startswith(("summary:", "totals:")):
                total = int(line.split()[1])
        if total is None:
            raise RuntimeError(f"no totals in {out}")
    calls = K * repeats
    return {"instructions_per_step": total / calls, "calls": calls, "total_instructions": total,
            "compiler_flags": " ".join(MAKE_CFLAGS), "n_wheels": n_wheels}


def seconds_per_step(meas: np.ndarray, n_wheels: int = 3, repeats: int = 5, library=None) -> dict:
    """Seconds per step of the C step (a C loop, one ctypes call) and of the Python block.

    Both step over the same measurements; each figure is the best of ``repeats``.
    """
    from ..control import NormalForceController
    from .bindings import load_library
    from .reference import measurements_from_flat

    lib = library or load_library()
    state = lib.new_state()
    params = layout.default_params(n_wheels)
    lib.init(state, params)
    rows = np.ascontiguousarray(meas, dtype=float)
    inner = max(1, 200_000 // len(rows))
    best_c = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        acc = lib.lib.symslide_bind_run(state.ctypes.data, len(rows), inner, rows.ctypes.data)
        best_c = min(best_c, (time.perf_counter() - t0) / (len(rows) * inner))
        if not np.isfinite(acc):
            raise RuntimeError("symslide_bind_run: the measurement struct is not the flat layout")
    py = NormalForceController(layout._default_geometry(n_wheels))
    objs = [measurements_from_flat(r, n_wheels) for r in rows]
    best_py = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for m in objs:
            py(m)
        best_py = min(best_py, (time.perf_counter() - t0) / len(objs))
    return {"c_seconds_per_step": best_c, "python_seconds_per_step": best_py, "speedup": best_py / best_c,
            "steps_timed_c": len(rows) * inner, "steps_timed_python": len(objs)}
