"""The Python reference of the generated controller: the derived casadi Function inside a numpy twin of the C shell.

The C shell's rules (``symslide_controller.c``), written once more in numpy so that many cases
can be checked at once: non-finite inputs become 0 (an all-zero quaternion then identity, as
:class:`symslide.control.Controller` does), inputs beyond their plausible magnitude are clamped,
the derived Function runs (casadi's own evaluator, mapped over the cases), non-finite outputs
become 0, the force saturates at ``force_max``, and the modes follow ``symslide.control.laws``.
:func:`python_controller_step` runs the same cases through the closed loop's Python block.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from . import generator, layout
from .layout import FAULTS, MAX_WHEELS, MEASUREMENTS, OUTPUTS

__all__ = ["sanitize", "reference_step_many", "python_controller_step", "measurements_from_flat"]

_NONFINITE_IN = FAULTS["NONFINITE_INPUT"][0]
_RANGE_IN = FAULTS["RANGE_INPUT"][0]
_NONFINITE_OUT = FAULTS["NONFINITE_OUTPUT"][0]


def sanitize(params: dict, meas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the C shell's input rules on (K, flat measurements): (sanitized copy, fault bits (K,))."""
    n = int(params["n_wheels"][0])
    m = np.array(meas, dtype=float, copy=True, ndmin=2)
    fault = np.zeros(len(m), dtype=np.int64)
    sl = layout.offsets(MEASUREMENTS)
    m[:, sl["pressure"].start + n:sl["pressure"].stop] = 0.0
    for f in MEASUREMENTS:
        start = sl[f.name].start
        count = n if f.name == "pressure" else f.size
        x = m[:, start:start + count]
        bad = ~np.isfinite(x)
        rows = bad.any(axis=1)
        x[bad] = 0.0
        fault[rows] |= _NONFINITE_IN
        if "quaternion" in f.name:
            x[rows & (x == 0.0).all(axis=1)] = [1.0, 0.0, 0.0, 0.0]
        limit = float(params[f.limit][0])
        hi, lo = x > limit, x < -limit
        x[hi], x[lo] = limit, -limit
        fault[(hi | lo).any(axis=1)] |= _RANGE_IN
        m[:, start:start + count] = x
    return m, fault


def _atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Libm's atan2 per element (the C shell's; numpy's SIMD variants can differ by an ulp)."""
    return np.array([math.atan2(a, b) for a, b in zip(y.tolist(), x.tolist())])


