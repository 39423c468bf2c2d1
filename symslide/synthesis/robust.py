"""Worst-case robust tuning of k_n, the torque limit and the pressure filter over sampled models.

For each sampled model s (``UncertaintySets.sample``) the sampled closed loop is linearized
about its full-contact equilibrium under the static part of the disturbance (``SampledLoop``);
A_s(k) = A_s + (k - k0) A_k,s is exact at that operating point. The worst-case contact margin of
model s at gain k is

    m_s(k) = min_i [ f*_i(k) - sum_j ||h_ij(k)||_1 w_j - 3 sqrt(sum_l ||g_il(k)||_2^2 sigma_l^2) ] - delta_F

with h the impulse response from the disturbance wrench (bounded variation w about its bias)
to the true normal forces (||.||_1 is the exact peak-to-peak gain), g the one from the
pressure-reading noise (sigma = 10 % of the reading), and f*(k) the equilibrium forces. The
program (an epigraph: the max over models is a constraint, not a non-smooth objective)

    maximize  t - lambda tau_max
    s.t.      t <= m_s(k)                      for every sampled model s
              tau_max >= peak torque demand_s  (saturation inactive in full contact)
              k <= K_stab / gain_margin        (every sampled model stable with that gain margin)
              tau_recover <= tau_max <= tau_physical  (tau_recover: 1.5 (f_d r_d + static moment))

is solved with ipopt on a working set of models (cutting planes: the models that bind), checked
against every model after each solve, re-linearized at the solution, and repeated for each
pressure-filter candidate; the best candidate wins. The scenario-approach bound of Campi and
Garatti (2008) for d decision variables gives the violation level epsilon at confidence
1 - beta for the convex case; the problem is convex in (t, tau_max) but not in k, so the bound is
indicative and the Monte Carlo certificate is the independent check.

References
----------
M. C. Campi, S. Garatti, "The exact feasibility of randomized solutions of uncertain convex
programs", SIAM J. Optim. 19(3), 2008.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from ..errors import RunError
from ..sim.scenario import Scenario, load_scenario
from .closed_loop import THETA, Linearization, LoopParameters, SampledLoop
from .sets import Samples, UncertaintySets

__all__ = ["RobustTuner", "SynthesisError", "scenario_bound", "discarding_bound", "discarding_epsilon",
           "LinearModels"]


class SynthesisError(RunError):
    """The optimization failed; the message carries the problem data."""


def scenario_bound(n_scenarios: int, epsilon: float, n_decision: int) -> float:
    """Campi-Garatti beta: P(violation probability > epsilon) <= beta for S scenarios, d variables."""
    from scipy.stats import binom

    return float(binom.cdf(n_decision - 1, n_scenarios, epsilon))


def discarding_bound(n_scenarios: int, discarded: int, epsilon: float, n_decision: int) -> float:
    """Campi-Garatti (2011) sampling-and-discarding confidence: beta for N scenarios, k of them removed.

    beta = C(k + d - 1, k) sum_{i=0}^{k+d-1} C(N, i) eps^i (1 - eps)^(N - i): with probability at
    least 1 - beta, the solution that satisfies all but k of N sampled constraints (removed by any
    rule that leaves the solution violating them) violates a fresh one with probability at most
    eps. k = 0 is :func:`scenario_bound`.

    Examples
    --------
    >>> round(discarding_bound(1000, 0, 0.02, 3), 12) == round(scenario_bound(1000, 0.02, 3), 12)
    True
    """
    from scipy.special import comb
    from scipy.stats import binom

    k, d = int(discarded), int(n_decision)
    return float(min(1.0, comb(k + d - 1, k, exact=True) * binom.cdf(k + d - 1, n_scenarios, epsilon)))


def discarding_epsilon(n_scenarios: int, discarded: int, beta: float, n_decision: int) -> float:
    """Return the smallest violation level eps with :func:`discarding_bound` <= beta (1.0 if none)."""
    from scipy.optimize import brentq

    def excess(eps: float) -> float:
        return discarding_bound(n_scenarios, discarded, eps, n_decision) - beta

    if excess(1.0 - 1e-12) > 0:
        return 1.0
    return float(brentq(excess, 1e-12, 1.0 - 1e-12, xtol=1e-12))


@dataclass
class LinearModels:
    """The sampled models' linearizations as stacked arrays, reduced to the states that matter."""

    A: np.ndarray  # (S, m, m) at k0
    A_k: np.ndarray
    B_d: np.ndarray  # (S, m, 6)
    B_v: np.ndarray  # (S, m, N) at k0
    B_v_k: np.ndarray  # (S, m, N): B_v(k) = B_v + (k - k0) B_v_k
    b_k: np.ndarray  # (S, m): d(next state)/dk at the operating point
    C_f: np.ndarray  # (S, N, m)
    C_tau: np.ndarray  # (S, 3, m) at k0
    C_tau_k: np.ndarray  # (S, 3, m)
    f0: np.ndarray  # (S, N)
    tau0: np.ndarray  # (S, 3)
    w: np.ndarray  # (S, 6) disturbance half-widths (worst case, l1)
    slide: np.ndarray  # (S, 6) sliding couple, reversing (worst case over a reversal: step response)
    sigma: np.ndarray  # (S, N) pressure-noise standard deviations
    k0: float
    index: np.ndarray  # (S,) index into the samples
    failed: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # samples without full-contact equilibrium
    ar_phi: np.ndarray | None = None  # (6,) coloured disturbance noise d+ = phi d + e
    ar_chol: np.ndarray | None = None  # (6, 6) Cholesky factor of cov(e)

    def _dk(self, k):
        """K - k0 shaped to scale (S, ., .) arrays: k a scalar or one gain per model."""
        dk = np.asarray(k, float) - self.k0
        return dk if dk.ndim == 0 else dk[:, None, None]

    def at(self, k):
        """Return the state matrices at gain ``k`` (first order in the change of gain)."""
        return self.A + self._dk(k) * self.A_k

    def augmented(self, k):
        """(A_aug, X0, C_f, C_tau) at gain k, with the AR(1) disturbance states appended (zero when none)."""
        A = self.at(k)
        B_v = self.B_v + self._dk(k) * self.B_v_k
        C_tau = self.C_tau + self._dk(k) * self.C_tau_k
        S, m, _ = A.shape
        n_v = self.B_v.shape[2]
        # Only the AR axes that are driven (an axis with no innovation stays at zero: no state).
        live = (np.flatnonzero(np.any(self.ar_chol != 0, axis=1)) if self.ar_phi is not None
                else np.zeros(0, int))
        n_a = len(live)
        A_aug = np.zeros((S, m + n_a, m + n_a))
        A_aug[:, :m, :m], A_aug[:, :m, m:] = A, self.B_d[:, :, live]
        X0 = np.zeros((S, m + n_a, 6 + n_v + 6))
        X0[:, :m, :6], X0[:, :m, 6:6 + n_v] = self.B_d, B_v
        if n_a:
            A_aug[:, m:, m:] = np.diag(self.ar_phi[live])
            X0[:, m:, 6 + n_v:] = self.ar_chol[live]
        pad = lambda C: np.concatenate([C, np.zeros(C.shape[:2] + (n_a,))], axis=2)  # noqa: E731
        return A_aug, X0, pad(self.C_f), pad(C_tau)


