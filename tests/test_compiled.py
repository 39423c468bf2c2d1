"""The compiled kernels: agreement with numpy and casadi, portable atan2, the cache, no compiler."""

import math
import os
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from symslide import model
from symslide.geometry import EndEffector, four_wheel, planar_two_wheel, support_edges, three_wheel
from symslide.model import compiled
from symslide.stability import force_angle

needs_cc = pytest.mark.skipif(not compiled.compiler_available(), reason="no C compiler")
TOL = 1e-12
NAMES = compiled.FORCE_ANGLE_OUTPUTS


@pytest.fixture(scope="module", autouse=True)
def private_cache(tmp_path_factory):
    """Every kernel of this module is built in a fresh cache (so the first compile is tested)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SYMSLIDE_CACHE", str(tmp_path_factory.mktemp("kernels")))
        yield


@pytest.fixture(scope="module")
def kernel(private_cache):
    if not compiled.compiler_available():
        pytest.skip("no C compiler")
    return compiled.compiled_force_angle()


# --- references -------------------------------------------------------------------------------
def numpy_edges(start, end, f_r, m_r):
    """The generated numpy module over (T, E), with numpy's min / argmin."""
    with np.errstate(all="ignore"):  # |f*| in (1e-300, 1e-154): squares underflow, d overflows
        out = model.numpy_module("force_angle").edge_measure(
            start[:, None, :], end[:, None, :], f_r[None, :, :], m_r[None, :, :])
    res = {name: np.asarray(v).T for name, v in zip(NAMES, out[:5])}
    res["critical_edge"] = np.argmin(res["measure"], axis=1)
    res["alpha"] = np.min(res["measure"], axis=1)
    return res


def casadi_edges(start, end, f_r, m_r):
    """The derived casadi Function itself, mapped over samples, edge by edge."""
    T = len(f_r)
    fn = model.function("edge_measure").map(T)
    cols = {name: [] for name in NAMES}
    for q0, q1 in zip(start, end):
        out = fn(np.tile(q0[:, None], T), np.tile(q1[:, None], T), f_r.T, m_r.T)
        for name, value in zip(NAMES, out[:5]):
            cols[name].append(np.asarray(value).ravel())
    return {name: np.column_stack(v) for name, v in cols.items()}


def assert_agree(out, ref, scale):
    """Same values to TOL (relative to the input scale), angles modulo 2 pi, signs where defined."""
    atol = TOL * max(1.0, scale)
    wrapped = np.angle(np.exp(1j * (out["theta"] - ref["theta"])))
    assert np.max(np.abs(wrapped), initial=0) <= TOL
    for name in ("d_norm", "f_star_norm", "measure"):
        np.testing.assert_allclose(out[name], ref[name], rtol=TOL, atol=atol, err_msg=name)
    # sigma is the sign of sin(theta): compare it where that sign is not a rounding accident.
    clear = (np.abs(np.sin(ref["theta"])) > 1e-9) & (ref["f_star_norm"] > 0)
    np.testing.assert_array_equal(out["sigma"][clear], ref["sigma"][clear])
    assert set(np.unique(out["sigma"])) <= {-1.0, 1.0}


def assert_same_critical_edge(out, ref, scale):
    """critical_edge identical except where the two smallest measures tie to rounding."""
    T = len(ref["measure"])
    atol = TOL * max(1.0, scale)
    np.testing.assert_allclose(out["alpha"], ref["measure"].min(axis=1), rtol=TOL, atol=atol)
    np.testing.assert_array_equal(out["alpha"], out["measure"][np.arange(T), out["critical_edge"]])
    ordered = np.sort(ref["measure"], axis=1)
    clear = ordered[:, 1] - ordered[:, 0] > 2 * (atol + TOL * np.abs(ordered[:, 0]))
    np.testing.assert_array_equal(out["critical_edge"][clear], ref["critical_edge"][clear])


# --- strategies -------------------------------------------------------------------------------
@st.composite
def layouts(draw):
    n = draw(st.sampled_from([2, 3, 4]))
    gaps = np.array(draw(st.lists(st.floats(0.25, 1.0), min_size=n, max_size=n)))
    first = draw(st.floats(-180.0, 180.0))
    angles = first + np.concatenate([[0.0], np.cumsum(gaps[:-1])]) * 360.0 / gaps.sum()
    return EndEffector(draw(st.floats(0.02, 0.5)), draw(st.floats(0.05, 1.0)),
                       tuple(float(a) for a in angles))


