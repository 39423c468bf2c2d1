"""Tests for the uncertainty identification (FT sensor vs estimator), its sets and the study."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from symslide.io.log import Log, LogError, read_log
from symslide.loop.python import _read_series  # the reader behind the scenario key uncertainty.file
from symslide.sim.lowlevel import WrenchUncertainty
from symslide.sim.sensors import FTSensor
from symslide.studies import STUDIES
from symslide.studies.force_angle import default_log_path
from symslide.uncertainty import (
    AXES,
    CSV_HEADER,
    AR1NoiseModel,
    IdentifiedUncertainty,
    autocorrelation,
    contact_samples,
    ft_wrench_at_com,
    identify,
    wrench_axes,
)

PNG = b"\x89PNG\r\n\x1a\n"
H_FT = 0.12
DT = 0.01
BIAS = np.array([0.3, -0.2, 2.5, -0.04, 0.08, 0.01])
INNOV = np.array([0.15, 0.12, 0.6, 0.02, 0.03, 0.01])


@pytest.fixture(scope="module")
def meta():
    return copy.deepcopy(read_log(default_log_path()).meta)


def _ar1(n: int, phi, innov, rng) -> np.ndarray:
    """Reference AR(1) generator, independent of the module's: stationary start, plain loop."""
    phi, innov = np.broadcast_to(np.asarray(phi, float), (6,)), np.asarray(innov, float)
    x = np.empty((n, 6))
    x[0] = innov / np.sqrt(1 - phi ** 2) * rng.standard_normal(6)
    e = innov * rng.standard_normal((n, 6))
    for k in range(1, n):
        x[k] = phi * x[k - 1] + e[k]
    return x


def _contact_wrench(t: np.ndarray) -> np.ndarray:
    """A known wrench at the FT sensor point: ~10 N push along -z_B, slow side forces and torques."""
    return np.column_stack([0.8 * np.sin(0.7 * t), 0.5 * np.cos(0.3 * t), -10.0 + np.sin(0.2 * t),
                            0.05 * np.sin(0.5 * t), -0.04 * np.cos(0.9 * t), 0.01 * np.sin(t)])


def _hand_at_com(w: np.ndarray, h: float = H_FT) -> np.ndarray:
    """tau + F x (0, 0, -h) written out: (tau_x - h F_y, tau_y + h F_x, tau_z)."""
    f, tau = w[:, :3], w[:, 3:]
    return np.column_stack([f, tau[:, 0] - h * f[:, 1], tau[:, 1] + h * f[:, 0], tau[:, 2]])


def make_log(meta, n: int = 20000, phi=0.9, seed: int = 0, n_free: int = 200, truth: bool = True,
             pressures: bool = True, planted=None) -> tuple[Log, np.ndarray]:
    """A log whose est_* = ft moved to the CoM minus a planted uncertainty (bias + AR(1)).

    The first ``n_free`` samples are free flight: no contact wrench, zero normal forces, and a
    large planted value there so that using them would show.
    """
    rng = np.random.default_rng(seed)
    t = DT * np.arange(n)
    ft = _contact_wrench(t)
    ft[:n_free] = 0.0
    if planted is None:
        planted = BIAS + _ar1(n, phi, INNOV, rng)
    planted = np.array(planted, dtype=float)
    planted[:n_free] = 50.0
    est = _hand_at_com(ft) - planted
    z = np.zeros(n)
    data = {"t": t, **{c: z for c in ("pos_x", "pos_y", "vel_x", "vel_y", "vel_z", "omega_x", "omega_y",
                                      "omega_z", "cmd_fx", "cmd_fy", "cmd_tx", "cmd_ty", "cmd_tz",
                                      "quat_x", "quat_y", "quat_z")},
            "pos_z": np.full(n, 1.5), "quat_w": np.ones(n), "cmd_fz": np.full(n, 49.6), "ref_fz": np.full(n, 10.0)}
    for j, a in enumerate(("fx", "fy", "fz", "tx", "ty", "tz")):
        data[f"ft_{a}"], data[f"est_{a}"] = ft[:, j], est[:, j]
    normal = np.where(np.arange(n) < n_free, 0.0, 10.0 / 3)
    for i in range(1, 4):
        if truth:
            data[f"true_fn_{i}"] = normal
        if pressures:
            data[f"fn_{i}"] = normal
    return Log(meta, data), planted


