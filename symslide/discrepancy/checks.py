"""Nuisance fits checked against estimates taken straight from the log.

The workflow fits contact stiffness, damping and friction as nuisance (the log's metadata does
not give them) and hands them on (the augmented configuration, the synthesis's identified sets).
A nuisance fit can be wrong with a tight interval: when the model misses an effect (an actuator
lag the null model does not have), the nuisance takes up what it can of it (a 20 ms lag on a
1500 N/m board fitted as 985 N/m, mu 0.09 against 0.06). Two direct estimates need no model of
the dynamics:

- friction: the FT sensor's tangential over axial force while sliding
  (:func:`symslide.friction.sliding_friction`);
- stiffness: the static penetration. Where the log's metadata gives the surface, each wheel's
  gap is ``n . (c_k - p0) - r`` (wheel centre ``c_k`` from the measured pose, radius ``r``), and
  over the samples where every wheel is loaded and the tip stands still (no damping force) the
  stiffness per wheel is the ratio of sums ``sum f_n,k / sum (-gap_k)``, its interval a
  moving-block bootstrap over time blocks (the samples are correlated in time). Where the surface
  was estimated from the log the penetration is not observable (the estimated plane runs through
  the contact points), and no direct stiffness is given.

A fitted value *disagrees* with its direct estimate when the two intervals are disjoint and
the values differ by more than ``rel_tol`` (10 %: the two estimate slightly different things,
an FT ratio including the sticking moments of a reversal against an effective Coulomb
coefficient, so that on an exact model both tight intervals can miss each other by 1-2 %). A
fit that ends on a bound of its range is reported as such. Each check is a
:class:`NuisanceCheck`; ``Discrepancy.nuisance_checks_`` holds them, the JSON and the report show
them, and a disagreement raises a :class:`NuisanceWarning`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..bootstrap import ratio_of_sums, time_blocks
from ..friction import sliding_friction, tip_velocity_body
from ..io.log import Log, LogError
from .results import Effect

__all__ = ["NuisanceCheck", "NuisanceWarning", "DirectEstimate", "static_stiffness", "direct_estimates",
           "check_nuisance", "REL_TOL"]

#: Relative difference beyond which disjoint intervals count as a disagreement.
REL_TOL = 0.1


class NuisanceWarning(UserWarning):
    """A nuisance fit disagrees with its direct estimate (or ends on a bound of its range)."""


@dataclass
class DirectEstimate:
    """A nuisance parameter estimated from the log without the dynamics model."""

    value: float
    ci: tuple[float, float]
    samples: int
    method: str


@dataclass
class NuisanceCheck:
    """One nuisance parameter: its fit, its direct estimate, and whether they agree.

    ``status`` is ``"agrees"``, ``"disagrees"``, ``"at_bound"`` or ``"no direct estimate"``;
    ``note`` says why (the numbers, or why there is no direct estimate).
    """

    effect: str
    parameter: str
    fitted: float
    ci: list
    direct: float | None
    direct_ci: list | None
    method: str
    status: str
    note: str

    @property
    def ok(self) -> bool:
        """Whether the fit may be handed on (it agrees, or nothing contradicts it)."""
        return self.status in ("agrees", "no direct estimate")

    def to_dict(self) -> dict[str, Any]:
        """Return the check as the CLI's JSON writes it."""
        return {"effect": self.effect, "parameter": self.parameter, "fitted": self.fitted, "ci": self.ci,
                "direct": self.direct, "direct_ci": self.direct_ci, "method": self.method,
                "status": self.status, "ok": self.ok, "note": self.note}