_magnitudes = st.sampled_from([0.0, 1e-300, 1e-160, 1e-12, 1e-3, 1.0, 40.0])
_vectors = st.tuples(_magnitudes, st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)).map(
    lambda mv: mv[0] * np.array(mv[1]))


@st.composite
def wrenches(draw):
    T = draw(st.integers(1, 24))
    f_r = np.array([draw(_vectors) for _ in range(T)])
    m_r = np.array([draw(_vectors) for _ in range(T)])
    # Always a zero resultant, a pure push and tiny values among the samples.
    f_r = np.vstack([f_r, [0, 0, 0], [0, 0, 15.0], [1e-300, -1e-300, 1e-300]])
    m_r = np.vstack([m_r, [0, 0, 0], [0, 0, 0], [-1e-300, 0, 1e-300]])
    return f_r, m_r


# --- agreement --------------------------------------------------------------------------------
@needs_cc
@settings(max_examples=80, deadline=None)
@given(ee=layouts(), wrench=wrenches())
def test_kernel_agrees_with_numpy_and_casadi(kernel, ee, wrench):
    f_r, m_r = wrench
    start, end = support_edges(ee.contact_points)
    scale = 40.0 * (np.abs(start).max() + 1.0) ** 2
    out = kernel(start, end, f_r, m_r)
    assert out["theta"].shape == (len(f_r), len(start)) and out["critical_edge"].dtype == np.int64
    ref = numpy_edges(start, end, f_r, m_r)
    assert_agree(out, ref, scale)
    assert_same_critical_edge(out, ref, scale)
    assert_agree(out, casadi_edges(start, end, f_r, m_r), scale)


@needs_cc
@pytest.mark.parametrize("ee", [planar_two_wheel(), three_wheel(), four_wheel()],
                         ids=["planar", "3-wheel", "4-wheel"])
def test_force_angle_backends_agree(kernel, ee, monkeypatch):
    rng = np.random.default_rng(7)
    T = 3 * compiled.AUTO_MIN_SAMPLES
    f_r = rng.normal(size=(T, 3)) * [5, 5, 10] + [0, 0, 12]
    m_r = rng.normal(size=(T, 3)) * 0.5
    f_r[:100], m_r[:50] = 0.0, 0.0
    f_r[100:200] *= 1e-200
    calls = []
    original = compiled.compiled_force_angle
    monkeypatch.setattr(compiled, "compiled_force_angle", lambda *a: calls.append(1) or original(*a))
    auto = force_angle(ee.contact_points, f_r, m_r)
    assert calls, "auto should pick the compiled kernel for T >= AUTO_MIN_SAMPLES"
    small = force_angle(ee.contact_points, f_r[:10], m_r[:10])
    assert len(calls) == 1, "auto should stay with numpy for few samples"
    ref = force_angle(ee.contact_points, f_r, m_r, backend="numpy")
    refd = {name: getattr(ref, name) for name in (*NAMES, "alpha", "critical_edge")}
    for fa in (auto, force_angle(ee.contact_points, f_r, m_r, backend="compiled")):
        assert fa.alpha.shape == (T,) and fa.theta.shape == (T, len(ref.edge_start))
        assert fa.critical_edge.shape == (T,)
        got = {name: getattr(fa, name) for name in refd}
        assert_agree(got, refd, 40.0)
        assert_same_critical_edge(got, refd, 40.0)
        np.testing.assert_array_equal(fa.edge_start, ref.edge_start)
    np.testing.assert_array_equal(small.alpha, ref.alpha[:10])