# --- the paper's transform -------------------------------------------------------------


def test_transport_against_hand_computation():
    w = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    # F x p_ft = (1, 2, 3) x (0, 0, -0.12) = (2 * -0.12, -(1 * -0.12), 0) = (-0.24, 0.12, 0).
    np.testing.assert_allclose(ft_wrench_at_com(w, 0.12), [1, 2, 3, 3.76, 5.12, 6.0], rtol=0, atol=1e-15)
    batch = np.random.default_rng(1).normal(size=(50, 6))
    np.testing.assert_allclose(ft_wrench_at_com(batch, 0.2), _hand_at_com(batch, 0.2), atol=1e-14)
    sensor = FTSensor(ft_offset=0.2)  # the one implementation, applied row by row
    np.testing.assert_allclose(ft_wrench_at_com(batch, 0.2), [sensor.at_com(r) for r in batch], atol=1e-14)
    with pytest.raises(ValueError, match="shape"):
        ft_wrench_at_com(np.zeros((4, 5)), 0.12)


def test_identify_applies_transform_with_the_log_ft_offset(meta):
    n = 300
    meta = copy.deepcopy(meta)
    meta["geometry"]["ft_offset"] = 0.2
    log, _ = make_log(meta, n=n, n_free=0, planted=np.zeros((n, 6)))
    ft = log.wrench("ft")
    data = dict(log.data)
    for j, a in enumerate(("fx", "fy", "fz", "tx", "ty", "tz")):
        data[f"est_{a}"] = np.zeros(n)  # F_unc is then the FT wrench at the CoM itself
    u = identify(Log(meta, data), in_contact=None)
    np.testing.assert_allclose(u.values, _hand_at_com(ft, 0.2), atol=1e-12)


# --- recovery of planted uncertainties -------------------------------------------------


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**16), phi=st.sampled_from([0.3, 0.6, 0.8, 0.9, 0.95]))
def test_identify_recovers_bias_and_ar1(meta, seed, phi):
    n, n_free = 20000, 200
    log, planted = make_log(meta, n=n, phi=phi, seed=seed, n_free=n_free)
    u = identify(log)
    assert u.n_samples == n - n_free and not u.mask[:n_free].any() and u.mask[n_free:].all()
    assert "true_fn" in u.contact_rule
    np.testing.assert_allclose(u.values, planted[n_free:], atol=1e-9)  # exact identification
    std = INNOV / np.sqrt(1 - phi ** 2)
    # Standard error of the mean of an AR(1): std * sqrt((1 + phi) / ((1 - phi) n)).
    se = std * np.sqrt((1 + phi) / ((1 - phi) * u.n_samples))
    assert np.all(np.abs(u.bias - BIAS) < 5 * se), (u.bias - BIAS) / se
    nm = u.noise_model()
    # Within five standard errors sqrt((1 - phi^2) / n): at most 0.017, i.e. 2 % of phi = 0.9.
    np.testing.assert_allclose(nm.phi, phi, atol=5 * np.sqrt((1 - phi ** 2) / u.n_samples))
    np.testing.assert_allclose(nm.phi_stderr, np.sqrt((1 - phi ** 2) / u.n_samples), rtol=0.2)
    np.testing.assert_allclose(nm.innovation_std, INNOV, rtol=0.04)
    np.testing.assert_allclose(nm.correlation_time, -DT / np.log(phi), rtol=0.25)
    assert nm.dt == pytest.approx(DT)


def test_ellipsoid_holds_about_99_percent_and_bounds_hold_all(meta):
    log, _ = make_log(meta, n=30000, phi=0.7, seed=3)
    u = identify(log)
    ell = u.ellipsoid(0.99)
    centre, shape = ell  # unpacks as (centre, shape matrix)
    assert centre.shape == (6,) and shape.shape == (6, 6)
    np.testing.assert_allclose(shape, shape.T)
    assert np.all(np.linalg.eigvalsh(shape) > 0)
    inside = ell.contains(u.values)
    assert inside.shape == (u.n_samples,)
    assert 0.985 < inside.mean() < 0.995
    assert ell.contains(centre) and not ell.contains(centre + 10 * np.sqrt(np.diag(shape)))
    assert 0.94 < u.ellipsoid(0.95).contains(u.values).mean() < 0.96
    lower, upper = u.bounds()
    assert np.all((u.values >= lower) & (u.values <= upper))
    qlo, qhi = u.bounds(0.01)
    assert np.all((lower <= qlo) & (qlo < qhi) & (qhi <= upper))
    inside_q = np.all((u.values >= qlo) & (u.values <= qhi), axis=0)
    assert not inside_q.any()  # each axis has samples outside its 1-99 % band
    with pytest.raises(ValueError, match="quantile"):
        u.bounds(0.7)
    with pytest.raises(ValueError, match="confidence"):
        u.ellipsoid(1.0)


