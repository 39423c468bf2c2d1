"""Uncertainty identification from FT-sensor and estimator channels, and the uncertainty sets built from it."""

from __future__ import annotations

import math
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal, stats

from symslide.io.log import Log, LogError
from symslide.sim.lowlevel import SPATIAL_AXES, WrenchUncertainty, all_axes, planar_axes
from symslide.sim.sensors import FTSensor
from symslide.stability import contact_mask

__all__ = [
    "AXES",
    "CSV_HEADER",
    "DELTA_F",
    "QUANTILES",
    "ft_transport_matrix",
    "ft_wrench_at_com",
    "contact_samples",
    "autocorrelation",
    "Ellipsoid",
    "AR1NoiseModel",
    "wrench_axes",
    "IdentifiedUncertainty",
    "identify",
]

#: Axis names of the six-axis uncertainty (F_unc in B, then tau_unc about the nominal CoM in B).
AXES: tuple[str, ...] = SPATIAL_AXES

#: Header of the series CSV; the scenario key ``uncertainty.file`` reads exactly this layout.
CSV_HEADER: str = ",".join(("t", *AXES))

#: The paper's contact margin delta_F, N.
DELTA_F: float = 1.0

#: Quantiles reported per axis by ``to_dict``.
QUANTILES: tuple[float, ...] = (0.01, 0.05, 0.5, 0.95, 0.99)

_WRENCH = ("fx", "fy", "fz", "tx", "ty", "tz")
_EST = tuple(f"est_{a}" for a in _WRENCH)
_FT = tuple(f"ft_{a}" for a in _WRENCH)
_ANALYSIS = "uncertainty identification"
#: Consecutive samples farther apart than this many median periods are not AR(1) pairs.
_GAP_FACTOR = 1.5


# --- the paper's transform -----------------------------------------------------------------


def ft_transport_matrix(ft_offset: float) -> np.ndarray:
    """Return the (6, 6) matrix A with ``w_CoM = A @ w_ft`` for an FT sensor at (0, 0, ``ft_offset``) in B.

    The transport tau^CoM = tau_meas + F_meas x p_ft, p_ft = (0, 0, -h_ft) is linear, so A is
    assembled by applying ``symslide.sim.sensors.FTSensor.at_com`` (the one implementation of
    the paper's transform) to the six unit wrenches.

    Parameters
    ----------
    ft_offset : float
        h_ft, the sensor's position along z_B, m.

    Returns
    -------
    numpy.ndarray
        (6, 6) transport matrix.
    """
    sensor = FTSensor(ft_offset=ft_offset, n_axes=6)
    return np.column_stack([sensor.at_com(e) for e in np.eye(6)])


def ft_wrench_at_com(ft_wrench, ft_offset: float) -> np.ndarray:
    """FT-sensor wrench(es) moved to the nominal CoM: (F, tau + F x p_ft), p_ft = (0, 0, -h_ft).

    Parameters
    ----------
    ft_wrench : array_like
        (6,) or (T, 6) readings (fx, fy, fz, tx, ty, tz) at the sensor point, axes of B.
    ft_offset : float
        h_ft, m.

    Returns
    -------
    numpy.ndarray
        Same shape as ``ft_wrench``: force unchanged, torque about the nominal CoM.
    """
    w = np.asarray(ft_wrench, dtype=float)
    if w.shape[-1:] != (6,):
        raise ValueError(f"ft_wrench_at_com: expected (6,) or (T, 6) wrenches, got shape {w.shape}")
    return w @ ft_transport_matrix(ft_offset).T


# --- contact -------------------------------------------------------------------------------