@needs_cc
def test_single_rows_broadcast_and_empty_input(kernel):
    start, end = support_edges(three_wheel().contact_points)
    m_r = np.random.default_rng(1).normal(size=(9, 3))
    one = kernel(start, end, [0, 0, 10.0], m_r)
    tiled = kernel(start, end, np.tile([0, 0, 10.0], (9, 1)), m_r)
    for name in one:
        np.testing.assert_array_equal(one[name], tiled[name])
    empty = kernel(start, end, np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty["theta"].shape == (0, 3) and empty["alpha"].shape == (0,)
    with pytest.raises(ValueError, match="m_r"):
        kernel(start, end, np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="samples"):
        kernel(start, end, np.zeros((4, 3)), np.zeros((5, 3)))


@needs_cc
def test_non_finite_inputs_propagate_like_numpy(kernel):
    start, end = support_edges(four_wheel().contact_points)
    f_r = np.array([[np.nan, 0, 1], [np.inf, 0, 1], [0, 0, 1], [1e308, 1e308, 1e308]])
    m_r = np.array([[0, 0, 0], [0, 0, 0], [np.nan, 0, 0], [0, 0, 0]])
    out = kernel(start, end, f_r, m_r)
    ref = numpy_edges(start, end, f_r, m_r)
    np.testing.assert_array_equal(np.isnan(out["measure"]), np.isnan(ref["measure"]))
    np.testing.assert_array_equal(np.isnan(out["alpha"]), np.isnan(ref["alpha"]))
    nan_rows = np.isnan(ref["alpha"])
    np.testing.assert_array_equal(out["critical_edge"][nan_rows], ref["critical_edge"][nan_rows])


@needs_cc
def test_instruction_set_variants_are_bit_identical(kernel):
    default = compiled.compiled_force_angle("default")
    if kernel.isa != "avx2":
        pytest.skip("no AVX2 on this machine")
    rng = np.random.default_rng(3)
    start, end = support_edges(four_wheel().contact_points)
    f_r, m_r = rng.normal(size=(1001, 3)) * 20, rng.normal(size=(1001, 3))
    a, b = kernel(start, end, f_r, m_r), default(start, end, f_r, m_r)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


# --- portable atan2 ---------------------------------------------------------------------------
def _ulps(a, b):
    return abs(a - b) / np.spacing(abs(b)) if b != 0 else abs(a) / np.spacing(0.0)


_any = st.floats(allow_nan=True, allow_infinity=True)


@needs_cc
@settings(max_examples=400, deadline=None)
@given(y=_any, x=_any)
def test_portable_atan2_matches_libm(kernel, y, x):
    got, ref = float(kernel.atan2(y, x)), math.atan2(y, x)
    if math.isnan(ref):
        assert math.isnan(got)
    elif ref == 0.0 or math.isinf(x) or math.isinf(y):
        assert got == ref and math.copysign(1, got) == math.copysign(1, ref)
    else:
        assert _ulps(got, ref) <= 3


@needs_cc
def test_portable_atan2_accuracy_in_bulk(kernel):
    rng = np.random.default_rng(0)
    y, x = rng.normal(size=(2, 50_000)) * 10.0 ** rng.uniform(-20, 20, size=(2, 50_000))
    got = kernel.atan2(y, x)
    ref = np.array([math.atan2(a, b) for a, b in zip(y, x)])
    assert np.max(np.abs(got - ref) / np.spacing(np.abs(ref))) <= 3


def test_atan_coefficients_are_the_derived_ones():
    assert compiled._derive_atan_polynomial() == compiled._ATAN_POLY


# --- cache and compiler -----------------------------------------------------------------------
@needs_cc
def test_cache_is_reused_across_calls_and_processes(tmp_path, monkeypatch):
    monkeypatch.setenv("SYMSLIDE_CACHE", str(tmp_path))
    before = compiled.compile_count()
    first = compiled.compiled_force_angle()
    assert compiled.compile_count() == before + 1
    assert first.path.parent == tmp_path and first.path.with_suffix(".c").exists()
    mtime = first.path.stat().st_mtime_ns
    compiled._LOADED.clear()  # forget the loaded library: the next call must find the file
    second = compiled.compiled_force_angle()
    assert compiled.compile_count() == before + 1
    assert second.path == first.path and second.path.stat().st_mtime_ns == mtime
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".c", ".so"]  # no temporaries left