def _arguments(fn: ca.Function, params: dict, m: np.ndarray, state: np.ndarray, n: int) -> list[np.ndarray]:
    sl, st = layout.offsets(MEASUREMENTS), layout.offsets(layout.STATE)
    g = {k: np.asarray(v, dtype=float) for k, v in params.items()}
    K = len(m)

    def col(name):
        return m[:, sl[name]]

    planar = n == 2
    if planar:
        p, q, v, w = col("position"), col("quaternion"), col("velocity"), col("omega")
        rp, rq, rv, ra = col("ref_position"), col("ref_quaternion"), col("ref_velocity"), col("ref_acceleration")
        table = {
            "fn": col("pressure")[:, :2],
            "pose": np.column_stack([p[:, 0], p[:, 2], -2.0 * _atan2(q[:, 2], q[:, 0])]),
            "velocity": np.column_stack([v[:, 0], v[:, 2], -w[:, 1]]),
            "ref_pose": np.column_stack([rp[:, 0], rp[:, 2], -2.0 * _atan2(rq[:, 2], rq[:, 0])]),
            "ref_v": rv[:, [0, 2]], "ref_a": ra[:, [0, 2]],
            "gains": [g["k_p"][0], g["k_p"][2], g["k_d"][0], g["k_d"][2], g["k_R"][1], g["k_w"][1], g["k_f"][0],
                      g["k_I"][0]],
            "k_n": g["k_n"][:1], "tau_max": g["tau_max"][1:2], "J": g["inertia"][1:2],
        }
    else:
        table = {
            "fn": col("pressure")[:, :n], "p": col("position"), "quat": col("quaternion"), "v": col("velocity"),
            "omega": col("omega"), "ref_p": col("ref_position"), "ref_v": col("ref_velocity"),
            "ref_a": col("ref_acceleration"), "ref_quat": col("ref_quaternion"), "k_p": g["k_p"], "k_d": g["k_d"],
            "k_R": g["k_R"], "k_w": g["k_w"], "k_force": [g["k_f"][0], g["k_I"][0]], "tau_max": g["tau_max"],
            "J": g["inertia"], "k_n": g["k_n"][:n],
        }
    planes = 1 if planar else n
    table.update({"points": g["points"][:3 * n], "integral_n": state[:, st["integral_n"]][:, :planes],
                  "contact_prev": state[:, st["contact_prev"]][:, :n],
                  "dk_n_rec": g["k_n_recovery"][:planes] - g["k_n"][:planes],
                  "k_rate": g["k_rate"], "k_In": g["k_In"], "mu_hat": g["mu_hat"], "slide_eps": g["slide_speed_eps"],
                  "hysteresis": g["hysteresis"]})
    table.update({"est_fz": col("est_wrench")[:, 2:3], "ref_fz": col("ref_force"), "integral": state[:, :1],
                  "delta_F": g["delta_F"], "dt": g["dt"], "m": g["mass"], "g": g["gravity"]})
    args = []
    for i in range(fn.n_in()):
        value = np.asarray(table[fn.name_in(i)], dtype=float)
        value = np.broadcast_to(value.reshape(-1) if value.ndim < 2 else value, (K, fn.nnz_in(i)))
        args.append(np.ascontiguousarray(value.T))
    return args


def reference_step_many(params: dict, meas: np.ndarray, integral: np.ndarray) -> np.ndarray:
    """Return the reference outputs (K, flat outputs, as ``layout.OUTPUTS``) of one step per case.

    Parameters
    ----------
    params : dict
        Parameter fields (:func:`symslide.codegen.layout.params_from`).
    meas : (K, flat measurements) ndarray
        Raw measurements, possibly non-finite or huge.
    integral : (K,) or (K, flat layout.STATE) ndarray
        The controller state before each case's step (a force integral alone: the rest zero).
    """
    n = int(params["n_wheels"][0])
    fn = generator.generated_function(n)
    m, fault = sanitize(params, meas)
    K = len(m)
    state = layout.state_rows(integral, K)
    res = fn.map(K).call([ca.DM(a) for a in _arguments(fn, params, m, state, n)])
    outs = {fn.name_out(i): np.asarray(res[i]).T.reshape(K, -1) for i in range(fn.n_out())}
    planar = n == 2
    w = outs["wrench"]
    if planar:
        z = np.zeros(K)
        w = np.column_stack([w[:, 0], z, w[:, 1], z, -w[:, 2], z])
    w = w.copy()
    bad = ~np.isfinite(w)
    w[bad] = 0.0
    fault[bad.any(axis=1)] |= _NONFINITE_OUT
    fmax = float(params["force_max"][0])
    f = w[:, :3]
    f[f > fmax] = fmax
    f[f < -fmax] = -fmax
    planes = 1 if planar else n
    e_n = np.zeros((K, MAX_WHEELS))
    e_n[:, :planes] = outs["e_n"][:, :planes]
    bad = ~np.isfinite(e_n)
    e_n[bad] = 0.0
    fault[bad.any(axis=1)] |= _NONFINITE_OUT
    nxt = outs["integral_next"][:, 0].copy()
    bad = ~np.isfinite(nxt)
    nxt[bad] = 0.0
    fault[bad] |= _NONFINITE_OUT
    integral_n = np.zeros((K, MAX_WHEELS))
    if "integral_n_next" in outs:
        integral_n[:, :planes] = outs["integral_n_next"][:, :planes]
        bad = ~np.isfinite(integral_n)
        integral_n[bad] = 0.0
        fault[bad.any(axis=1)] |= _NONFINITE_OUT

    def to_int(x, lo, hi):
        ok = (x >= lo) & (x <= hi)
        fault[~ok] |= _NONFINITE_OUT
        return np.where(ok, np.trunc(np.where(ok, x, lo)), lo).astype(np.int64)

    if planar:
        beta = to_int(outs["beta"][:, 0], -2, 1)
        mode = np.array([0, 1, 2, 1])[beta + 2]
        mask = np.array([0, 1, 3, 2])[beta + 2]
    else:
        beta = np.zeros(K, dtype=np.int64)
        mode = to_int(outs["mode"][:, 0], 0, 2)
        mask = to_int(outs["mask"][:, 0], 0, 2 ** n - 1)
    values = {"wrench": w, "mode": mode, "contact_mask": mask, "fault": fault, "beta": beta, "e_n": e_n,
              "integral": nxt, "integral_n": integral_n}
    return np.column_stack([np.asarray(values[f.name], dtype=float).reshape(K, f.size) for f in OUTPUTS])