def test_ellipsoid_degenerate_axis_counts_departures(meta):
    t = DT * np.arange(500)
    v = np.random.default_rng(0).normal(size=(500, 6))
    v[:, 5] = 0.0
    ell = IdentifiedUncertainty(None).fit_series(t, v).ellipsoid()
    assert ell.contains(v).mean() > 0.95
    off = np.zeros(6)
    off[5] = 1e-3
    assert not ell.contains(off)


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**16), phi=st.sampled_from([0.2, 0.5, 0.85, 0.95]))
def test_sample_reproduces_std_and_phi(seed, phi):
    corr = np.eye(6)
    corr[2, 4] = corr[4, 2] = 0.6
    model = AR1NoiseModel(BIAS, np.full(6, phi), INNOV, DT, corr)
    x = model.sample(40000, rng=np.random.default_rng(seed))
    assert x.shape == (40000, 6)
    refit = IdentifiedUncertainty(None).fit_series(DT * np.arange(len(x)), x).noise_model()
    np.testing.assert_allclose(refit.phi, phi, atol=5 * np.sqrt((1 - phi ** 2) / len(x)))
    np.testing.assert_allclose(x.std(axis=0), model.std, rtol=0.08 if phi > 0.9 else 0.05)
    np.testing.assert_allclose(refit.innovation_corr[2, 4], 0.6, atol=0.05)
    # Same seed, same realization; independent innovations drop the coupling.
    np.testing.assert_array_equal(x, model.sample(40000, rng=np.random.default_rng(seed)))
    indep = model.sample(40000, rng=np.random.default_rng(seed + 1), correlated=False)
    assert abs(np.corrcoef(indep[1:, 2] - phi * indep[:-1, 2], indep[1:, 4] - phi * indep[:-1, 4])[0, 1]) < 0.05


def test_sample_at_another_dt_keeps_the_process():
    model = AR1NoiseModel(np.zeros(6), np.full(6, 0.9), np.full(6, 0.1), DT)
    half = model.at_dt(DT / 2)
    np.testing.assert_allclose(half.phi, np.sqrt(0.9))
    np.testing.assert_allclose(half.std, model.std)
    np.testing.assert_allclose(half.correlation_time, model.correlation_time)
    x = model.sample(40000, dt=DT / 2, rng=np.random.default_rng(0))
    np.testing.assert_allclose(x.std(axis=0), model.std, rtol=0.08)
    np.testing.assert_allclose(autocorrelation(x, 2)[2], 0.9, atol=0.03)  # two half steps = one step


def test_autocorrelation_respects_gaps():
    x = np.array([1.0, -1.0, np.nan, 1.0, -1.0, 1.0])
    acf = autocorrelation(x, 2)
    assert acf[0] == pytest.approx(1.0)
    # Lag-1 pairs with both present: (1,-1), (1,-1), (-1,1): products (about the mean 0.2) all negative.
    assert acf[1] < -0.5


# --- contact rule ----------------------------------------------------------------------


def test_contact_rule_falls_back_from_truth_to_pressures_to_ft(meta):
    n_free = 200
    for truth, pressures, word in ((True, True, "true_fn"), (False, True, "fn_i"), (False, False, "ft_fz")):
        log, _ = make_log(meta, n=2000, n_free=n_free, truth=truth, pressures=pressures)
        mask, rule = contact_samples(log)
        assert word in rule, rule
        assert not mask[:n_free].any() and mask[n_free:].all()