def _gaps(log: Log, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Return (T, N) signed gaps of the wheels to the plane (negative: penetration)."""
    g = log.geometry
    R, p = log.rotation(), log.position()
    centres = np.asarray(g.wheel_centres, dtype=float)
    world = p[:, None, :] + np.einsum("tij,kj->tki", R, centres)
    return (world - point) @ normal - g.wheel_radius


def static_stiffness(log: Log, point: Sequence[float], normal: Sequence[float], max_speed: float = 0.005,
                     min_force: float = 1.0, block_s: float = 0.5, n_boot: int = 2000, seed: int = 0,
                     min_samples: int = 20) -> DirectEstimate:
    """Estimate the contact stiffness per wheel from the static penetration.

    Parameters
    ----------
    log : Log
        A log with the pose and the wheel normal forces ``fn_*``.
    point, normal : sequence of float
        The surface (a point on it, its outward normal toward the vehicle), in W.
    max_speed : float
        Largest tip speed (m/s) of a static sample: the damping force is then negligible.
    min_force : float
        Smallest normal force (N) of a loaded wheel; every wheel must be loaded.
    block_s, n_boot, seed
        Time blocks, resamples and seed of the moving-block bootstrap.
    min_samples : int
        Fewest static samples for an estimate.

    Raises
    ------
    LogError
        When the log has fewer than ``min_samples`` static samples with every wheel loaded.
    """
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    fn = log.normal_forces()
    pen = -_gaps(log, np.asarray(point, dtype=float), n)
    speed = np.linalg.norm(tip_velocity_body(log), axis=1)
    static = np.all(fn > min_force, axis=1) & np.all(pen > 0, axis=1) & (speed < max_speed)
    if static.sum() < min_samples:
        where = str(log.path) if log.path is not None else "<in-memory log>"
        raise LogError(f"{where}: {int(static.sum())} static samples with every wheel loaded "
                       f"(tip speed < {max_speed} m/s, f_n > {min_force} N, penetrating); the stiffness "
                       f"estimate needs {min_samples}")
    k, ci = ratio_of_sums(fn.sum(axis=1), pen.sum(axis=1), time_blocks(static, log.t, block_s),
                          np.random.default_rng(seed), n_boot)
    return DirectEstimate(k, ci, int(static.sum()),
                          "static penetration: sum f_n / sum penetration over static samples, every wheel loaded")


def direct_estimates(log: Log, surface: dict | None) -> dict[str, DirectEstimate | str]:
    """Return the direct estimates of the nuisance keys ("effect.param"), or why there is none.

    ``surface`` is the surface the log's metadata states ({point, normal}), None when it was
    estimated from the log.
    """
    out: dict[str, DirectEstimate | str] = {}
    try:
        f = sliding_friction(log)
        out["friction.mu"] = DirectEstimate(f.mu, f.ci, f.samples, "FT tangential / axial force while sliding")
    except LogError as exc:
        out["friction.mu"] = str(exc)
    if surface is None:
        out["contact_stiffness.stiffness"] = ("the surface was estimated from the log's contact points: the "
                                              "penetration is not observable")
    elif not log.has(*[f"fn_{i + 1}" for i in range(log.n_wheels)]):
        out["contact_stiffness.stiffness"] = "the log has no fn_* columns"
    else:
        try:
            out["contact_stiffness.stiffness"] = static_stiffness(log, surface["point"], surface["normal"])
        except LogError as exc:
            out["contact_stiffness.stiffness"] = str(exc)
    return out


def _compare(effect: str, parameter: str, fitted: float, ci: list, at_bound: bool,
             direct: DirectEstimate | str | None, rel_tol: float) -> NuisanceCheck:
    if at_bound:
        return NuisanceCheck(effect, parameter, fitted, ci, None, None, "", "at_bound",
                             f"the fit ends on a bound of its range ({fitted:.4g}): no interior optimum, the CI "
                             "means nothing; the data want a value the contact model cannot take (another effect "
                             "acting on the same channels)")
    if not isinstance(direct, DirectEstimate):
        return NuisanceCheck(effect, parameter, fitted, ci, None, None, "", "no direct estimate",
                             direct or "no direct estimate of this parameter")
    lo, hi = (float(c) for c in ci) if ci and None not in ci else (fitted, fitted)
    disjoint = hi < direct.ci[0] or lo > direct.ci[1]
    rel = abs(fitted - direct.value) / max(abs(direct.value), 1e-12)
    status = "disagrees" if disjoint and rel > rel_tol else "agrees"
    note = (f"fitted {fitted:.4g} [{lo:.4g}, {hi:.4g}], direct {direct.value:.4g} [{direct.ci[0]:.4g}, "
            f"{direct.ci[1]:.4g}] ({direct.samples} samples): {rel:.0%} apart, intervals "
            f"{'disjoint' if disjoint else 'overlapping'}")
    if status == "disagrees":
        note += ("; the model misses something the nuisance absorbs (an actuator lag, a force scale), or the "
                 "contact model does not fit this board; do not hand this fit on")
    return NuisanceCheck(effect, parameter, fitted, ci, direct.value, list(direct.ci), direct.method, status, note)


def check_nuisance(nuisance: Sequence[Effect], direct: dict[str, DirectEstimate | str],
                   rel_tol: float = REL_TOL) -> list[NuisanceCheck]:
    """Check every nuisance parameter against its direct estimate (and its range's bounds)."""
    return [_compare(e.name, p, float(v), list(e.ci.get(p, [None, None])), p in e.at_bound,
                     direct.get(f"{e.name}.{p}"), rel_tol)
            for e in nuisance for p, v in e.parameters.items()]
