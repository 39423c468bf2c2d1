"""Tip-over criteria: the force-angle measure, the normal-force criterion and contact conditions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import model
from .errors import InputError, finite_number
from .geometry import EndEffector, GeometryError, support_edges

__all__ = [
    "ForceAngle",
    "force_angle",
    "resultant_wrench",
    "static_normal_forces",
    "contact_mask",
    "mask_bits",
    "planar_contact_condition",
    "normal_force_margin",
    "flag_intervals",
    "PLANAR_CONDITIONS",
]

# The paper's Table "Contact Conditions": discretized beta for the planar system.
PLANAR_CONDITIONS = {-2: "free flight", -1: "tip-over (wheel 1 in contact)",
                     1: "tip-over (wheel 2 in contact)", 0: "full contact"}


@dataclass
class ForceAngle:
    """Force-angle measure over T samples and E tip-over axes.

    Attributes
    ----------
    alpha : (T,) array
        Whole-system measure, min over axes of theta_i ||d_i|| ||f_i*||; negative means a
        tip-over is in progress.
    theta : (T, E) array
        Signed candidate angle about each axis, rad.
    critical_edge : (T,) int array
        Index of the axis attaining the minimum.
    sigma, d_norm, f_star_norm, measure : (T, E) arrays
        Sign of theta, ||d_i||, ||f_i*|| and theta_i ||d_i|| ||f_i*||.
    edge_start, edge_end : (E, 3) arrays
        The axes' end points in B.
    """

    alpha: np.ndarray
    theta: np.ndarray
    critical_edge: np.ndarray
    sigma: np.ndarray
    d_norm: np.ndarray
    f_star_norm: np.ndarray
    measure: np.ndarray
    edge_start: np.ndarray
    edge_end: np.ndarray


def _numbers(name: str, value) -> np.ndarray:
    """``value`` as a float array, or an InputError naming ``name`` (not numpy's bare message)."""
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        shown = repr(value)
        raise InputError(f"{name}: expected numbers, got {shown[:80] + ' ...' if len(shown) > 80 else shown}") from None


def _finite_rows(name: str, arr: np.ndarray) -> None:
    ok = np.isfinite(arr).reshape(len(arr), -1).all(axis=1) if arr.ndim else np.isfinite(arr)
    if not np.all(ok):
        k = int(np.argmin(ok))
        raise InputError(f"{name}: sample {k} is not finite: {np.asarray(arr[k]).tolist()}")


def _samples(name: str, value) -> np.ndarray:
    arr = _numbers(name, value)
    shape = arr.shape
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name}: expected shape (T, 3) or (3,), got {shape}")
    _finite_rows(name, arr)
    return arr


def force_angle(points, f_r, m_r, *, backend: str = "auto") -> ForceAngle:
    """Return the paper's force-angle stability measure, vectorized over samples.

    Parameters
    ----------
    points : (N, 3) array_like
        Contact points in B, counter-clockwise about z_B (``EndEffector.contact_points``).
    f_r : (T, 3) or (3,) array_like
        Resultant force f_a - g^B at the CoM, in B.
    m_r : (T, 3) or (3,) array_like
        Resultant moment tau_a about the CoM, in B.
    backend : {"auto", "compiled", "numpy"}
        ``"numpy"`` evaluates the generated numpy module; ``"compiled"`` the C kernel of
        ``symslide.model.compiled`` (built once per machine; needs a C compiler the first time);
        ``"auto"`` uses the compiled kernel from ``compiled.AUTO_MIN_SAMPLES`` (2000) samples
        on when it can be built, else numpy. Both evaluate the same derived expressions and
        agree to ~1e-15; ``critical_edge`` can differ only where two axes tie to rounding.

    Returns
    -------
    ForceAngle
        ``alpha`` (T,), ``theta`` (T, E), ``critical_edge`` (T,) and the intermediate terms.
        Edge i joins point i to point i+1 (the last back to the first); with N = 2 the two
        axes pass through wheel 1 and wheel 2, normal to the plane of motion.

    See Also
    --------
    resultant_wrench : f_r and m_r of a log.

    Examples
    --------
    A planar tip pushing 10 N straight at the surface, then with a 0.5 N m tilting torque:

    >>> import symslide as ss
    >>> points = ss.planar_two_wheel().contact_points
    >>> round(float(ss.force_angle(points, [0, 0, 10.0], [0, 0, 0]).alpha[0]), 3)
    0.229
    >>> round(float(ss.force_angle(points, [0, 0, 10.0], [0, 0.5, 0]).alpha[0]), 3)
    0.038

    Along a log (here two seconds of the embedded virtual experiment's slide):

    >>> log = ss.data.virtual_experiment().slice(10.0, 12.0)
    >>> fa = ss.force_angle(log.geometry.contact_points, *ss.resultant_wrench(log))
    >>> fa.alpha.shape, bool(fa.alpha.min() > 0)
    ((201,), True)
    """
    if backend not in ("auto", "compiled", "numpy"):
        raise InputError(f"backend: expected 'auto', 'compiled' or 'numpy', got {backend!r}")
    start, end = support_edges(_numbers("points", points))
    f_r, m_r = _samples("f_r", f_r), _samples("m_r", m_r)
    if len(f_r) != len(m_r) and 1 not in (len(f_r), len(m_r)):
        raise InputError(f"f_r has {len(f_r)} samples but m_r has {len(m_r)}")
    result = _force_angle(start, end, f_r, m_r, backend)
    if not np.all(np.isfinite(result.alpha)):
        k = int(np.argmin(np.isfinite(result.alpha)))
        kf, km = min(k, len(f_r) - 1), min(k, len(m_r) - 1)
        raise InputError(f"force_angle: sample {k}: the measure is not finite (|f_r| = "
                         f"{np.max(np.abs(f_r[kf])):.3g}, |m_r| = {np.max(np.abs(m_r[km])):.3g}): "
                         "the wrench is too large to evaluate in double precision")
    return result