@needs_cc
def test_concurrent_first_builds_do_not_clash(tmp_path):
    code = ("from symslide.model import compiled; import numpy as np; "
            "k = compiled.compiled_force_angle(); "
            "print(k(np.eye(3), np.roll(np.eye(3), 1, 0), [0, 0, 1.0], [0, 0, 0])['alpha'][0])")
    env = {**os.environ, "SYMSLIDE_CACHE": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err for _, err in outs]
    assert outs[0][0] == outs[1][0]
    assert len(list(tmp_path.glob("*.so"))) == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_missing_compiler_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("SYMSLIDE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "symslide-no-such-cc")
    assert not compiled.compiler_available()
    with pytest.raises(RuntimeError, match="no C compiler: 'symslide-no-such-cc'.*numpy"):
        compiled.compiled_force_angle()
    points = three_wheel().contact_points
    with pytest.raises(compiled.CompilerNotFoundError):
        force_angle(points, [0, 0, 10.0], [0, 0, 0], backend="compiled")
    # auto falls back to numpy, silently, whatever the number of samples.
    f_r = np.tile([1.0, 0.5, 10.0], (compiled.AUTO_MIN_SAMPLES, 1))
    fa = force_angle(points, f_r, [0, 0, 0])
    np.testing.assert_array_equal(fa.alpha, force_angle(points, f_r, [0, 0, 0], backend="numpy").alpha)
    assert list(tmp_path.iterdir()) == []


def test_failing_compiler_is_reported_and_auto_falls_back(tmp_path, monkeypatch):
    monkeypatch.setenv("SYMSLIDE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "false")  # on PATH, exits 1
    if not compiled.compiler_available():
        pytest.skip("no `false` on PATH")
    with pytest.raises(RuntimeError, match="compiling kernel 'force_angle' failed"):
        compiled.compiled_force_angle()
    f_r = np.tile([1.0, 0.5, 10.0], (compiled.AUTO_MIN_SAMPLES, 1))
    with pytest.warns(RuntimeWarning, match="using numpy"):
        fa = force_angle(three_wheel().contact_points, f_r, [0, 0, 0])
    assert fa.alpha.shape == (compiled.AUTO_MIN_SAMPLES,)


@needs_cc
def test_unwritable_cache_is_reported(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("SYMSLIDE_CACHE", str(blocker / "kernels"))
    with pytest.raises(RuntimeError, match="SYMSLIDE_CACHE"):
        compiled.compiled_force_angle()


def test_bad_backend_is_named():
    with pytest.raises(ValueError, match="backend"):
        force_angle(three_wheel().contact_points, [0, 0, 1.0], [0, 0, 0], backend="fortran")


# --- generic batching -------------------------------------------------------------------------
@needs_cc
def test_compile_batched_matches_the_function(private_cache):
    fn = model.function("normal_forces_3")
    batched = compiled.compile_batched(fn)
    rng = np.random.default_rng(2)
    points = three_wheel().contact_points.ravel()
    w = rng.normal(size=(11, 6))
    out = batched(points, w)  # points broadcast to every sample
    ref = fn.map(11)(points, w.T)
    for j in range(fn.n_out()):
        np.testing.assert_array_equal(out[fn.name_out(j)].reshape(11, -1), np.asarray(ref[j]).T)


@needs_cc
def test_compile_batched_shapes_sparsity_and_outputs(private_cache):
    A = ca.SX.sym("A", 2, 3)
    s = ca.SX.sym("s")
    v = ca.SX.sym("v", 3)
    M = ca.SX(3, 3)  # sparse: a diagonal and one off-diagonal entry
    M[0, 0], M[1, 1], M[2, 2], M[0, 2] = s, ca.atan2(v[1], v[0]), ca.fmax(s, v[2]), v[0] * s
    fn = ca.Function("shapes_probe", [A, s, v], [ca.mtimes(A, v), M, ca.sum1(v) * s],
                     ["A", "s", "v"], ["Av", "M", "total"])
    batched = compiled.compile_batched(fn)
    rng = np.random.default_rng(4)
    T = 6
    A_, s_, v_ = rng.normal(size=(T, 2, 3)), rng.normal(size=T), rng.normal(size=(T, 3))
    out = batched(A_, s_, v_)
    assert out["Av"].shape == (T, 2) and out["M"].shape == (T, 3, 3) and out["total"].shape == (T,)
    for t in range(T):
        ref = fn(A_[t], s_[t], v_[t])
        np.testing.assert_allclose(out["Av"][t], np.asarray(ref[0]).ravel(), rtol=1e-15)
        np.testing.assert_allclose(out["M"][t], np.asarray(ca.densify(ref[1])), rtol=4e-16)
        np.testing.assert_allclose(out["total"][t], float(ref[2]), rtol=1e-15)
    only = compiled.compile_batched(fn, outputs=["total"])
    assert list(only(A_, s_, v_)) == ["total"]
    with pytest.raises(ValueError, match="A: expected shape"):
        batched(np.zeros((T, 3, 2)), s_, v_)