def contact_samples(log: Log, delta_F: float = DELTA_F, wheels: str = "any") -> tuple[np.ndarray, str]:
    """Return samples where the vehicle is in contact, and the rule that decided it.

    The rule, first that applies: ground-truth normal forces ``true_fn_*`` >= delta_F; else the
    measured wheel pressures ``fn_*`` >= delta_F; else the FT sensor's compressive axial force
    -ft_fz >= delta_F (the surface pushes the vehicle along -z_B). With ``wheels="any"`` one
    wheel in contact suffices (the end-effector touches and the FT sensor carries a contact
    wrench); ``wheels="all"`` requires full contact.

    Parameters
    ----------
    log : Log
    delta_F : float
        Contact margin, N (the paper's 1 N).
    wheels : {"any", "all"}
        Whether one wheel or every wheel must be in contact (ignored for the FT rule).

    Returns
    -------
    mask : numpy.ndarray
        (T,) bool.
    rule : str
        Human-readable statement of the rule applied.
    """
    if wheels not in ("any", "all"):
        raise ValueError(f"contact_samples: wheels must be 'any' or 'all', got {wheels!r}")
    delta_F = float(delta_F)
    n = log.n_wheels
    reduce = np.any if wheels == "any" else np.all
    for prefix, label in (("true_fn", "ground-truth normal forces"), ("fn", "measured wheel pressures")):
        if log.has(*(f"{prefix}_{i}" for i in range(1, n + 1))):
            mask = reduce(contact_mask(log.normal_forces(true=prefix == "true_fn"), delta_F), axis=1)
            which = "any wheel" if wheels == "any" else "every wheel"
            return mask, f"{which} with {prefix}_i >= {delta_F:g} N ({label})"
    if log.has("ft_fz"):
        mask = contact_mask(-log["ft_fz"], delta_F)
        return mask, f"-ft_fz >= {delta_F:g} N (FT axial force; no wheel normal forces in the log)"
    where = log.path if log.path is not None else "<in-memory log>"
    raise LogError(f"{where}: contact detection needs true_fn_1..{n}, fn_1..{n} or ft_fz, "
                   f"and this log has none of them")


# --- statistics helpers --------------------------------------------------------------------


def autocorrelation(x, max_lag: int) -> np.ndarray:
    """Sample autocorrelation per column of a regularly sampled series that may have gaps.

    Gaps are NaN rows; lag k uses every pair (i, i + k) with both samples present. The series is
    centred on the mean of its present samples and normalized by their variance, so lag 0 is 1.

    Parameters
    ----------
    x : array_like
        (n,) or (n, K) samples on a regular grid, NaN where missing.
    max_lag : int
        Largest lag, samples.

    Returns
    -------
    numpy.ndarray
        (max_lag + 1,) or (max_lag + 1, K).
    """
    a = np.asarray(x, dtype=float)
    one = a.ndim == 1
    a = a[:, None] if one else a
    max_lag = int(max_lag)
    if max_lag < 0:
        raise ValueError(f"autocorrelation: max_lag must be >= 0, got {max_lag}")
    present = np.isfinite(a)
    count = present.sum(axis=0)
    mean = np.where(count > 0, np.nansum(a, axis=0) / np.maximum(count, 1), 0.0)
    d = np.where(present, a - mean, 0.0)
    var = (d * d).sum(axis=0) / np.maximum(count, 1)
    out = np.full((max_lag + 1, a.shape[1]), np.nan)
    for k in range(min(max_lag, len(a) - 1) + 1):
        both = present[: len(a) - k] & present[k:]
        m = both.sum(axis=0)
        s = (d[: len(a) - k] * d[k:] * both).sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[k] = np.where((m > 0) & (var > 0), s / np.maximum(m, 1) / var, np.nan)
    return out[:, 0] if one else out


