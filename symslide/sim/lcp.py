"""Linear complementarity problems: Lemke's method with lexicographic pivoting, and an osqp route.

Find z with w = M z + q, z >= 0, w >= 0 and z^T w = 0. Contact time stepping poses one per step.

References
----------
C. E. Lemke, "Bimatrix equilibrium points and mathematical programming", Management Science
11 (1965). R. W. Cottle, J.-S. Pang, R. E. Stone, "The Linear Complementarity Problem", 1992,
Sec. 4.4 (Lemke's method) and 4.9 (lexicographic degeneracy resolution).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import RunError

__all__ = ["LCPError", "LCPResult", "lemke", "solve_lcp", "solve_lcp_qp", "complementarity_residual"]


class LCPError(RunError):
    """The solver failed; carries the problem data so that the failure can be reproduced."""

    def __init__(self, message: str, M: np.ndarray, q: np.ndarray, **info):
        self.M, self.q, self.info = np.array(M, copy=True), np.array(q, copy=True), info
        with np.printoptions(precision=17, linewidth=200, threshold=10_000):
            data = f"\nM =\n{self.M!r}\nq = {self.q!r}"
        extra = "".join(f"\n{k} = {v}" for k, v in info.items())
        super().__init__(f"{message}{extra}{data}")


@dataclass
class LCPResult:
    """Solution of an LCP and how it was reached."""

    z: np.ndarray
    w: np.ndarray
    iterations: int
    residual: float  # max |min(z, w)|, plus any negative part
    method: str


def complementarity_residual(z: np.ndarray, w: np.ndarray) -> float:
    """Max over i of |min(z_i, w_i)|: zero exactly at a solution."""
    if len(z) == 0:
        return 0.0
    return float(np.max(np.abs(np.minimum(z, w))))


def lemke(M, q, max_iterations: int | None = None, pivot_tol: float = 1e-12,
          tie_tol: float = 1e-9) -> LCPResult:
    """Solve the LCP (M, q) with Lemke's complementary pivoting, covering vector of ones.

    Ties in the ratio test are broken lexicographically (rows of [b, B^-1] divided by the
    pivot column), which rules out cycling on degenerate problems. Lemke's method finds a
    solution whenever M is copositive-plus and the LCP is feasible, e.g. for positive
    semidefinite M: the contact problems of rigid and compliant time stepping.

    Raises
    ------
    LCPError
        On ray termination (no solution reachable, e.g. an infeasible problem) or when the
        iteration limit is hit; the message carries M and q.
    """
    M = np.asarray(M, dtype=float)
    q = np.asarray(q, dtype=float).ravel()
    n = len(q)
    if M.shape != (n, n):
        raise ValueError(f"lemke: M has shape {M.shape} but q has length {n}")
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(q))):
        raise LCPError("lemke: non-finite problem data", M, q)
    if n == 0 or np.all(q >= 0):
        return LCPResult(np.zeros(n), q.copy(), 0, 0.0, "lemke")
    max_iterations = max_iterations or 50 * (n + 1)

    # Tableau over the variables [w (0..n-1), z (n..2n-1), z0 (2n)]: x_B = b - A[:, j] x_j.
    # Starting basis w: A = B^-1 [I, -M, -1] with B = I, written as A x = b with A[:, :n] = B^-1.
    A = np.hstack([np.eye(n), -M, -np.ones((n, 1))])
    b = q.copy()
    basis = np.arange(n)  # basic variable of each row
    scale = max(1.0, float(np.max(np.abs(A))))

    def pivot(row: int, col: int) -> None:
        p = A[row, col]
        A[row] /= p
        b[row] /= p
        factor = A[:, col].copy()
        factor[row] = 0.0
        A[:] -= np.outer(factor, A[row])
        b[:] -= factor * b[row]
        basis[row] = col

    # First pivot: z0 enters at the row of the most negative q (lexicographic ties).
    candidates = np.flatnonzero(q <= q.min() + tie_tol * max(1.0, abs(q.min())))
    # After this pivot row i becomes row_i - row_r: lexicographically positive for all i only
    # when row r = (q_r, B^-1_r) is the lexicographic minimum.
    row = _lexmin(candidates, np.ones(n), b, A[:, :n])
    pivot(row, 2 * n)
    entering = n + row  # w_row left the basis: its complement z_row enters
    for it in range(1, max_iterations + 1):
        col = A[:, entering]
        rows = np.flatnonzero(col > pivot_tol * scale)
        # x_B decreases along -col as the entering variable grows: only col > 0 rows limit it.
        if len(rows) == 0:
            raise LCPError("lemke: ray termination (no solution reachable from this start)",
                           M, q, iteration=it, entering=_name(entering, n))
        ratios = b[rows] / col[rows]
        # Near-ties are ties: floating point splits exact degeneracies (opposite friction
        # directions give them) and a wrong pick leaves the basis infeasible.
        best = rows[ratios <= ratios.min() + tie_tol * max(1.0, abs(ratios.min()))]
        # Prefer z0 leaving when it ties: that ends the method.
        z0_rows = best[basis[best] == 2 * n]
        row = int(z0_rows[0]) if len(z0_rows) else _lexmin(best, col, b, A[:, :n])
        leaving_var = int(basis[row])
        pivot(row, entering)
        if leaving_var == 2 * n:
            return _result(M, q, b, basis, n, it)
        entering = leaving_var + n if leaving_var < n else leaving_var - n
    raise LCPError("lemke: iteration limit reached", M, q, iterations=max_iterations)


def _name(var: int, n: int) -> str:
    return f"w[{var}]" if var < n else (f"z[{var - n}]" if var < 2 * n else "z0 (artificial)")


def _lexmin(rows: np.ndarray, col: np.ndarray, b: np.ndarray, Binv: np.ndarray) -> int:
    """Row among ``rows`` whose [b, B^-1] / col is lexicographically smallest."""
    if len(rows) == 1:
        return int(rows[0])
    keys = np.column_stack([b[rows], Binv[rows]]) / col[rows, None]
    order = np.lexsort(keys.T[::-1])
    return int(rows[order[0]])


def _result(M, q, b, basis, n, iterations) -> LCPResult:
    # Pivoting accumulates round-off in the tableau; solve the final basis' linear system afresh
    # (w - M z = q over the basic columns) so the reported solution is as exact as the basis.
    columns = np.hstack([np.eye(n), -M])[:, basis]
    try:
        x_b = np.linalg.solve(columns, q)
    except np.linalg.LinAlgError:
        x_b = b
    x = np.zeros(2 * n + 1)
    x[basis] = x_b
    z = np.maximum(x[n:2 * n], 0.0)
    w = M @ z + q
    return LCPResult(z, w, iterations, complementarity_residual(z, w), "lemke")


# Tie tolerances tried in turn. Exact degeneracies (opposite friction directions make many)
# arrive split by round-off; which tolerance recognizes them as ties depends on the problem's
# scaling, so a solution is accepted only once it verifies.
TIE_TOLERANCES = (1e-13, 1e-11, 1e-15, 1e-9)


def solve_lcp(M, q, tolerance: float = 1e-9) -> LCPResult:
    """Solve the LCP by Lemke's method, verified, retried with other tie tolerances.

    Lemke's method with verification: retried with other tie tolerances until the solution
    satisfies the LCP to ``tolerance`` (relative to the data's scale).

    Raises LCPError with the problem data and every attempt's outcome when none verifies.
    """
    M = np.asarray(M, dtype=float)
    q = np.asarray(q, dtype=float).ravel()
    scale = max(1.0, float(np.max(np.abs(q), initial=0.0)))
    attempts = []
    for tie in TIE_TOLERANCES:
        try:
            res = lemke(M, q, tie_tol=tie)
        except LCPError as exc:
            attempts.append(f"tie_tol {tie:g}: {str(exc).splitlines()[0]}")
            continue
        # Round-off in w = M z + q grows with |M| |z|: judge the residual against that scale.
        scale_z = max(scale, float(np.max(np.abs(M), initial=0.0)) * float(np.max(res.z, initial=0.0)))
        if res.residual <= tolerance * scale_z and np.all(res.w >= -tolerance * scale_z):
            res.method = f"lemke (tie_tol {tie:g})"
            return res
        attempts.append(f"tie_tol {tie:g}: residual {res.residual:.3g}, min w {res.w.min():.3g}")
    raise LCPError("solve_lcp: no attempt verified", M, q, attempts="; ".join(attempts))


def solve_lcp_qp(M, q, eps: float = 1e-12, max_iter: int = 20000) -> LCPResult:
    """Solve an LCP with symmetric positive semidefinite M as the QP min 1/2 z'Mz + q'z, z >= 0.

    Its KKT conditions are exactly the LCP. Solved with osqp, then polished; the residual of
    the complementarity conditions is reported, and a solver failure raises LCPError.
    """
    import osqp
    import scipy.sparse as sps

    M = np.asarray(M, dtype=float)
    q = np.asarray(q, dtype=float).ravel()
    n = len(q)
    if not np.allclose(M, M.T, atol=1e-12 * max(1.0, np.abs(M).max())):
        raise ValueError("solve_lcp_qp: M must be symmetric (use lemke for general M)")
    if n == 0:
        return LCPResult(np.zeros(0), q.copy(), 0, 0.0, "osqp")
    solver = osqp.OSQP()
    solver.setup(P=sps.csc_matrix(np.triu(M)), q=q, A=sps.identity(n, format="csc"),
                 l=np.zeros(n), u=np.full(n, np.inf), eps_abs=eps, eps_rel=eps,
                 max_iter=max_iter, polishing=True, verbose=False)
    res = solver.solve(raise_error=False)
    status = str(getattr(res.info, "status", ""))
    if res.x is None or not np.all(np.isfinite(res.x)) or "solved" not in status.lower():
        raise LCPError(f"solve_lcp_qp: osqp returned status {status!r}", M, q)
    z = np.maximum(res.x, 0.0)
    w = M @ z + q
    return LCPResult(z, w, int(res.info.iter), complementarity_residual(z, w), "osqp")
