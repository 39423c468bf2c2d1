"""Fitting effect parameters: Gauss-Newton on the window predictor, scored on held-out windows.

The window predictor steps a complementarity-contact plant, which is not differentiable (contact
modes switch), so the Jacobian of the residuals is taken by *central finite differences* over the
short-window predictor, all perturbed parameter vectors in one batch. Each Gauss-Newton step is
a box-constrained, Levenberg-damped linear least-squares problem solved with casadi's QP solver
(qrqp), in scaled parameters (each parameter divided by a typical magnitude, or its logarithm for
stiffness and damping). Confidence intervals come from the cluster-robust (sandwich) covariance
with prediction windows as clusters: residuals inside one window are strongly correlated, and the
sandwich also absorbs a misfit that is not white noise. Identifiability: the SVD of the scaled
Jacobian (dead directions), the change of cost per unit step of each parameter, and parameter
correlations above 0.95.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .base import DiscrepancyError
from .effects import CandidateEffect, Parameter
from .replay import WindowPredictor

__all__ = ["Objective", "FitResult", "ScaledSpace", "gauss_newton", "grid_start", "robust_window_cost",
           "window_weights"]


class Objective:
    """Weighted residual vector of a predictor: r = (prediction - measurement) / floor, per channel.

    With a window scale ``tau`` (the held-out score), :meth:`cost` sums the windows' costs
    compressed above ``tau`` (:func:`robust_window_cost`); the residuals themselves (what
    Gauss-Newton fits) and :meth:`window_ms` are never compressed.
    """

    def __init__(self, predictor: WindowPredictor, floors: dict[str, float], tau: float | None = None):
        self.predictor = predictor
        self.floors = floors
        self.channels = [c for c in predictor.channels if c in floors]
        self.tau = tau

    def residuals(self, K) -> tuple[np.ndarray, dict]:
        """(V, W, m) weighted residuals per window, and the raw per-channel residuals."""
        pred = self.predictor.predict(K)
        r = np.concatenate([pred.residuals[c] / self.floors[c] for c in self.channels], axis=2)
        return r, pred.residuals

    def window_costs(self, K) -> np.ndarray:
        """(V, W) plain cost of each window."""
        r, _ = self.residuals(K)
        return np.sum(r ** 2, axis=2)

    def cost(self, K) -> np.ndarray:
        """(V,) cost of each knob vector: window costs summed (compressed above ``tau``)."""
        r, _ = self.residuals(K)
        return np.sum(robust_window_cost(np.sum(r ** 2, axis=2), self.tau), axis=1)

    def window_ms(self, K) -> list[tuple[dict, np.ndarray]]:
        """Return per knob vector the per-window mean squares and costs.

        Each is ({channel: (W,) mean of (residual / floor)^2 per window}, (W,) plain window costs).
        """
        r, raw = self.residuals(K)
        costs = np.sum(r ** 2, axis=2)
        V = len(np.atleast_2d(K))
        return [({c: np.mean((raw[c][v] / self.floors[c]) ** 2, axis=1) for c in self.channels}, costs[v])
                for v in range(V)]


def robust_window_cost(costs: np.ndarray, tau: float | None) -> np.ndarray:
    """Compress window costs above the scale ``tau``.

    c for c <= tau, tau (1 + ln(c / tau)) above (None: c). Above a typical window's cost a
    window counts by its *relative* change (halving it is worth tau ln 2, whatever its size), so
    that a window the model cannot predict at all (an impact a sample early: tens of newtons on
    an FT channel whose floor is 0.1 N) neither decides a comparison alone nor lets an effect
    that nudges its timing pass, while an effect that explains such a window (contact damping at
    a touch-down) still gains much.
    """
    c = np.asarray(costs, float)
    if tau is None or not tau > 0:
        return c
    return np.where(c <= tau, c, tau * (1.0 + np.log(np.maximum(c, tau) / tau)))


def window_weights(costs: np.ndarray, tau: float | None) -> np.ndarray:
    """Return the compressed / plain cost of each window (1 at or below ``tau``).

    It is the weight of a window's squared residuals in the held-out gap ratios.
    """
    c = np.asarray(costs, float)
    return np.where(c > 0, robust_window_cost(c, tau) / np.where(c > 0, c, 1.0), 1.0)


@dataclass
class FitResult:
    """One fit: parameter values (reported units), CI, and diagnostics."""

    knobs: dict  # knob -> value
    values: dict  # "effect.param" -> value
    ci: dict  # "effect.param" -> [lo, hi]
    cost: float
    cost_start: float
    iterations: int
    n_windows: int
    n_residuals: int
    singular_values: list
    dead: list  # parameters whose unit step changes the cost by less than 1 (one noise variance)
    correlated: list  # [(a, b, rho)] with |rho| > 0.95
    history: list = field(default_factory=list)
    message: str = ""
    at_bound: dict = field(default_factory=dict)  # "effect.param" -> the bound of its range it ends on
    #: "effect.param" -> the value its fit ran into, for parameters pinned to nominal on a bound
    #: (set by :meth:`~symslide.discrepancy.selection.Workspace.fit_pinned`)
    pinned_at_bound: dict = field(default_factory=dict)


def _to_u(p, value):
    return np.log(value) / p.scale if p.log else value / p.scale


def _from_u(p, u):
    return np.exp(u * p.scale) if p.log else u * p.scale


#: The largest product grid of one effect's parameters that :func:`grid_start` searches jointly.
MAX_PRODUCT_GRID = 64


def grid_start(objective: Objective, K0: np.ndarray, params: list[tuple[CandidateEffect, Parameter]]) -> np.ndarray:
    """Return K0 with the parameters that have a ``grid`` moved to the best of their grid values.

    The gridded parameters of one effect are searched jointly, on the product of their grids
    (with each one's current value), when it has at most ``MAX_PRODUCT_GRID`` points: one axis of a
    surface tilt searched alone takes up part of the other's (a 2 deg tilt about y found as 6 deg
    about x, a local minimum the fit does not leave). Effects, and larger products, one parameter
    after the other. Each set of trial values is one batch.
    """
    kn = objective.predictor.knobs
    K = np.array(K0, dtype=float)
    by_effect: dict[str, list[Parameter]] = {}
    for e, p in params:
        if p.grid:
            by_effect.setdefault(e.name, []).append(p)
    for group in by_effect.values():
        index = [kn.index(p.knob) for p in group]
        axes = [[K[i]] + [g for g in p.grid if p.lower <= g <= p.upper and not np.isclose(g, K[i])]
                for p, i in zip(group, index)]
        joint = int(np.prod([len(a) for a in axes])) <= MAX_PRODUCT_GRID
        for subset in ([list(range(len(group)))] if joint else [[j] for j in range(len(group))]):
            cols = [index[j] for j in subset]
            values = np.array(list(itertools.product(*[axes[j] for j in subset])))
            trial = np.tile(K, (len(values), 1))
            trial[:, cols] = values
            K[cols] = values[int(np.argmin(objective.cost(trial)))]
    return K


Params = list[tuple[CandidateEffect, Parameter]]


@dataclass
class ScaledSpace:
    """The fitted parameters in the fit's scaled units, and the knob vectors they stand for.

    ``u0`` is the start (``K0``'s values, clipped to the bounds ``lo`` .. ``hi``); every knob
    that is not fitted keeps its value in ``K0``.
    """

    params: Params
    index: list[int]  # knob index of each parameter
    K0: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    u0: np.ndarray

    @classmethod
    def of(cls, objective: Objective, K0: np.ndarray, params: Params) -> ScaledSpace:
        """Return the scaled space of ``params`` around the knob vector ``K0``."""
        kn = objective.predictor.knobs
        idx = [kn.index(p.knob) for _, p in params]
        lo = np.array([_to_u(p, max(p.lower, 1e-300) if p.log else p.lower) for _, p in params])
        hi = np.array([_to_u(p, p.upper) for _, p in params])
        u = np.clip(np.array([_to_u(p, K0[i]) for (_, p), i in zip(params, idx)]), lo, hi)
        return cls(params, idx, K0, lo, hi, u)

    @property
    def names(self) -> list[str]:
        """Return the "effect.param" name of each parameter."""
        return [f"{e.name}.{p.name}" for e, p in self.params]

    def knobs(self, U: np.ndarray) -> np.ndarray:
        """Return the knob vectors (len(U), n_knobs) of scaled parameter vectors ``U``."""
        U = np.atleast_2d(U)
        K = np.tile(self.K0, (len(U), 1))
        for j, ((_, p), i) in enumerate(zip(self.params, self.index)):
            K[:, i] = _from_u(p, U[:, j])
        return K


def _jacobian(objective: Objective, space: ScaledSpace, u: np.ndarray, fd_step: float,
              shape: tuple[int, ...]) -> np.ndarray:
    """Central differences at ``u``, the 2P perturbed vectors in one batch: (W, m, P)."""
    P = len(u)
    J = np.zeros(shape + (P,))
    U = np.vstack([u + s * fd_step * e for e in np.eye(P) for s in (1, -1)])
    U = np.clip(U, space.lo - 10 * fd_step, space.hi + 10 * fd_step)
    R, _ = objective.residuals(space.knobs(U))
    for j in range(P):
        J[..., j] = (R[2 * j] - R[2 * j + 1]) / (U[2 * j, j] - U[2 * j + 1, j])
    return J


def _step_solver(P: int) -> Any:
    """Return casadi's qrqp solver of the box-constrained Gauss-Newton step in ``P`` unknowns."""
    import casadi as ca

    x = ca.SX.sym("du", P)
    Hs, gs = ca.SX.sym("H", P, P), ca.SX.sym("g", P)
    return ca.qpsol("gn_step", "qrqp", {"x": x, "f": 0.5 * x.T @ (Hs @ x) + gs.T @ x, "p": ca.vertcat(ca.vec(Hs), gs)},
                    {"print_iter": False, "print_header": False, "error_on_fail": False})


def _damped_step(qp: Any, space: ScaledSpace, H: np.ndarray, g: np.ndarray, lam: float, u: np.ndarray) -> np.ndarray:
    """Solve the Levenberg-Marquardt-damped step within the bounds; raise if the QP fails."""
    # Marquardt's damping, scaled per parameter by its own curvature: an isotropic damping
    # scaled by the largest curvature (a contact stiffness's) would freeze the weakly
    # curved directions (a pressure bias fitted jointly with the contact nuisance).
    dH = np.diag(H)
    Hd = H + lam * np.diag(np.maximum(dH, 1e-9 * max(float(np.max(dH)), 1e-12)))
    sol = qp(x0=np.zeros(len(u)), p=np.concatenate([Hd.ravel(order="F"), g]), lbx=space.lo - u, ubx=space.hi - u)
    if not qp.stats()["success"]:
        raise DiscrepancyError(f"Gauss-Newton step: the QP failed ({qp.stats()['return_status']}) for "
                               f"parameters {space.names} at u = {u.tolist()}: "
                               f"H = {Hd.tolist()}, g = {g.tolist()}, bounds {(space.lo - u).tolist()} .. "
                               f"{(space.hi - u).tolist()}")
    return np.asarray(sol["x"]).ravel()


@dataclass
class _Iterate:
    """Where the Gauss-Newton iteration stopped."""

    u: np.ndarray
    r: np.ndarray
    iterations: int
    history: list[float]
    message: str


def _iterate(objective: Objective, space: ScaledSpace, r: np.ndarray, max_iterations: int, fd_step: float,
             tol: float) -> _Iterate:
    """Run damped Gauss-Newton steps with a batched line search from ``space.u0`` (residuals ``r``)."""
    u, P = space.u0, len(space.params)
    history = [float(np.sum(r ** 2))]
    lam = 1e-3
    qp = None
    it = 0
    message = "converged"
    for it in range(1, max_iterations + 1):
        J = _jacobian(objective, space, u, fd_step, r.shape)
        cost = float(np.sum(r ** 2))
        Jf, rf = J.reshape(-1, P), r.reshape(-1)
        if qp is None:
            qp = _step_solver(P)
        du = _damped_step(qp, space, Jf.T @ Jf, Jf.T @ rf, lam, u)
        # Line search on the step, in one batch: full, half, quarter.
        trial = np.vstack([u + a * du for a in (1.0, 0.5, 0.25)])
        R_trial, _ = objective.residuals(space.knobs(trial))
        costs = np.sum(R_trial ** 2, axis=(1, 2))
        best = int(np.argmin(costs))
        if costs[best] < cost:
            decrease = (cost - costs[best]) / max(cost, 1e-300)
            u, r = trial[best], R_trial[best]
            history.append(float(costs[best]))
            lam = max(lam / 3, 1e-6)
            if decrease < tol:
                break
        else:
            lam *= 10
            history.append(cost)
            if lam > 1e4:
                message = "no decrease along the damped Gauss-Newton step"
                break
    else:
        message = f"stopped after {max_iterations} iterations"
    return _Iterate(u, r, it, history, message)


def _result(objective: Objective, space: ScaledSpace, end: _Iterate, fd_step: float, cost_start: float) -> FitResult:
    """Return the fit at ``end``: cluster-robust CIs and identifiability from the final Jacobian."""
    from scipy.stats import t as student

    u, r = end.u, end.r
    W, P = r.shape[0], len(u)
    J = _jacobian(objective, space, u, fd_step, r.shape)
    cost = float(np.sum(r ** 2))
    Jf = J.reshape(-1, P)
    H = Jf.T @ Jf
    sv = np.linalg.svd(Jf, compute_uv=False)
    Hinv = np.linalg.pinv(H)
    scores = np.einsum("wmp,wm->wp", J, r)  # per-window gradient contributions
    meat = scores.T @ scores
    cov = Hinv @ meat @ Hinv * (W / max(W - P, 1))
    q = float(student.ppf(0.975, max(W - P, 1)))
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    values, ci, knobs_out = {}, {}, {}
    K = space.knobs(u)[0]
    names = space.names
    for j, ((_, p), i) in enumerate(zip(space.params, space.index)):
        values[names[j]] = float(K[i])
        knobs_out[p.knob] = float(K[i])
        ci[names[j]] = [float(_from_u(p, u[j] - q * sd[j])), float(_from_u(p, u[j] + q * sd[j]))]
    dead = [names[j] for j in range(P) if float(H[j, j]) < 1.0]
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(d, d)
    correlated = [(names[a], names[b], float(corr[a, b])) for a in range(P) for b in range(a + 1, P)
                  if abs(corr[a, b]) > 0.95]
    # A parameter that ends on a bound of its admissible range has no interior optimum there: its
    # CI (from the local curvature) means nothing, and the data want a value the effect cannot
    # physically take (the signature of another effect acting on the same channels).
    span = space.hi - space.lo
    at_bound = {names[j]: values[names[j]] for j in range(P)
                if min(u[j] - space.lo[j], space.hi[j] - u[j]) <= 1e-6 * span[j]}
    return FitResult(knobs_out, values, ci, cost, cost_start, end.iterations, W, int(r.size), sv.tolist(), dead,
                     correlated, end.history, end.message, at_bound)


def gauss_newton(objective: Objective, K0: np.ndarray, params: Params, max_iterations: int = 8,
                 fd_step: float = 0.05, tol: float = 1e-3, grid: bool = False) -> FitResult:
    """Fit the parameters ``params`` ((effect, Parameter) pairs) starting from knob vector ``K0``.

    Each step is a box-constrained, Levenberg-damped linear least-squares problem in scaled
    parameters (:class:`ScaledSpace`) with central finite-difference Jacobians, followed by a
    batched line search (full, half, quarter step).

    Parameters
    ----------
    objective : Objective
        The weighted residuals to fit.
    K0 : (n_knobs,) array
        Start, and the values of every knob not fitted.
    params : list of (CandidateEffect, Parameter)
        The parameters fitted.
    max_iterations, fd_step, tol
        Iteration limit, central-difference step in scaled units, and the relative cost decrease
        below which the fit stops.
    grid : bool
        Start from :func:`grid_start` (parameters with a coarse grid: contact stiffness,
        damping, friction), for fits that start far from the data (the first nuisance fit).

    Raises
    ------
    DiscrepancyError
        If the QP of a Gauss-Newton step fails (the message carries H, g and the bounds).
    """
    if grid:
        K0 = grid_start(objective, K0, params)
    space = ScaledSpace.of(objective, K0, params)
    r0, _ = objective.residuals(space.knobs(space.u0))
    end = _iterate(objective, space, r0[0], max_iterations, fd_step, tol)
    return _result(objective, space, end, fd_step, float(np.sum(r0[0] ** 2)))