def _psd_sqrt(cov: np.ndarray) -> np.ndarray:
    """Return a square root L of a symmetric positive semi-definite matrix (L @ L.T = cov)."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    return v * np.sqrt(np.clip(w, 0.0, None))


def _drop_after_onsets(t: np.ndarray, mask: np.ndarray, settle: float) -> np.ndarray:
    """``mask`` without the samples less than ``settle`` s after the start of each of its runs."""
    mask = np.asarray(mask, dtype=bool)
    onset = mask & ~np.concatenate([[False], mask[:-1]])
    # Time of the latest onset at or before each sample.
    last = np.maximum.accumulate(np.where(onset, np.arange(mask.size), -1))
    since = np.where(last >= 0, t - t[np.maximum(last, 0)], np.inf)
    return mask & (since >= settle)


def _check_values(name: str, t, values) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float).ravel()
    v = np.asarray(values, dtype=float)
    if v.ndim != 2 or v.shape != (t.size, 6):
        raise ValueError(f"{name}: values must have shape ({t.size}, 6) to match t, got {v.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise ValueError(f"{name}: t and values must be finite")
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise ValueError(f"{name}: t must be strictly increasing")
    return t, v


# --- uncertainty sets ------------------------------------------------------------------------


@dataclass(frozen=True)
class Ellipsoid:
    """The set {w : (w - centre)^T shape^-1 (w - centre) <= 1} in the six wrench axes.

    ``shape = radius2 * covariance`` with ``radius2`` the chi-square quantile of ``confidence``
    with six degrees of freedom: for Gaussian data the set holds ``confidence`` of the samples.
    Unpacks as ``centre, shape = ellipsoid``.

    Attributes
    ----------
    centre : numpy.ndarray
        (6,) sample mean.
    shape : numpy.ndarray
        (6, 6) shape matrix, N^2, N^2 m, N^2 m^2 entries.
    covariance : numpy.ndarray
        (6, 6) sample covariance.
    confidence : float
    radius2 : float
        chi2.ppf(confidence, 6).
    """

    centre: np.ndarray
    shape: np.ndarray
    covariance: np.ndarray
    confidence: float
    radius2: float
    _inverse: np.ndarray = field(init=False, repr=False, compare=False)  # set in __post_init__

    def __post_init__(self):
        # A degenerate axis (zero variance) gets a tiny floor, so leaving it still counts as out.
        w, v = np.linalg.eigh(0.5 * (self.shape + self.shape.T))
        floor = max(float(w.max(initial=0.0)), 1e-300) * 1e-12
        object.__setattr__(self, "_inverse", (v / np.maximum(w, floor)) @ v.T)

    def __iter__(self):
        yield self.centre
        yield self.shape

    @property
    def semi_axes(self) -> np.ndarray:
        """(6,) semi-axis lengths (square roots of the shape matrix's eigenvalues, ascending)."""
        return np.sqrt(np.clip(np.linalg.eigvalsh(self.shape), 0.0, None))

    def distance2(self, points) -> np.ndarray:
        """(w - c)^T shape^-1 (w - c) for (6,) or (N, 6) points: <= 1 inside."""
        p = np.asarray(points, dtype=float)
        if p.shape[-1:] != (6,):
            raise ValueError(f"Ellipsoid: points must be (6,) or (N, 6), got shape {p.shape}")
        d = p - self.centre
        return np.einsum("...i,ij,...j->...", d, self._inverse, d)

    def contains(self, points) -> np.ndarray:
        """Whether each (6,) point lies in the set: bool, () or (N,)."""
        return self.distance2(points) <= 1.0 + 1e-12

    def to_dict(self) -> dict:
        """JSON-able summary: centre, shape, radius2, confidence, semi-axes."""
        return {"confidence": self.confidence, "radius2": self.radius2, "centre": self.centre.tolist(),
                "shape": self.shape.tolist(), "semi_axes": self.semi_axes.tolist()}


@dataclass(frozen=True)
class AR1NoiseModel:
    """Bias plus per-axis first-order autoregressive (coloured) noise.

        w_k = bias + n_k,    n_k = phi * n_{k-1} + e_k,    e_k ~ N(0, innovation_std^2)

    per axis, sampled every ``dt``. The innovations may be correlated across axes
    (``innovation_corr``), which keeps e.g. a force-torque coupling in fresh realizations; the
    per-axis statistics (std, phi) do not depend on it.

    Attributes
    ----------
    bias : numpy.ndarray
        (6,) mean.
    phi : numpy.ndarray
        (6,) AR(1) coefficient per axis (least squares on consecutive sample pairs).
    innovation_std : numpy.ndarray
        (6,) standard deviation of e_k.
    dt : float
        Sample period the model was fitted at, s.
    innovation_corr : numpy.ndarray
        (6, 6) correlation of the innovations across axes.
    phi_stderr : numpy.ndarray
        (6,) standard error of phi, sqrt((1 - phi^2) / n_pairs).
    n_pairs : int
        Number of consecutive pairs used in the fit.
    """

    bias: np.ndarray
    phi: np.ndarray
    innovation_std: np.ndarray
    dt: float
    innovation_corr: np.ndarray = field(default_factory=lambda: np.eye(6))
    phi_stderr: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    n_pairs: int = 0

    def __post_init__(self):
        for name in ("bias", "phi", "innovation_std"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (6,) or not np.all(np.isfinite(v)):
                raise ValueError(f"AR1NoiseModel.{name}: expected 6 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        if np.any(self.innovation_std < 0):
            raise ValueError(f"AR1NoiseModel.innovation_std: must be >= 0, got {self.innovation_std}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"AR1NoiseModel.dt: must be finite and > 0, got {self.dt!r}")
        corr = np.asarray(self.innovation_corr, dtype=float)
        if corr.shape != (6, 6) or not np.all(np.isfinite(corr)):
            raise ValueError(f"AR1NoiseModel.innovation_corr: expected a finite (6, 6) matrix, got shape {corr.shape}")
        object.__setattr__(self, "innovation_corr", corr)
        object.__setattr__(self, "phi_stderr", np.asarray(self.phi_stderr, dtype=float))

    @property
    def stationary(self) -> np.ndarray:
        """(6,) whether |phi| < 1 (the noise has a stationary distribution)."""
        return np.abs(self.phi) < 1.0

    @property
    def std(self) -> np.ndarray:
        """(6,) stationary standard deviation innovation_std / sqrt(1 - phi^2) (inf if |phi| >= 1)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            s = self.innovation_std / np.sqrt(1.0 - self.phi ** 2)
        return np.where(self.stationary, s, np.inf)

    @property
    def correlation_time(self) -> np.ndarray:
        """(6,) time for the autocorrelation to fall to 1/e, s: -dt / ln(phi) (0 if phi <= 0, inf if phi >= 1)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = -self.dt / np.log(np.clip(self.phi, 1e-300, None))
        return np.where(self.phi <= 0, 0.0, np.where(self.phi >= 1, np.inf, tc))

    @property
    def innovation_cov(self) -> np.ndarray:
        """(6, 6) innovation covariance."""
        s = self.innovation_std
        return self.innovation_corr * np.outer(s, s)

    def at_dt(self, dt: float) -> "AR1NoiseModel":
        """Return the same process seen at another sample period.

        For 0 < phi < 1 the discrete AR(1) is a sampled Ornstein-Uhlenbeck process, so
        phi' = phi^(dt'/dt) and the stationary std is kept. Axes with phi <= 0 have no continuous
        equivalent and become white (phi' = 0) at a different period, std kept; axes with
        phi >= 1 (a random walk) scale the innovation std by sqrt(dt'/dt).
        """
        dt = float(dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"AR1NoiseModel.at_dt: dt must be finite and > 0, got {dt!r}")
        if math.isclose(dt, self.dt, rel_tol=1e-9):
            return self
        ratio = dt / self.dt
        phi = np.where(self.phi > 0, np.clip(self.phi, 0.0, None) ** ratio, 0.0)
        phi = np.where(self.phi >= 1, self.phi, phi)
        std = self.std
        with np.errstate(invalid="ignore"):
            innov = np.where(self.stationary, std * np.sqrt(1.0 - phi ** 2), self.innovation_std * np.sqrt(ratio))
        return AR1NoiseModel(self.bias, phi, innov, dt, self.innovation_corr, self.phi_stderr, self.n_pairs)

    def sample(self, n: int, dt: float | None = None, rng: np.random.Generator | int | None = None, *,
               correlated: bool = True) -> np.ndarray:
        """Return a fresh realization: (n, 6) values bias + noise every ``dt`` seconds.

        Starts from the stationary distribution (axes with |phi| >= 1 start at the bias), so the
        whole series has the fitted statistics.

        Parameters
        ----------
        n : int
            Number of samples.
        dt : float, optional
            Sample period, s; default the fitted one (see ``at_dt`` for another).
        rng : numpy.random.Generator or int, optional
            Random stream or seed (default: a fresh unseeded generator).
        correlated : bool
            Draw innovations with the fitted cross-axis correlation (else independent per axis).

        Returns
        -------
        numpy.ndarray
            (n, 6).
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"AR1NoiseModel.sample: n must be an integer >= 0, got {n!r}")
        model = self if dt is None else self.at_dt(dt)
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        corr = model.innovation_corr if correlated else np.eye(6)
        s = model.innovation_std
        L = _psd_sqrt(corr * np.outer(s, s))
        if n == 0:
            return np.zeros((0, 6))
        e = rng.standard_normal((int(n), 6)) @ L.T
        # Stationary covariance of the vector process: C_ij / (1 - phi_i phi_j).
        phi = np.where(model.stationary, model.phi, 0.0)
        cov0 = (corr * np.outer(s, s)) / (1.0 - np.outer(phi, phi))
        cov0[~model.stationary, :] = 0.0
        cov0[:, ~model.stationary] = 0.0
        e[0] = _psd_sqrt(cov0) @ rng.standard_normal(6)
        noise = np.column_stack([signal.lfilter([1.0], [1.0, -model.phi[j]], e[:, j]) for j in range(6)])
        return model.bias + noise

    def wrench_part(self) -> "AR1NoiseModel":
        """Return the part a low level can produce as a wrench: the bias, and the noise of axes with phi > 0.

        A wrench the rotors make passes through their lag, so it is correlated from one sample
        to the next; an axis whose identified error is not (phi <= 0) is the FT sensor's noise
        in F_meas - F_est, not a wrench: its noise is dropped (phi, innovation std 0), its bias
        kept. The synthesis's disturbance model uses the same rule (:func:`wrench_axes`).
        """
        keep = wrench_axes(self.phi)
        return AR1NoiseModel(self.bias, np.where(keep, self.phi, 0.0), np.where(keep, self.innovation_std, 0.0),
                             self.dt, self.innovation_corr, self.phi_stderr, self.n_pairs)

    def to_dict(self) -> dict:
        """JSON-able parameters."""
        return {"dt": self.dt, "bias": self.bias.tolist(), "phi": self.phi.tolist(),
                "phi_stderr": self.phi_stderr.tolist(), "innovation_std": self.innovation_std.tolist(),
                "std": self.std.tolist(), "correlation_time_s": self.correlation_time.tolist(),
                "innovation_corr": self.innovation_corr.tolist(), "n_pairs": self.n_pairs}


def wrench_axes(phi) -> np.ndarray:
    """Return which axes of an identified AR(1) error are a wrench on the vehicle: those with phi > 0.

    Examples
    --------
    >>> wrench_axes([0.9, 0.88, 0.53, -0.15, -0.2, 0.85]).tolist()
    [True, True, True, False, False, True]
    """
    return np.asarray(phi, dtype=float) > 0


# --- the estimator -------------------------------------------------------------------------


def _axis_mask(mask) -> np.ndarray | None:
    if isinstance(mask, str):
        if mask == "all":
            return all_axes()
        if mask == "planar":
            return planar_axes()
        raise ValueError(f"mask: expected 'all', 'planar' or 6 booleans, got {mask!r}")
    return mask


class IdentifiedUncertainty:
    """The paper's identified uncertainty F_unc, tau_unc at the nominal CoM in B, and its sets.

    Estimator-style: construct with the sample-selection options, ``fit(log)`` (or
    ``fit_series(t, values)`` for a series already computed), then read the attributes and
    derive sets (``bounds``, ``ellipsoid``, ``noise_model``) or simulator inputs
    (``to_wrench_uncertainty``, ``save_csv``).

        F_unc = F_meas - F_est,   tau_unc = tau_meas + F_meas x p_ft - tau_est,   p_ft = (0, 0, -h_ft)

    with F_meas, tau_meas the FT sensor (``ft_*``) and F_est, tau_est the low-level estimate
    (``est_*``).

    Parameters
    ----------
    in_contact : bool, array_like of bool, or None
        True: use only the samples where the vehicle is in contact (``contact_samples``, the
        paper's "when the system is in contact"); a (T,) bool array: exactly those samples;
        None or False: every sample.
    delta_F : float
        Contact margin, N.
    wheels : {"any", "all"}
        Contact with one wheel, or full contact (see ``contact_samples``).
    settle : float
        Drop the first ``settle`` seconds after each onset of the selection (contact impacts,
        during which the estimator's transient dominates F_unc), s. 0 (default) keeps every
        selected sample, as the paper does.

    Attributes
    ----------
    t : numpy.ndarray
        (n,) times of the samples used, s.
    values : numpy.ndarray
        (n, 6) uncertainty at those samples: f_x, f_y, f_z (N), tau_x, tau_y, tau_z (N m).
    mask : numpy.ndarray
        (T,) bool over the log's samples: which were used.
    t_log, values_log : numpy.ndarray
        (T,) and (T, 6): the series over the whole log (before selection).
    contact_rule : str
        How the samples were selected.
    dt : float
        Median sample period of the samples used, s.
    n_samples : int
    """

    def __init__(self, in_contact: Any = True, *, delta_F: float = DELTA_F, wheels: str = "any",
                 settle: float = 0.0):
        if wheels not in ("any", "all"):
            raise ValueError(f"IdentifiedUncertainty: wheels must be 'any' or 'all', got {wheels!r}")
        if not (np.isfinite(settle) and settle >= 0):
            raise ValueError(f"IdentifiedUncertainty: settle must be finite and >= 0, got {settle!r}")
        self.in_contact = in_contact
        self.delta_F = float(delta_F)
        self.wheels = wheels
        self.settle = float(settle)
        self._fitted = False

    def __repr__(self) -> str:
        if not self._fitted:
            return f"IdentifiedUncertainty(in_contact={self.in_contact!r}, unfitted)"
        return f"IdentifiedUncertainty(n_samples={self.n_samples}, rule={self.contact_rule!r})"

    # --- fitting ---------------------------------------------------------------------------
    def fit(self, log: Log) -> "IdentifiedUncertainty":
        """Compute the series from a log with ``ft_*`` and ``est_*`` channels and select samples.

        Raises
        ------
        LogError
            If the log lacks any ``ft_*`` or ``est_*`` column (the message names them).
        ValueError
            If no sample is selected.
        """
        if not isinstance(log, Log):
            raise TypeError(f"IdentifiedUncertainty.fit: expected a Log, got {type(log).__name__}")
        log.require(*_FT, *_EST, analysis=_ANALYSIS)
        ft_offset = float(log.geometry.ft_offset)
        series = ft_wrench_at_com(log.wrench("ft"), ft_offset) - log.wrench("est")
        ic = self.in_contact
        if ic is True:
            mask, rule = contact_samples(log, self.delta_F, self.wheels)
        elif ic is None or ic is False:
            mask, rule = np.ones(log.n_samples, dtype=bool), "all samples"
        else:
            mask = np.asarray(ic)
            if mask.shape != (log.n_samples,) or mask.dtype.kind not in "bi":
                raise ValueError(f"IdentifiedUncertainty: in_contact mask must be {log.n_samples} booleans "
                                 f"(one per log sample), got shape {mask.shape} dtype {mask.dtype}")
            mask, rule = mask.astype(bool), "mask given by the caller"
        if self.settle > 0:
            mask = _drop_after_onsets(log.t, mask, self.settle)
            rule += f"; first {self.settle:g} s after each onset dropped"
        if not mask.any():
            where = log.path if log.path is not None else "the log"
            raise ValueError(f"{where}: {_ANALYSIS}: no samples selected (rule: {rule})")
        self._set(log.t, series, mask, rule, str(log.path) if log.path is not None else "<in-memory log>",
                  ft_offset)
        return self

    def fit_series(self, t, values, mask=None, *, rule: str = "series given by the caller",
                   source: str = "<series>") -> "IdentifiedUncertainty":
        """Use an already computed (T, 6) series, optionally restricted by a (T,) bool ``mask``."""
        t, v = _check_values("IdentifiedUncertainty.fit_series", t, values)
        m = np.ones(t.size, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if m.shape != t.shape:
            raise ValueError(f"IdentifiedUncertainty.fit_series: mask must have shape {t.shape}, got {m.shape}")
        if not m.any():
            raise ValueError("IdentifiedUncertainty.fit_series: no samples selected")
        self._set(t, v, m, rule, source, None)
        return self

    @classmethod
    def read_csv(cls, path: str | os.PathLike) -> "IdentifiedUncertainty":
        """Load a series written by ``save_csv`` (header ``t,f_x,f_y,f_z,tau_x,tau_y,tau_z``)."""
        path = Path(path)
        with path.open(encoding="utf-8") as fh:
            header = fh.readline().strip()
        if header != CSV_HEADER:
            raise ValueError(f"{path}: expected the header {CSV_HEADER!r}, got {header!r}")
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        return cls(None).fit_series(data[:, 0], data[:, 1:], rule=f"series read from {path.name}", source=str(path))

    def _set(self, t, series, mask, rule, source, ft_offset) -> None:
        self.t_log = np.array(t, dtype=float)
        self.values_log = np.array(series, dtype=float)
        self.mask = np.array(mask, dtype=bool)
        self.t = self.t_log[self.mask]
        self.values = self.values_log[self.mask]
        self.contact_rule, self.source, self.ft_offset = rule, source, ft_offset
        self.dt = float(np.median(np.diff(self.t))) if self.t.size > 1 else float("nan")
        self._noise: AR1NoiseModel | None = None
        self._fitted = True

    def _check(self) -> None:
        if not self._fitted:
            raise RuntimeError("IdentifiedUncertainty: not fitted yet; call fit(log) or fit_series(t, values)")

    @property
    def n_samples(self) -> int:
        """The number of samples."""
        self._check()
        return int(self.t.size)

    # --- statistics ------------------------------------------------------------------------
    @property
    def bias(self) -> np.ndarray:
        """(6,) mean of the samples used."""
        self._check()
        return self.values.mean(axis=0)

    @property
    def std(self) -> np.ndarray:
        """(6,) standard deviation of the samples used (ddof = 1 where possible)."""
        self._check()
        return self.values.std(axis=0, ddof=1 if self.n_samples > 1 else 0)

    def bounds(self, quantile: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis box (lower, upper), each (6,).

        Parameters
        ----------
        quantile : float, optional
            None: the sample min and max (the box holds every sample). q in (0, 0.5): the q and
            1 - q quantiles.
        """
        self._check()
        if quantile is None:
            return self.values.min(axis=0), self.values.max(axis=0)
        q = float(quantile)
        if not 0.0 < q < 0.5:
            raise ValueError(f"bounds: quantile must be in (0, 0.5) (lower tail), got {quantile!r}")
        return np.quantile(self.values, q, axis=0), np.quantile(self.values, 1.0 - q, axis=0)

    def ellipsoid(self, confidence: float = 0.99) -> Ellipsoid:
        """Ellipsoid from the sample mean and covariance scaled by chi2.ppf(confidence, 6)."""
        self._check()
        c = float(confidence)
        if not 0.0 < c < 1.0:
            raise ValueError(f"ellipsoid: confidence must be in (0, 1), got {confidence!r}")
        cov = np.atleast_2d(np.cov(self.values, rowvar=False)) if self.n_samples > 1 else np.zeros((6, 6))
        r2 = float(stats.chi2.ppf(c, df=6))
        return Ellipsoid(self.bias, r2 * cov, cov, c, r2)

    def _pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Return indices (i, i + 1) into ``t`` of consecutive samples (no gap between them)."""
        if self.t.size < 2:
            return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        ok = np.flatnonzero(np.diff(self.t) <= _GAP_FACTOR * self.dt)
        return ok, ok + 1

    def noise_model(self) -> AR1NoiseModel:
        """Bias plus per-axis AR(1) noise, fitted by least squares on consecutive sample pairs.

        With n = w - bias: phi = sum n_k n_{k-1} / sum n_{k-1}^2 over pairs with no gap between
        them (a gap is more than 1.5 median periods); the innovation std is that of the
        residuals n_k - phi n_{k-1}.

        Raises
        ------
        ValueError
            With fewer than 3 consecutive pairs.
        """
        self._check()
        if self._noise is not None:
            return self._noise
        i, j = self._pairs()
        if i.size < 3:
            raise ValueError(f"noise_model: needs at least 3 pairs of consecutive samples, got {i.size}")
        bias = self.bias
        prev, cur = self.values[i] - bias, self.values[j] - bias
        den = (prev * prev).sum(axis=0)
        phi = np.where(den > 0, (prev * cur).sum(axis=0) / np.where(den > 0, den, 1.0), 0.0)
        resid = cur - phi * prev
        innov = np.sqrt((resid ** 2).sum(axis=0) / max(i.size - 1, 1))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = np.corrcoef(resid, rowvar=False)
        bad = ~np.isfinite(corr)
        corr[bad] = 0.0
        np.fill_diagonal(corr, 1.0)
        stderr = np.sqrt(np.clip(1.0 - phi ** 2, 0.0, None) / i.size)
        self._noise = AR1NoiseModel(bias, phi, innov, self.dt, corr, stderr, int(i.size))
        return self._noise

    def gridded(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the samples used on a regular grid of period ``dt`` from the first one, NaN in gaps.

        Returns
        -------
        t_grid : (m,), values_grid : (m, 6)
        """
        self._check()
        k = np.rint((self.t - self.t[0]) / self.dt).astype(int) if self.t.size > 1 else np.zeros(1, dtype=int)
        grid = np.full((int(k[-1]) + 1, 6), np.nan)
        grid[k] = self.values
        return self.t[0] + self.dt * np.arange(grid.shape[0]), grid

    def autocorrelation(self, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
        """(lags in s (max_lag + 1,), autocorrelation (max_lag + 1, 6)) of the samples used, gaps respected."""
        _, grid = self.gridded()
        return self.dt * np.arange(int(max_lag) + 1), autocorrelation(grid, max_lag)

    # --- outputs ---------------------------------------------------------------------------
    def to_wrench_uncertainty(self, kind: str = "series", mask=None, seed: int = 0, *,
                              quantile: float | None = None, bounded_kind: str = "uniform-constant",
                              duration: float | None = None, dt: float | None = None,
                              t0: float | None = None, interpolation: str = "linear",
                              outside: str = "hold") -> WrenchUncertainty:
        """Return a ``WrenchUncertainty`` for the simulator.

        It subtracts its masked value from the commanded wrench (the paper's f^sim = f - F_unc).

        Parameters
        ----------
        kind : {"series", "constant", "bounded", "ar1", "ar1-wrench"}
            ``series``: the identified samples, interpolated in time (the paper's resampling).
            ``constant``: the bias. ``bounded``: a member of ``bounds(quantile)`` drawn from
            ``seed`` (``bounded_kind`` as in ``WrenchUncertainty.bounded``). ``ar1``: a fresh
            realization of ``noise_model()`` drawn from ``seed``, lasting ``duration``
            (default: the span of the samples used) at period ``dt`` (default: the fitted one).
            ``ar1-wrench``: the same of ``noise_model().wrench_part()`` (bias on every axis, noise
            only where it is correlated one sample apart).
        mask : array_like of 6 bool, "all", "planar", or None
            Axes injected (None: all six).
        seed : int
            For ``bounded`` and ``ar1``.
        t0 : float, optional
            ``series``: shift the series so its first sample is at ``t0`` (default: keep the
            log's times). ``ar1``: start time of the realization (default 0).
        interpolation, outside : str
            As in ``WrenchUncertainty.series`` (``series`` and ``ar1``).
        """
        self._check()
        mask = _axis_mask(mask)
        if kind == "series":
            t = self.t if t0 is None else self.t - self.t[0] + float(t0)
            return WrenchUncertainty.series(t, self.values, interpolation, outside, mask=mask)
        if kind == "constant":
            return WrenchUncertainty.constant(self.bias, mask=mask)
        if kind == "bounded":
            lower, upper = self.bounds(quantile)
            return WrenchUncertainty.bounded(lower, upper, seed=seed, kind=bounded_kind, mask=mask)
        if kind in ("ar1", "ar1-wrench"):
            model = self.noise_model() if kind == "ar1" else self.noise_model().wrench_part()
            period = model.dt if dt is None else float(dt)
            span = float(self.t[-1] - self.t[0]) if duration is None else float(duration)
            if not (np.isfinite(span) and span >= 0 and np.isfinite(period) and period > 0):
                raise ValueError(f"to_wrench_uncertainty: duration must be >= 0 and dt > 0, got {span!r}, {period!r}")
            n = int(math.floor(span / period + 1e-9)) + 1
            rng = np.random.default_rng([int(seed), zlib.crc32(b"AR1NoiseModel")])
            times = (0.0 if t0 is None else float(t0)) + period * np.arange(n)
            return WrenchUncertainty.series(times, model.sample(n, period, rng), interpolation, outside, mask=mask)
        raise ValueError("to_wrench_uncertainty: kind must be 'series', 'constant', 'bounded', 'ar1' or 'ar1-wrench', "
                         f"got {kind!r}")

    def save_csv(self, path: str | os.PathLike) -> Path:
        """Write ``t`` and the six columns (header ``t,f_x,f_y,f_z,tau_x,tau_y,tau_z``) as CSV.

        The layout the scenario key ``uncertainty.file`` reads. Floats are written round-trip
        exact.
        """
        self._check()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savetxt(path, np.column_stack([self.t, self.values]), fmt="%.17g", delimiter=",",
                   header=CSV_HEADER, comments="", encoding="utf-8")
        return path

    def to_dict(self, confidence: float = 0.99) -> dict:
        """Return a JSON-able summary of the identified uncertainty.

        Per-axis mean, std, min, max, quantiles and AR(1) parameters; the min/max and 1-99 %
        bounds; the ellipsoid with its empirical coverage; the AR(1) model.
        """
        self._check()
        v = self.values
        qs = np.quantile(v, QUANTILES, axis=0)
        try:
            noise = self.noise_model()
        except ValueError:
            noise = None
        per_axis = {}
        for j, axis in enumerate(AXES):
            row = {"mean": float(v[:, j].mean()), "std": float(self.std[j]), "min": float(v[:, j].min()),
                   "max": float(v[:, j].max())}
            row.update({f"q{round(100 * q):02d}": float(qs[k, j]) for k, q in enumerate(QUANTILES)})
            if noise is not None:
                row.update(phi=float(noise.phi[j]), phi_stderr=float(noise.phi_stderr[j]),
                           innovation_std=float(noise.innovation_std[j]), ar1_std=float(noise.std[j]),
                           correlation_time_s=float(noise.correlation_time[j]))
            per_axis[axis] = row
        ell = self.ellipsoid(confidence)
        lo, hi = self.bounds()
        qlo, qhi = self.bounds(0.01)
        return {
            "axes": list(AXES),
            "n_samples": self.n_samples,
            "n_log_samples": int(self.t_log.size),
            "dt_s": self.dt,
            "contact_rule": self.contact_rule,
            "per_axis": per_axis,
            "bounds": {"lower": lo.tolist(), "upper": hi.tolist(), "lower_q01": qlo.tolist(),
                       "upper_q99": qhi.tolist()},
            "ellipsoid": {**ell.to_dict(), "empirical_coverage": float(ell.contains(v).mean())},
            "ar1": noise.to_dict() if noise is not None else None,
        }


def identify(log: Log, in_contact: Any = True, *, delta_F: float = DELTA_F, wheels: str = "any",
             settle: float = 0.0) -> IdentifiedUncertainty:
    """Identify the uncertainty of a log: ``IdentifiedUncertainty(in_contact, ...).fit(log)``.

    Parameters
    ----------
    log : Log
        With ``ft_*`` and ``est_*`` columns.
    in_contact : bool, array_like of bool, or None
        True (default): in-contact samples only (rule in ``contact_samples``); a (T,) mask; or
        None/False for every sample.
    delta_F : float
        Contact margin, N.
    wheels : {"any", "all"}
        One wheel or every wheel in contact.
    settle : float
        Drop the first ``settle`` s after each onset of the selection (default 0: keep all).

    Returns
    -------
    IdentifiedUncertainty
    """
    return IdentifiedUncertainty(in_contact, delta_F=delta_F, wheels=wheels, settle=settle).fit(log)