def test_contact_options(meta):
    log, planted = make_log(meta, n=2000, n_free=200)
    n = log.n_samples
    assert identify(log, in_contact=None).n_samples == n
    assert identify(log, in_contact=False).n_samples == n
    given_mask = np.zeros(n, dtype=bool)
    given_mask[500:700] = True
    u = identify(log, in_contact=given_mask)
    assert u.n_samples == 200 and u.contact_rule == "mask given by the caller"
    np.testing.assert_allclose(u.values, planted[500:700], atol=1e-9)
    settled = identify(log, settle=0.5)
    assert settled.t[0] == pytest.approx(log.t[200] + 0.5) and settled.n_samples == n - 250
    data = dict(log.data)
    data["true_fn_2"] = np.where(np.arange(n) < 1000, 0.0, 3.0)  # wheel 2 lifts until sample 1000
    partial = Log(log.meta, data)
    assert identify(partial, wheels="any").n_samples == n - 200
    assert identify(partial, wheels="all").n_samples == n - 1000
    with pytest.raises(ValueError, match="in_contact mask"):
        identify(log, in_contact=np.ones(3, dtype=bool))
    with pytest.raises(ValueError, match="no samples"):
        identify(log, in_contact=np.zeros(n, dtype=bool))
    with pytest.raises(ValueError, match="wheels"):
        identify(log, wheels="some")


# --- errors ----------------------------------------------------------------------------


def test_missing_channels_are_named(meta):
    log, _ = make_log(meta, n=500)
    data = {k: v for k, v in log.data.items() if k not in ("ft_fz", "est_tx")}
    with pytest.raises(LogError, match="uncertainty identification") as info:
        identify(Log(log.meta, data))
    assert "ft_fz" in str(info.value) and "est_tx" in str(info.value)
    no_ft = {k: v for k, v in log.data.items() if not k.startswith("ft_")}
    with pytest.raises(LogError, match="ft_fx, ft_fy, ft_fz, ft_tx, ft_ty, ft_tz"):
        identify(Log(log.meta, no_ft))


def test_unfitted_raises():
    u = IdentifiedUncertainty()
    with pytest.raises(RuntimeError, match="fit"):
        u.bounds()
    assert "unfitted" in repr(u)


# --- outputs ---------------------------------------------------------------------------


def test_save_csv_round_trips_and_is_what_scenarios_read(meta, tmp_path):
    log, _ = make_log(meta, n=1500, n_free=100)
    u = identify(log)
    path = u.save_csv(tmp_path / "sub" / "unc.csv")
    assert path.read_text().splitlines()[0] == CSV_HEADER == "t,f_x,f_y,f_z,tau_x,tau_y,tau_z"
    back = IdentifiedUncertainty.read_csv(path)
    np.testing.assert_array_equal(back.t, u.t)
    np.testing.assert_array_equal(back.values, u.values)  # %.17g is exact
    t, values = _read_series(path)
    np.testing.assert_array_equal(t, u.t)
    np.testing.assert_array_equal(values, u.values)
    (tmp_path / "bad.csv").write_text("time,a,b\n0,1,2\n")
    with pytest.raises(ValueError, match="header"):
        IdentifiedUncertainty.read_csv(tmp_path / "bad.csv")


def test_wrench_uncertainty_conversions(meta):
    log, _ = make_log(meta, n=3000, n_free=100)
    u = identify(log)
    series = u.to_wrench_uncertainty("series")
    assert isinstance(series, WrenchUncertainty) and series.kind == "series"
    np.testing.assert_allclose(series.value(u.t), u.values, atol=1e-12)
    np.testing.assert_allclose(series.value(u.t[7]), u.values[7], atol=1e-12)
    shifted = u.to_wrench_uncertainty("series", t0=0.0)
    np.testing.assert_allclose(shifted.value(u.t - u.t[0]), u.values, atol=1e-12)
    planar = u.to_wrench_uncertainty("series", mask="planar")
    np.testing.assert_allclose(planar.value(u.t)[:, [1, 3, 5]], 0.0)
    np.testing.assert_allclose(planar.value(u.t)[:, [0, 2, 4]], u.values[:, [0, 2, 4]], atol=1e-12)
    np.testing.assert_allclose(u.to_wrench_uncertainty("constant").value(12.3), u.bias)
    lower, upper = u.bounds(0.05)
    b = u.to_wrench_uncertainty("bounded", quantile=0.05, seed=4).value(np.linspace(0, 5, 11))
    assert np.all((b >= lower - 1e-12) & (b <= upper + 1e-12))
    ar = u.to_wrench_uncertainty("ar1", seed=1, duration=200.0)
    times = np.arange(0, 200.0, DT)
    draw = ar.value(times)
    np.testing.assert_allclose(draw.mean(axis=0), u.bias, atol=4 * np.max(u.noise_model().std))
    np.testing.assert_allclose(draw.std(axis=0), u.noise_model().std, rtol=0.2)
    np.testing.assert_array_equal(draw, u.to_wrench_uncertainty("ar1", seed=1, duration=200.0).value(times))
    assert not np.array_equal(draw, u.to_wrench_uncertainty("ar1", seed=2, duration=200.0).value(times))
    with pytest.raises(ValueError, match="kind"):
        u.to_wrench_uncertainty("gaussian")


