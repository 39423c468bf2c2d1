"""LCP solvers: known solutions, degenerate problems, the QP route, and failures with their data."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from symslide.sim.lcp import LCPError, complementarity_residual, lemke, solve_lcp_qp


def _planted(rng, n, degenerate_fraction=0.0, psd_only=False):
    """An LCP with a known solution: z*, w* >= 0, complementary, and q = w* - M z*."""
    A = rng.normal(size=(n, n))
    M = A @ A.T + (0.0 if psd_only else 0.1) * np.eye(n)
    z = np.maximum(rng.normal(size=n), 0.0)
    w = np.where(z > 0, 0.0, np.abs(rng.normal(size=n)))
    both_zero = rng.random(n) < degenerate_fraction
    z[both_zero], w[both_zero] = 0.0, 0.0
    return M, w - M @ z, z


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 24), degenerate=st.sampled_from([0.0, 0.3, 0.8]))
def test_lemke_recovers_the_unique_solution_of_positive_definite_problems(seed, n, degenerate):
    M, q, z = _planted(np.random.default_rng(seed), n, degenerate)
    res = lemke(M, q)
    np.testing.assert_allclose(res.z, z, atol=1e-8 * max(1, np.abs(z).max()))
    assert res.residual < 1e-9 and np.all(res.z >= 0) and np.all(res.w >= -1e-9)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 16))
def test_lemke_solves_semidefinite_and_nonsymmetric_copositive_problems(seed, n):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n // 2 + 1))
    S = rng.normal(size=(n, n))
    M = A @ A.T + (S - S.T)  # PSD symmetric part plus a skew part: copositive-plus
    z = np.maximum(rng.normal(size=n), 0.0)
    w = np.where(z > 0, 0.0, np.abs(rng.normal(size=n)))
    res = lemke(M, w - M @ z)
    assert res.residual < 1e-8 and np.all(res.z >= 0) and np.all(res.w >= -1e-8)


def test_degenerate_ties_do_not_cycle():
    # Every ratio ties at every step: the lexicographic rule must still terminate.
    n = 6
    M = np.eye(n) + np.triu(np.ones((n, n)), 1) * 2.0
    q = -np.ones(n)
    res = lemke(M, q)
    assert res.residual < 1e-12
    assert res.iterations <= 50 * (n + 1)


def test_trivial_and_empty_problems():
    res = lemke(np.eye(3), [1.0, 0.0, 2.0])
    np.testing.assert_array_equal(res.z, 0.0)
    assert lemke(np.zeros((0, 0)), []).z.shape == (0,)


def test_ray_termination_raises_with_the_problem_data():
    with pytest.raises(LCPError, match="ray termination") as exc:
        lemke(-np.eye(2), [-1.0, -1.0])
    assert "q = array([-1., -1.])" in str(exc.value)
    np.testing.assert_array_equal(exc.value.M, -np.eye(2))


def test_non_finite_data_is_rejected():
    with pytest.raises(LCPError, match="non-finite"):
        lemke(np.eye(2), [np.nan, 1.0])
    with pytest.raises(ValueError, match="shape"):
        lemke(np.eye(2), [1.0, 1.0, 1.0])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12))
def test_osqp_route_agrees_with_lemke_on_symmetric_problems(seed, n):
    M, q, z = _planted(np.random.default_rng(seed), n)
    res = solve_lcp_qp(M, q)
    np.testing.assert_allclose(res.z, lemke(M, q).z, atol=1e-6 * max(1, np.abs(z).max()))
    assert res.residual < 1e-6


def test_residual_is_zero_only_at_complementary_points():
    assert complementarity_residual(np.array([0.0, 2.0]), np.array([3.0, 0.0])) == 0.0
    assert complementarity_residual(np.array([1.0, 2.0]), np.array([3.0, 0.0])) == 1.0