def measurements_from_flat(flat: np.ndarray, n_wheels: int):
    """Return a :class:`symslide.control.Measurements` from one flat row (pressure cut to n_wheels)."""
    from ..control import Measurements

    sl = layout.offsets(MEASUREMENTS)
    kw: dict[str, Any] = {f.name: np.array(flat[sl[f.name]], dtype=float) for f in MEASUREMENTS}
    kw["pressure"] = kw["pressure"][:n_wheels]
    kw["ref_force"] = float(kw["ref_force"][0])
    return Measurements(t=0.0, **kw)


def python_controller_step(controller, params: dict, meas: np.ndarray, integral: np.ndarray) -> np.ndarray:
    """Return the closed loop's Python block (``NormalForceController``) on each case, inside the shell's range rules.

    Each case is first clamped to the plausibility limits (the one rule the Python block does
    not have; non-finite values pass through to its own sanitizing), then stepped from
    ``integral[k]`` (a force integral, or a row of ``layout.STATE``); the force is saturated at
    ``force_max``. Returns (K, flat outputs).
    """
    n = int(params["n_wheels"][0])
    rows = []
    sl = layout.offsets(MEASUREMENTS)
    fmax = float(params["force_max"][0])
    meas = np.atleast_2d(meas)
    state, st = layout.state_rows(integral, len(meas)), layout.offsets(layout.STATE)
    for k, row in enumerate(meas):
        row = np.array(row, dtype=float)
        finite = np.isfinite(row)
        clamped, range_fault = sanitize(params, np.where(finite, row, 0.0))
        clamped = np.where(finite, clamped[0], row)
        clamped[sl["pressure"].start + n:sl["pressure"].stop] = 0.0
        controller.integral = float(state[k, 0])
        controller.integral_n = state[k, st["integral_n"]][:1 if n == 2 else n].copy()
        controller.contact_prev = state[k, st["contact_prev"]][:n].copy()
        out = controller(measurements_from_flat(clamped, n))
        w = np.asarray(out.wrench, dtype=float).copy()
        w[:3] = np.where(w[:3] > fmax, fmax, np.where(w[:3] < -fmax, -fmax, w[:3]))
        e_n = np.zeros(MAX_WHEELS)
        e_n[:len(out.info["e_n"])] = out.info["e_n"]
        fault = (_NONFINITE_IN if out.fault else 0) | int(range_fault[0] & _RANGE_IN)
        integral_n = np.zeros(MAX_WHEELS)
        integral_n[:len(controller.integral_n)] = controller.integral_n
        values = {"wrench": w, "mode": out.mode, "contact_mask": out.contact_mask, "fault": fault,
                  "beta": out.info.get("beta", 0), "e_n": e_n, "integral": controller.integral,
                  "integral_n": integral_n}
        rows.append(np.concatenate([np.asarray(values[f.name], dtype=float).reshape(f.size) for f in OUTPUTS]))
    return np.array(rows)