def _force_angle(start, end, f_r, m_r, backend: str) -> ForceAngle:
    from .model import compiled

    kernel = None
    if backend == "compiled":
        kernel = compiled.compiled_force_angle()
    elif backend == "auto" and max(len(f_r), len(m_r)) >= compiled.AUTO_MIN_SAMPLES:
        try:
            kernel = compiled.compiled_force_angle()
        except compiled.CompilerNotFoundError:
            pass
        except RuntimeError as exc:
            import warnings

            warnings.warn(f"force_angle: compiled kernel unavailable, using numpy: {exc}",
                          RuntimeWarning, stacklevel=2)
    if kernel is not None:
        out = kernel(start, end, f_r, m_r)
        return ForceAngle(
            alpha=out["alpha"], theta=out["theta"], critical_edge=out["critical_edge"],
            sigma=out["sigma"], d_norm=out["d_norm"], f_star_norm=out["f_star_norm"],
            measure=out["measure"], edge_start=start, edge_end=end,
        )
    fa = model.numpy_module("force_angle")
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported by force_angle, once
        theta, sigma, d_norm, f_star_norm, measure, *_ = fa.edge_measure(
            start[:, None, :], end[:, None, :], f_r[None, :, :], m_r[None, :, :]
        )
    measure = measure.T
    critical = np.argmin(measure, axis=1)
    return ForceAngle(
        alpha=np.take_along_axis(measure, critical[:, None], axis=1)[:, 0],
        theta=theta.T, critical_edge=critical, sigma=sigma.T, d_norm=d_norm.T,
        f_star_norm=f_star_norm.T, measure=measure, edge_start=start, edge_end=end,
    )


def resultant_wrench(log, inertial: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """f_r = f_a - g^B and m_r = tau_a from a log's commanded wrench (paper, eq. fr_mr).

    With ``inertial=True`` the body's measured motion is also taken out (d'Alembert):
    f_r, m_r become the wrench the contacts must supply, w_a - g - (M nu' + C nu), with nu'
    from central differences of the logged velocities.
    """
    T = log.n_samples
    quat = log.quaternion()
    nu = np.hstack([np.einsum("tji,tj->ti", log.rotation(), log.velocity()), log.omega()])
    J = log.inertia
    J6 = np.array([J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2]])
    rb = model.function("rigid_body_spatial").map(T)
    M, Cv, G = rb(nu.T, quat.T, log.mass, J6, np.zeros(3), log.gravity)
    w = np.hstack([log.cmd_force(), log.cmd_torque()]) - np.asarray(G).T
    if inertial:
        nu_dot = np.gradient(nu, log.t, axis=0)
        M = np.asarray(M).reshape(6, T, 6).transpose(1, 0, 2)  # map stacks horizontally
        w = w - np.einsum("tij,tj->ti", M, nu_dot) - np.asarray(Cv).T
    return w[:, :3], w[:, 3:]