def _keep(lin: Linearization) -> np.ndarray:
    """States that are neither structurally dead (zero rows) nor unobserved inputs (zero columns)."""
    A = np.abs(lin.A) + np.abs(lin.A_k)
    return np.flatnonzero((A.sum(axis=1) > 0) & (A.sum(axis=0) > 0))


def stack(lins: list[Linearization], index, k0, w, slide, sigma, failed=(), ar_phi=None, ar_cov=None) -> LinearModels:
    keep = np.unique(np.concatenate([_keep(lin) for lin in lins]))
    sub = lambda M: M[np.ix_(keep, keep)]  # noqa: E731
    b_k = [lin.b_k for lin in lins]
    return LinearModels(
        A=np.stack([sub(lin.A) for lin in lins]), A_k=np.stack([sub(lin.A_k) for lin in lins]),
        B_d=np.stack([lin.B_d[keep] for lin in lins]), B_v=np.stack([lin.B_v[keep] for lin in lins]),
        B_v_k=np.stack([lin.B_v_k[keep] for lin in lins]), C_tau_k=np.stack([lin.C_tau_k[:, keep] for lin in lins]),
        b_k=np.stack([b[keep] for b in b_k]), C_f=np.stack([lin.C_f[:, keep] for lin in lins]),
        C_tau=np.stack([lin.C_tau[:, keep] for lin in lins]), f0=np.stack([lin.f_n for lin in lins]),
        tau0=np.stack([lin.tau for lin in lins]), w=np.asarray(w, float), slide=np.asarray(slide, float),
        sigma=np.asarray(sigma, float),
        k0=float(k0), index=np.asarray(index), failed=np.asarray(failed, int), ar_phi=ar_phi,
        ar_chol=None if ar_cov is None else np.linalg.cholesky(ar_cov + 1e-15 * np.eye(6)))


def concat(models: list[LinearModels]) -> LinearModels:
    """Models of several structures (pressure delays) on one state size (zero-padded, block-diagonal safe)."""
    m = max(M.A.shape[1] for M in models)

    def pad(M, axes):
        width = [(0, 0)] * M.ndim
        for ax in axes:
            width[ax] = (0, m - M.shape[ax])
        return np.pad(M, width)

    cat = lambda key, axes: np.concatenate([pad(getattr(M, key), axes) for M in models])  # noqa: E731
    return LinearModels(
        A=cat("A", (1, 2)), A_k=cat("A_k", (1, 2)), B_d=cat("B_d", (1,)), B_v=cat("B_v", (1,)), b_k=cat("b_k", (1,)),
        B_v_k=cat("B_v_k", (1,)), C_tau_k=cat("C_tau_k", (2,)),
        C_f=cat("C_f", (2,)), C_tau=cat("C_tau", (2,)), f0=np.concatenate([M.f0 for M in models]),
        tau0=np.concatenate([M.tau0 for M in models]), w=np.concatenate([M.w for M in models]),
        slide=np.concatenate([M.slide for M in models]),
        sigma=np.concatenate([M.sigma for M in models]), k0=models[0].k0,
        index=np.concatenate([M.index for M in models]), failed=np.concatenate([M.failed for M in models]),
        ar_phi=models[0].ar_phi, ar_chol=models[0].ar_chol)