def test_wrench_part_keeps_every_bias_and_only_the_correlated_noise(meta):
    """kind "ar1-wrench": axes with phi <= 0 (sensor noise) keep their bias and lose their noise."""
    model = AR1NoiseModel(bias=np.arange(6.0), phi=np.array([0.9, 0.8, 0.5, -0.2, 0.0, 0.7]),
                          innovation_std=np.full(6, 0.1), dt=DT)
    part = model.wrench_part()
    keep = np.array([True, True, True, False, False, True])
    np.testing.assert_array_equal(part.bias, model.bias)
    np.testing.assert_array_equal(part.innovation_std > 0, keep)
    np.testing.assert_allclose(part.std[keep], model.std[keep])
    draw = part.sample(20000, rng=3)
    np.testing.assert_array_equal(draw[:, ~keep], np.tile(model.bias[~keep], (20000, 1)))
    np.testing.assert_allclose(draw[:, keep].std(axis=0), model.std[keep], rtol=0.1)
    log, _ = make_log(meta, n=3000, n_free=100, phi=[0.9, 0.9, 0.5, -0.3, -0.3, 0.8])
    u = identify(log)
    times = np.arange(0, 50.0, DT)
    wrench = u.to_wrench_uncertainty("ar1-wrench", seed=1, duration=50.0).value(times)
    white = ~wrench_axes(u.noise_model().phi)
    assert white.any()  # the fixture's white axes (the FT sensor's noise)
    np.testing.assert_allclose(wrench[:, white], np.tile(u.bias[white], (len(times), 1)))


def test_to_dict_is_strict_json(meta):
    log, _ = make_log(meta, n=3000, n_free=100)
    d = identify(log).to_dict()
    text = json.dumps(d, allow_nan=False)
    assert set(d["per_axis"]) == set(AXES)
    row = d["per_axis"]["f_z"]
    for key in ("mean", "std", "min", "max", "q01", "q50", "q99", "phi", "innovation_std", "correlation_time_s"):
        assert np.isfinite(row[key]), key
    assert d["ellipsoid"]["confidence"] == 0.99 and len(d["ellipsoid"]["shape"]) == 6
    assert 0.9 < d["ellipsoid"]["empirical_coverage"] <= 1.0
    assert d["n_samples"] == 2900 and "true_fn" in d["contact_rule"] and len(text) > 100


# --- the study -------------------------------------------------------------------------


def test_study_on_embedded_log(tmp_path):
    assert STUDIES["uncertainty"].title
    res = STUDIES["uncertainty"].run(tmp_path, quick=True)
    json.dumps(res, allow_nan=False)
    assert res["command"].startswith("symslide study uncertainty --out ")
    assert len(res["figures"]) == 2
    for name in res["figures"]:
        png = tmp_path / name
        assert png.is_file() and png.stat().st_size > 1000 and png.read_bytes()[:8] == PNG
    t, values = _read_series(tmp_path / res["csv"])
    assert len(t) == res["n_samples_used"] == res["n_samples"] and values.shape == (len(t), 6)
    assert "true_fn" in res["contact_rule"]
    hints = res["hints"]
    assert hints["fz_error_mean_N"] == pytest.approx(res["per_axis"]["f_z"]["mean"])
    assert hints["fz_error_over_ref_fz"] == pytest.approx(hints["fz_error_mean_N"] / hints["ref_fz_mean_N"])
    assert len(hints["com_offset_weight_lever_m"]) == 2
    assert set(res["variants"]) >= {"full contact only"}