def static_normal_forces(geometry: EndEffector | np.ndarray, f_r, m_r) -> np.ndarray:
    """Return static normal forces (T, N) in full contact balancing the resultant (f_r, m_r).

    Statically determinate for three wheels; least squares for two (the moment about the
    wheel line is not balanced); minimum norm for four or more, which equals the solution for
    equal, linear wheel compliances under a rigid tip.
    """
    points = geometry.contact_points if isinstance(geometry, EndEffector) else np.asarray(geometry, float)
    n = len(points)
    if not 2 <= n <= 6:
        raise GeometryError(f"points: static distribution derived for 2 to 6 wheels, got {n}")
    f_r, m_r = _samples("f_r", f_r), _samples("m_r", m_r)
    w = np.hstack(np.broadcast_arrays(f_r, m_r))
    fn = model.function(f"normal_forces_{n}").map(len(w))
    f_n, _, _ = fn(points.ravel(), w.T)
    return np.asarray(f_n).T


def _delta(delta_F) -> float:
    return finite_number("delta_F", delta_F)


def contact_mask(fn, delta_F: float = 1.0) -> np.ndarray:
    """Wheels judged in contact by the normal-force criterion: f_ni >= delta_F, (T, N) bool.

    Raises InputError on a NaN force (no reading is not "out of contact": say which) or a
    non-finite delta_F.
    """
    fn = _numbers("fn", fn)
    delta = _delta(delta_F)
    if np.isnan(fn).any():
        where = np.argwhere(np.isnan(np.atleast_2d(fn)))[0]
        raise InputError(f"fn: sample {int(where[0])}, wheel {int(where[1]) + 1}: NaN normal force")
    return fn >= delta


def mask_bits(mask) -> np.ndarray:
    """Return the log format's ``contact_mask``: bit i-1 set where wheel i is in contact."""
    mask = np.atleast_2d(np.asarray(mask, dtype=bool))
    return (mask * (1 << np.arange(mask.shape[1]))).sum(axis=1).astype(np.int64)


def planar_contact_condition(fn, delta_F: float = 1.0) -> np.ndarray:
    """Discretized beta of the paper's Table "Contact Conditions" from (T, 2) normal forces.

    -2 free flight, -1 only wheel 1 in contact, +1 only wheel 2, 0 full contact.
    """
    mask = contact_mask(fn, delta_F)
    if mask.ndim != 2 or mask.shape[1] != 2:
        raise ValueError(f"fn: expected shape (T, 2) for the planar system, got {np.shape(fn)}")
    w1, w2 = mask[:, 0], mask[:, 1]
    return np.select([w1 & w2, w1, w2], [0, -1, 1], default=-2).astype(np.int64)


def normal_force_margin(fn, delta_F: float = 1.0) -> np.ndarray:
    """min_i f_ni - delta_F per sample: negative where some wheel is judged out of contact."""
    fn = _numbers("fn", fn)
    if np.isnan(fn).any():
        where = np.argwhere(np.isnan(np.atleast_2d(fn)))[0]
        raise InputError(f"fn: sample {int(where[0])}, wheel {int(where[1]) + 1}: NaN normal force")
    return np.min(fn, axis=-1) - _delta(delta_F)


def flag_intervals(t, flag) -> list[list[float]]:
    """[first, last] sample times of each run of True in ``flag`` (e.g. alpha < 0, a wheel out).

    ``t`` and ``flag`` are 1-D of one length; ``t`` finite and non-decreasing; ``flag``
    booleans (or 0/1). Anything else raises InputError.
    """
    t = _numbers("t", t)
    raw = np.asarray(flag)
    if t.ndim != 1 or raw.ndim != 1:
        raise InputError(f"flag_intervals: t and flag must be 1-D, got shapes {t.shape} and {raw.shape}")
    if len(t) != len(raw):
        raise InputError(f"flag_intervals: t has {len(t)} samples but flag has {len(raw)}")
    if not np.all(np.isfinite(t)):
        raise InputError(f"t: sample {int(np.argmin(np.isfinite(t)))} is not finite")
    if len(t) > 1 and np.any(np.diff(t) < 0):
        k = int(np.argmax(np.diff(t) < 0)) + 1
        raise InputError(f"t: decreases at sample {k} ({t[k - 1]:.6g} -> {t[k]:.6g})")
    if raw.dtype != bool:
        values = _numbers("flag", raw)
        if not np.all((values == 0) | (values == 1)):
            raise InputError("flag: expected booleans (or 0/1)")
        raw = values.astype(bool)
    edges = np.diff(np.concatenate([[0], raw.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [[float(t[a]), float(t[b])] for a, b in zip(starts, stops)]