# --- evaluation (numpy, every model at once) ---------------------------------------------------
def stationary_covariance(A: np.ndarray, Q: np.ndarray, max_doublings: int = 40, tol: float = 1e-9) -> np.ndarray:
    """P = sum_j A^j Q A^jT for every model (batched Smith doubling: 2^i terms after i steps).

    Exact to round-off where the spectral radius is below 1 (the sum converges; it stops once
    max |A^(2^i)| < tol, whose square bounds the relative size of what is left); models where it
    does not converge get an infinite covariance. Finished models leave the batch, so each
    doubling costs only the models still converging.
    """
    out = np.full(Q.shape, np.inf)
    live = np.arange(len(A))
    P, Ak = Q.copy(), A.copy()
    for _ in range(max_doublings):
        if not len(live):
            break
        P += Ak @ P @ Ak.transpose(0, 2, 1)
        Ak = Ak @ Ak
        size = np.abs(Ak).max(axis=(1, 2))
        done = size < tol
        gone = done | ~(size < 1e100)  # growing powers (or NaN): the sum does not converge
        if gone.any():
            out[live[done]] = P[done]
            live, P, Ak = live[~gone], P[~gone], Ak[~gone]
    return out


def impulse_responses(A: np.ndarray, X: np.ndarray, C: np.ndarray, samples: int) -> np.ndarray:
    """Y[s, t] = C_s A_s^t X_s for t < ``samples``, every model at once.

    Blocked so that the work is a few large products instead of one small one per sample:
    Z_j = C A^j for j < J and W_i = A^(J i) X, then C A^(J i + j) X = Z_j W_i in one product
    (J about sqrt(samples)).
    """
    S, _, _ = A.shape
    J = max(1, int(round(np.sqrt(samples))))
    blocks = -(-samples // J)
    Z = [C]
    for _ in range(J - 1):
        Z.append(Z[-1] @ A)
    A_J = np.linalg.matrix_power(A, J)
    W = [X]
    for _ in range(blocks - 1):
        W.append(A_J @ W[-1])
    ny, c = C.shape[1], X.shape[2]
    Y = np.concatenate(Z, axis=1) @ np.concatenate(W, axis=2)  # (S, J ny, blocks c)
    Y = Y.reshape(S, J, ny, blocks, c).transpose(0, 3, 1, 2, 4).reshape(S, blocks * J, ny, c)
    return Y[:, :samples]


def margins(L: LinearModels, k, horizon: int, delta_F: float, budget: bool = False) -> dict:
    """Return the worst-case normal-force margin and peak torque demand of every model at gain k.

    k is a scalar, or one gain per model: a grid of gains is evaluated in one call on repeated
    models.

    Lower bound of each wheel's force: equilibrium, minus the l1 gain (over ``horizon`` samples)
    times the bounded part of the disturbance, minus the worst reversal of the sliding couple
    (step response over ``horizon``, from the exact steady state), minus 3 sigma of the
    stationary response to the pressure noise and the coloured disturbance noise (exact infinite
    horizon: a discrete Lyapunov sum, since the axial force loop's integral mode decays over
    seconds). ``budget``: also return where each wheel's bound goes, with the pressure noise's share
    (one more covariance).
    """
    A = L.at(k)
    S, m, _ = A.shape
    eye = np.eye(m)
    x_static = np.linalg.solve(eye - A, L._dk(k) * L.b_k[..., None])[..., 0]
    C_tau_k = L.C_tau + L._dk(k) * L.C_tau_k
    f_star = L.f0 + np.einsum("sim,sm->si", L.C_f, x_static)
    tau_star = L.tau0 + np.einsum("sim,sm->si", C_tau_k, x_static)
    A_aug, X, C_f, C_tau = L.augmented(k)
    nf = C_f.shape[1]
    C_y = np.concatenate([C_f, C_tau], axis=1)  # wheel forces, then torques
    # Noise: stationary covariance of the augmented state driven by the pressure noise (sigma per
    # reading) and the AR(1) innovations (unit, through their Cholesky factor).
    weight = np.concatenate([np.zeros((S, 6)), L.sigma ** 2, np.ones((S, 6))], axis=1)
    pressure_only = np.concatenate([np.zeros((S, 6)), L.sigma ** 2, np.zeros((S, 6))], axis=1)
    var = {}
    for name, wgt in (("all", weight), ("pressure", pressure_only))[:2 if budget else 1]:
        P = stationary_covariance(A_aug, X @ (wgt[:, :, None] * X.transpose(0, 2, 1)))
        var[name] = np.einsum("sin,snm,sim->si", C_y, P, C_y)
    var_f, var_t = var["all"][:, :nf], var["all"][:, nf:]
    # Bounded disturbance (l1 over the horizon) and the sliding couple's step response: only the
    # disturbance columns that are used are propagated; one sample past the horizon for its tail.
    boxed = np.flatnonzero(np.any(L.w != 0, axis=0))
    cols = np.unique(np.concatenate([boxed, [3, 4]])).astype(int)
    sl = np.searchsorted(cols, [3, 4])
    Y = impulse_responses(A_aug, X[:, :, cols], C_y, horizon + 1)  # (S, horizon + 1, nf + 3, cols)
    tail = np.abs(Y[:, horizon, :nf]).max(axis=(1, 2))  # size of the responses past the horizon
    Y = Y[:, :horizon]
    l1 = np.abs(Y).sum(axis=1)
    # Steady state of a unit step of the couple, exact: C (I - A)^-1 B (the AR rows are not driven).
    x_inf = np.linalg.solve(eye - A, L.B_d[:, :, 3:5])
    inf = np.concatenate([L.C_f @ x_inf, C_tau_k @ x_inf], axis=1)
    # A reversal from -M u to +M u (u the unit direction in the x_B-y_B plane, normal to the
    # slide): the response 2 M s(t) - M s(inf); the worst u: the 2-norm; and the steady state after it.
    step = np.cumsum(Y[..., sl], axis=1)
    rev = np.sqrt(((2 * step - inf[:, None]) ** 2).sum(axis=-1)).max(axis=1)
    rev = np.maximum(rev, np.linalg.norm(inf, axis=-1))
    w_used = L.w[:, cols]
    M = L.slide[:, 3:5].max(axis=1)[:, None]
    box = np.einsum("sij,sj->si", l1, w_used)
    noise = 3 * np.sqrt(var_f)
    slide = rev[:, :nf] * M
    f_low = f_star - box[:, :nf] - slide - noise
    tau_peak = np.abs(tau_star) + box[:, nf:] + rev[:, nf:] * M + 3 * np.sqrt(var_t)
    # Where each wheel's bound goes (N): f_low = f_star - box - slide - noise; the noise term is
    # 3 sigma of pressure and wrench noise together (pressure alone: noise_pressure).
    out = {"margin": f_low.min(axis=1) - delta_F, "f_low": f_low, "f_star": f_star, "tau_peak": tau_peak,
           "tail": tail}
    if budget:
        out["budget"] = {"f_star": f_star, "box": box[:, :nf], "slide_reversal": slide, "noise": noise,
                         "noise_pressure": 3 * np.sqrt(var["pressure"][:, :nf])}
    return out


def stable_gain(L: LinearModels, k_hi: float = 2.0, iterations: int = 30, hint: float | None = None) -> float:
    """Return the largest K with every model stable (spectral radius < 1) for k in (0, K].

    A scan of all models, then bisection on the models that go unstable first.

    ``hint`` (the answer on a nearby linearization) replaces the scan by two checks of all models,
    stable at hint / 1.1 and not all stable at 1.1 hint, when both hold; otherwise the scan runs.
    """
    def rho(M, k):
        return np.max(np.abs(np.linalg.eigvals(M.at(k))), axis=1)

    if hint is not None and 0 < hint < k_hi:
        lo, hi = hint / 1.1, min(hint * 1.1, k_hi)
        if np.all(rho(L, lo) < 1.0):
            unstable = np.flatnonzero(rho(L, hi) >= 1.0)
            if unstable.size:
                return _bisect_stable(subset(L, unstable), lo, hi, iterations, rho)
    grid = np.geomspace(1e-3, k_hi, 10)
    first = np.full(len(L.A), len(grid))  # index of the first unstable grid point, per model
    for j, k in enumerate(grid):
        live = first == len(grid)
        if not live.any():
            break
        bad = rho(subset(L, np.flatnonzero(live)), k) >= 1.0
        first[np.flatnonzero(live)[bad]] = j
    j = int(first.min())
    if j == len(grid):
        return float(k_hi)
    if j == 0:
        return 0.0
    # The answer lies in (grid[j-1], grid[j]); only models unstable by grid[j] can decide it.
    return _bisect_stable(subset(L, np.flatnonzero(first == j)), grid[j - 1], grid[j], iterations, rho)


def stabilizable(L: LinearModels, k_min: float = 1e-3) -> tuple[LinearModels, np.ndarray]:
    """Split off the models that no gain from `k_min` on makes stable (spectral radius >= 1 there).

    Returns the rest, with those models' sample indices added to ``failed`` (no margin at all, like
    a model without a full-contact equilibrium), and the indices themselves. Stiff contact in the
    stress set has such models: the sampled loop is unstable at every k_n (its tilt mode, not the
    normal-force gain, decides), and without this split the admissible gain range would be empty.
    """
    rho = np.max(np.abs(np.linalg.eigvals(L.at(k_min))), axis=1)
    bad = rho >= 1.0
    if not bad.any():
        return L, np.zeros(0, int)
    if bad.all():
        raise SynthesisError(f"no sampled model is stable at k_n = {k_min:g}: spectral radii "
                             f"{np.round(np.sort(rho)[:5], 4).tolist()} ... (models {L.index[:5].tolist()} ...)")
    kept = subset(L, np.flatnonzero(~bad))
    lost = L.index[bad]
    return replace(kept, failed=np.concatenate([np.asarray(L.failed, int), lost])), lost


def _bisect_stable(M: LinearModels, lo: float, hi: float, iterations: int, rho) -> float:
    for _ in range(iterations):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if np.all(rho(M, mid) < 1.0) else (lo, mid)
        if hi / lo < 1 + 1e-4:
            break
    return float(lo)


# --- the program (casadi + ipopt, on a working set) -----------------------------------------
def subset(L: LinearModels, rows) -> LinearModels:
    rows = np.asarray(rows, int)
    pick = lambda M: M[rows]  # noqa: E731
    return replace(L, A=pick(L.A), A_k=pick(L.A_k), B_d=pick(L.B_d), B_v=pick(L.B_v), b_k=pick(L.b_k),
                   B_v_k=pick(L.B_v_k), C_tau_k=pick(L.C_tau_k),
                   C_f=pick(L.C_f), C_tau=pick(L.C_tau), f0=pick(L.f0), tau0=pick(L.tau0), w=pick(L.w),
                   slide=pick(L.slide),
                   sigma=pick(L.sigma), index=pick(L.index))


def solve_working_set(L: LinearModels, working: list[int], k_bounds, tau_bounds, horizon: int, delta_F: float,
                      tau_weight: float = 1e-3, k_start: float | None = None, grid: int = 41) -> dict:
    """Max t - w tau_max s.t. t <= margins, tau_max >= torque demand, over the models in ``working``.

    Each model's wheel-force lower bounds and torque demands enter as cubic B-splines in k_n
    through exact evaluations on a grid of the admissible interval (casadi interpolants, so ipopt
    sees smooth constraints with exact derivatives of the interpolant).
    """
    span = k_bounds[1] - k_bounds[0]
    ks = np.linspace(k_bounds[0] - 0.01 * span, k_bounds[1] + 0.01 * span, grid)  # B-splines are 0 outside
    # Every (k, model) pair at once: the models repeated once per grid point.
    rep = subset(L, np.tile(np.asarray(working, int), len(ks)))
    ev = margins(rep, np.repeat(ks, len(working)), horizon, delta_F)
    f_low = ev["f_low"].reshape(len(ks), len(working), -1)  # (grid, |W|, N)
    tau_peak = ev["tau_peak"].reshape(len(ks), len(working), -1)  # (grid, |W|, 3)
    k, tau, t = ca.MX.sym("k"), ca.MX.sym("tau_max"), ca.MX.sym("t")
    g = []
    for j in range(len(working)):
        for i in range(f_low.shape[2]):
            fn = ca.interpolant(f"f{j}_{i}", "bspline", [ks], f_low[:, j, i])
            g.append(t - (fn(k) - delta_F))
        for a in range(3):
            fn = ca.interpolant(f"tau{j}_{a}", "bspline", [ks], tau_peak[:, j, a])
            g.append(fn(k) - tau)
    nlp = {"x": ca.vertcat(k, tau, t), "f": -(t - tau_weight * tau), "g": ca.vertcat(*g)}
    verbose = bool(os.environ.get("SYMSLIDE_IPOPT_VERBOSE"))
    solver = ca.nlpsol("synthesis", "ipopt", nlp, {"ipopt.print_level": 5 if verbose else 0, "print_time": False,
                                                  "ipopt.sb": "yes", "ipopt.tol": 1e-9, "ipopt.max_iter": 300})
    k0 = float(np.clip(k_start if k_start is not None else np.mean(k_bounds), *k_bounds))
    x0 = [k0, tau_bounds[1], float(f_low.min()) - delta_F]
    sol = solver(x0=x0, lbx=[k_bounds[0], tau_bounds[0], -np.inf], ubx=[k_bounds[1], tau_bounds[1], np.inf],
                 lbg=-np.inf, ubg=0.0)
    stats = solver.stats()
    if not stats["success"]:
        raise SynthesisError(
            f"ipopt: {stats['return_status']} on the working set {working} (k in {k_bounds}, tau_max in "
            f"{tau_bounds}, start {x0}); models' equilibrium forces {L.f0[working].round(3).tolist()}, "
            f"disturbance half-widths {L.w[working].round(3).tolist()}; lowest force bound on the grid "
            f"{f_low.min():.4f} N, highest torque demand {tau_peak.max():.4f} N m")
    x = np.asarray(sol["x"]).ravel()
    return {"k_n": float(x[0]), "tau_max": float(x[1]), "t": float(x[2]), "status": stats["return_status"],
            "iterations": int(stats["iter_count"])}


@dataclass
class RobustTuner:
    """Worst-case robust synthesis of (k_n, tau_max, pressure filter), estimator-style.

    Parameters
    ----------
    sets : UncertaintySets
    scenario : str or Scenario
        Structure of the loop (geometry, vehicle, gains other than k_n and tau_max, rates).
    n_scenarios : int
        Sampled models (>= 1000 for the benchmark).
    epsilon : float
        Violation level reported with the scenario bound.
    filters : tuple of float
        Pressure-filter time constants to choose from, s (0: none).
    gain_margin : float
        Every sampled model must stay stable for k_n up to gain_margin times the chosen gain
        (default 2, the classical 6 dB: the loop is linearized in the sticking state at v = 0,
        where the regularized friction damps the tip's tangential motion; while sliding that
        damping is gone and the nonlinear loop rocks itself off at a lower gain).
    tau_physical : float
        The platform's torque limit, N m (upper bound of tau_max).
    horizon : int
        Samples of the impulse responses (the tail past it is reported).
    seed : int
    infeasible : {"median", "worst"}
        When no admissible gain holds every sampled model (worst-case margin < 0): maximize the
        median model's worst-case margin ("median", default) or keep the worst case ("worst").
    mu_hat : float
        The law's friction-couple feedforward (0: the paper's law); the couple in the margins is
        what it leaves (:meth:`UncertaintySets.disturbance`), and the sampled loop linearizes the
        law with it (about v = 0, where v_hat is linear: a damping of h mu_hat f_d / eps on v).
    law : dict
        Further :class:`~symslide.control.gains.Gains` of the extended law in the sampled loop
        (``k_rate``, ``hysteresis``, ``k_n_recovery``, ``slide_speed_eps``; empty: the paper's).
    confidence_beta : float
        The confidence parameter of the sampling-and-discarding statement in :meth:`to_dict`.

    Attributes (after ``fit``)
    --------------------------
    k_n_, tau_max_, pressure_filter_, worst_case_margin_, stability_margin_, results_, seconds_
    """

    sets: UncertaintySets = field(default_factory=UncertaintySets.identified)
    scenario: str | Scenario = "paper-3wheel"
    n_scenarios: int = 1000
    epsilon: float = 0.02
    filters: tuple = (0.0, 0.02)
    gain_margin: float = 2.0
    tau_physical: float = 5.0
    horizon: int = 300
    seed: int = 0
    sequential_passes: int = 4  # at most; stops once the answer moves < 1 %
    max_cuts: int = 12
    infeasible: str = "median"  # what decides when no gain holds every model: "median" model or "worst" case
    progress: bool = False
    mu_hat: float = 0.0
    law: dict = field(default_factory=dict)
    confidence_beta: float = 1e-3

    def _log(self, msg):
        if self.progress:
            print(msg, flush=True)

    def base(self) -> LoopParameters:
        """Return the loop parameters of the tuner's scenario."""
        sc = load_scenario(self.scenario) if isinstance(self.scenario, str) else self.scenario
        base = LoopParameters.from_scenario(sc)
        if self.mu_hat == 0.0 and not self.law:
            return base
        return replace(base, gains=replace(base.gains, mu_hat=self.mu_hat, **self.law))

    def linear_models(self, samples: Samples, pressure_filter: float, k0: float,
                      loops: dict | None = None) -> LinearModels:
        """Linearize every sampled model (grouped by pressure delay) at gain k0."""
        base = self.base()
        dist = self.sets.disturbance(samples, base.geometry, mu_hat=self.mu_hat)
        bias, w = dist.bias, dist.half_width
        loops = {} if loops is None else loops
        parts = []
        for delay in np.unique(samples.pressure_delay_steps):
            idx = np.flatnonzero(samples.pressure_delay_steps == delay)
            key = (pressure_filter, int(delay))
            if key not in loops:
                loops[key] = SampledLoop(replace(base, pressure_filter=pressure_filter,
                                                 pressure_delay_steps=int(delay)))
            th = samples.theta[idx].copy()
            th[:, THETA.index("pressure_filter")] = pressure_filter if pressure_filter > 0 else 1.0
            lins = loops[key].linearize(th, d=bias[idx], k_n=k0, strict=False)
            ok = [j for j, lin in enumerate(lins) if lin is not None]
            failed = [int(idx[j]) for j, lin in enumerate(lins) if lin is None]
            sigma = self.sets.pressure_noise * np.stack([lins[j].f_n for j in ok])
            parts.append(stack([lins[j] for j in ok], idx[ok], k0, w[idx[ok]], dist.slide[idx[ok]], sigma, failed,
                               dist.ar_phi,
                               dist.ar_innovation_cov))
        return concat(parts)

    def fit(self) -> "RobustTuner":
        """Tune every pressure-filter candidate and keep the best; return self."""
        t0 = time.perf_counter()
        base = self.base()
        delta_F = base.gains.delta_F
        samples = self.sets.sample(self.n_scenarios, base, seed=self.seed)
        tau_recover = self._recovery_torque(samples, base)
        self.samples_ = samples
        self.results_: dict[float, dict[str, Any]] = {}
        loops: dict[tuple[float, int], SampledLoop] = {}
        # One pass for every filter candidate, then the sequential passes for the best one only: a
        # candidate behind after its first pass is reported as it stands (``passes``: 1).
        state = {}
        for tf in self.filters:
            self._log(f"pressure filter {tf:g} s: linearizing {len(samples)} models")
            L = self.linear_models(samples, tf, 0.02, loops)
            if L.failed.size:
                self._log(f"  {L.failed.size} models lose full contact under the static disturbance alone")
            state[tf] = self._passes(L, samples, tf, 0.02, loops, tau_recover, delta_F, passes=1,
                                     relinearize_last=len(self.filters) == 1)
        best_tf = max(state, key=lambda tf: self._score(self.results_[tf]))
        st = state[best_tf]
        if self.sequential_passes > 1 and st["moved"]:
            L = st["L"] if len(self.filters) == 1 else self.linear_models(samples, best_tf, st["k0"], loops)
            L, _ = stabilizable(L)
            self._passes(L, samples, best_tf, st["k0"], loops, tau_recover, delta_F,
                         passes=self.sequential_passes - 1, K=stable_gain(L, hint=st["K"]),
                         infeasible_at=st["infeasible_at"], done=1)
        best = max(self.results_.values(), key=self._score)
        self.best_ = best
        self.k_n_, self.tau_max_, self.pressure_filter_ = best["k_n"], best["tau_max"], best["pressure_filter"]
        self.worst_case_margin_, self.stability_margin_ = best["worst_case_margin"], best["stability_margin"]
        self.beta_ = scenario_bound(self.n_scenarios, self.epsilon, 3)
        self.seconds_ = time.perf_counter() - t0
        return self

    def _score(self, r: dict) -> tuple:
        """Rank a candidate: the worst case decides; where no candidate holds it, the median model's worst case."""
        if r["worst_case_margin"] >= 0 or self.infeasible != "median":
            return (1, round(r["worst_case_margin"], 9), -r["pressure_filter"])
        return (0, round(r["median_margin"], 9), -r["pressure_filter"])

    def _passes(self, L: LinearModels, samples: Samples, tf: float, k0: float, loops: dict, tau_recover: float,
                delta_F: float, passes: int, K: float | None = None, infeasible_at: dict | None = None,
                done: int = 0, relinearize_last: bool = True) -> dict:
        """Optimize on the loop linearized at k0, re-linearize at the answer, until it stays put.

        Or until ``passes`` run out; the candidate's result is recorded in ``results_[tf]``.

        ``relinearize_last=False``: after the last pass the result is evaluated on the loop
        linearized at the pass's start (first order in the gain's change; ``linearized_at`` says
        where), for candidates that are compared before the best is refined.
        """
        moved = True
        L, _ = stabilizable(L)
        if K is None:
            K = stable_gain(L)
        for p in range(passes):
            if infeasible_at is None:
                res = self._cutting_planes(L, K / self.gain_margin, (tau_recover, self.tau_physical), delta_F, k0)
                if res["t"] < 0 and self.infeasible == "median":
                    infeasible_at = res  # later passes refine the median design only
            if infeasible_at is not None:
                res = self._median_design(L, K / self.gain_margin, (tau_recover, self.tau_physical), delta_F,
                                          infeasible_at)
            moved = abs(res["k_n"] - k0) > 0.01 * k0
            k0 = res["k_n"]
            if not moved:
                break
            if p < passes - 1 or relinearize_last:  # the final margins at the answer's own linearization
                L, _ = stabilizable(self.linear_models(samples, tf, k0, loops))
                K = stable_gain(L, hint=K)
        final = margins(L, k0, self.horizon, delta_F, budget=True)
        worst = int(np.argmin(final["margin"]))
        lost = L.failed.size > 0  # a model without full-contact equilibrium has no margin at all
        res.update(budget=self._budget(L, final, k0, K, delta_F, worst),
                   median_margin=float(np.median(final["margin"])), objective=res.get("objective", "worst case"))
        res.update(pressure_filter=tf, stable_gain=K, stability_margin=K / k0,
                   worst_case_margin=float(final["margin"].min()) if not lost else -delta_F,
                   models_without_full_contact=int(L.failed.size),
                   worst_model=int(L.index[worst]) if not lost else int(L.failed[0]),
                   tau_demand=float(final["tau_peak"].max()),
                   spectral_radius_max=float(np.max(np.abs(np.linalg.eigvals(L.at(k0))))),
                   horizon_tail=float(final["tail"].max()), linear_models=L, final=final, passes=done + p + 1,
                   linearized_at=L.k0)
        self.results_[tf] = res
        self._log(f"  k_n {k0:.4f}, tau_max {res['tau_max']:.3f}, worst margin {res['worst_case_margin']:.3f} N, "
                  f"stable up to {K:.4f}")
        return {"L": L, "k0": k0, "K": K, "infeasible_at": infeasible_at, "moved": moved}

    def _median_design(self, L: LinearModels, k_max: float, tau_bounds, delta_F: float, worst_case: dict,
                       grid: int = 8, sample: int = 150) -> dict:
        """Return the gain when no admissible gain holds every model.

        The one that maximizes the median model's worst-case margin (on up to ``sample`` models,
        a fixed subset), tau_max covering every model's torque demand there. The worst-case
        optimum is kept in the result for the report.

        Where the worst case is negative it is decided by models that no gain in the range holds
        (the margin budget shows why); maximizing it then tunes for a lost cause, at a gain that
        holds contact worse under sliding (in the simulator, on the same four sampled runs, the
        worst-case k_n = 0.009 tipped in three, k_n = 0.037 in one). The median keeps the design
        about the models the gains can change, and the worst case is still reported as it is.
        """
        rng = np.random.default_rng(self.seed)
        rows = np.sort(rng.choice(len(L.A), min(sample, len(L.A)), replace=False))
        W = subset(L, rows)
        k_lo = min(1e-3, k_max / 2)

        def medians(ks):
            rep = subset(W, np.tile(np.arange(len(rows)), len(ks)))
            m = margins(rep, np.repeat(ks, len(rows)), self.horizon, delta_F)["margin"].reshape(len(ks), -1)
            return np.median(m, axis=1)

        ks = np.geomspace(k_lo, k_max, grid)
        med = medians(ks)
        j = int(np.argmax(med))
        fine = np.linspace(ks[max(j - 1, 0)], ks[min(j + 1, grid - 1)], 7)[1:-1]
        med_fine = medians(fine)
        k = float(fine[int(np.argmax(med_fine))])
        check = margins(L, k, self.horizon, delta_F)
        tau = float(np.clip(check["tau_peak"].max(), *tau_bounds))
        return {"k_n": k, "tau_max": tau, "t": float(check["margin"].min()), "status": "median design",
                "iterations": 2, "objective": "median model (worst case infeasible)",
                "worst_case_design": {k2: worst_case[k2] for k2 in ("k_n", "tau_max", "t")},
                "working_set": worst_case.get("working_set", []), "cuts": worst_case.get("cuts", 0),
                "interpolation_gap": worst_case.get("interpolation_gap", 0.0)}

    def _budget(self, L: LinearModels, final: dict, k: float, K: float, delta_F: float, worst: int) -> dict:
        """Where the worst model's margin goes, at the chosen gain and at the ends of the admissible range.

        For the lowest wheel of the worst model: its equilibrium force (nominal share of the push
        and what the static bias moves), minus the worst-case box, the friction reversal and
        3 sigma of the noise, minus delta_F. The same budget at the smallest and the largest
        admissible gain shows how much any gain in the range could change it. Also the share of
        sampled models whose worst case holds (margin >= 0) at the chosen gain.
        """
        def at(fin, s):
            i = int(np.argmin(fin["f_low"][s]))
            return {"wheel": i + 1, **{key: float(v[s, i]) for key, v in fin["budget"].items()},
                    "delta_F": float(delta_F), "margin": float(fin["f_low"][s, i] - delta_F)}

        W = subset(L, [worst])
        ends = {}
        for name, kk in (("k_low", min(1e-3, k)), ("k_high", K / self.gain_margin)):
            ends[name] = {"k_n": float(kk), **at(margins(W, kk, self.horizon, delta_F, budget=True), 0)}
        return {"model": int(L.index[worst]), "at_k_n": {"k_n": float(k), **at(final, worst)}, **ends,
                "models_holding": float(np.mean(final["margin"] >= 0.0))}

    def _recovery_torque(self, samples: Samples, base: LoopParameters) -> float:
        """Return the least tau_max: 1.5 times the largest moment recovery has to hold, capped at tau_physical.

        In tip-over the whole push reacts on the loaded wheels, a moment up to f_d r_d about the
        tip axis (r_d the wheel distance), on top of the static disturbance moment (bias and
        box). A smaller limit lets that moment spin the vehicle up until the other wheels hit
        and bounce off.
        """
        dist = self.sets.disturbance(samples, base.geometry, mu_hat=self.mu_hat)
        moment = (np.abs(dist.bias[:, 3:5]) + dist.half_width[:, 3:5]).max(axis=1)
        r_d = float(np.linalg.norm(base.geometry.contact_points[:, :2], axis=1).max())
        return float(min(1.5 * (moment + samples.column("push_force") * r_d).max(), self.tau_physical))

    def _cutting_planes(self, L: LinearModels, k_max: float, tau_bounds, delta_F: float, k_start: float) -> dict:
        k_lo = min(1e-3, k_max / 2)
        k_try = float(np.clip(k_start, k_lo, k_max))
        first = margins(L, k_try, self.horizon, delta_F)
        working = list(np.argsort(first["margin"])[:3]) + list(np.argsort(-first["tau_peak"].max(axis=1))[:2])
        working = sorted(set(int(i) for i in working))
        for cut in range(self.max_cuts):
            res = solve_working_set(L, working, (k_lo, k_max), tau_bounds, self.horizon, delta_F, k_start=k_try)
            check = margins(L, res["k_n"], self.horizon, delta_F)
            viol_m = np.flatnonzero(check["margin"] < res["t"] - 1e-6)
            viol_t = np.flatnonzero(check["tau_peak"].max(axis=1) > res["tau_max"] + 1e-6)
            new = sorted((set(viol_m[np.argsort(check["margin"][viol_m])[:3]].tolist())
                          | set(viol_t[:2].tolist())) - set(working))
            self._log(f"  cut {cut}: k_n {res['k_n']:.4f} t {res['t']:.4f} on {len(working)} models; "
                      f"{len(viol_m) + len(viol_t)} violated")
            if not new:  # what is left is the B-spline's interpolation error on the working set
                res.update(working_set=working, cuts=cut + 1,
                           interpolation_gap=float(max(0.0, res["t"] - check["margin"].min())))
                return res
            working += new
            k_try = res["k_n"]
        raise SynthesisError(f"cutting planes did not close in {self.max_cuts} rounds (working set {working})")

    # --- results ------------------------------------------------------------------------------
    def discarded(self) -> dict:
        """Return the scenario statement with the models that do not hold discarded (Campi-Garatti 2011).

        k = the sampled models whose worst-case margin is negative at the chosen gains (plus those
        without a full-contact equilibrium); eps at confidence 1 - ``confidence_beta`` and the
        beta of the tuner's ``epsilon``, d = 3 decision variables (k_n, tau_max, t). Indicative:
        the program is convex in (t, tau_max), not in k_n.
        """
        b = self.best_
        k = int(np.sum(b["final"]["margin"] < 0.0)) + int(b["linear_models"].failed.size)
        N, d = self.n_scenarios, 3
        return {"k": k, "N": N, "decision_variables": d, "beta": self.confidence_beta,
                "epsilon": discarding_epsilon(N, k, self.confidence_beta, d),
                "beta_at_epsilon": {"epsilon": self.epsilon, "beta": discarding_bound(N, k, self.epsilon, d)},
                "bound": "Campi & Garatti 2011, sampling and discarding: beta = C(k+d-1, k) "
                         "sum_{i<k+d} C(N, i) eps^i (1 - eps)^(N - i)"}

    def to_dict(self) -> dict:
        """Return the tuning's result as plain data (the JSON of ``symslide tune``)."""
        b = self.best_
        return {
            "k_n": self.k_n_, "tau_max": self.tau_max_, "pressure_filter": self.pressure_filter_,
            "worst_case_margin": self.worst_case_margin_, "stability_margin": self.stability_margin_,
            "stable_gain": b["stable_gain"], "gain_margin_required": self.gain_margin,
            "spectral_radius_max": b["spectral_radius_max"], "scenarios": self.n_scenarios,
            "epsilon": self.epsilon, "beta": self.beta_, "decision_variables": 3, "seconds": self.seconds_,
            "horizon": self.horizon, "horizon_tail": b["horizon_tail"], "worst_model": b["worst_model"],
            "tau_demand": b["tau_demand"], "working_set": [int(i) for i in b["working_set"]],
            "margin_budget": b["budget"], "models_holding": b["budget"]["models_holding"],
            "median_margin": b["median_margin"], "objective": b["objective"],
            "law": {"mu_hat": self.mu_hat, **self.law,
                    "name": "extended" if self.mu_hat > 0 or any(self.law.values()) else "paper"},
            "models_holding_count": int(np.sum(b["final"]["margin"] >= 0.0)),
            "discarded": self.discarded(),
            "worst_case_design": b.get("worst_case_design"),
            "candidates": {f"{tf:g}": {k: v for k, v in r.items()
                                       if k not in ("linear_models", "final", "working_set", "budget")}
                           for tf, r in self.results_.items()},
        }
