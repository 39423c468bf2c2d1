"""The uncertainty sets the synthesis ranges over, each from data or a stated assumption, and their samples."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..sim.contact import damping_for_ratio
from ..uncertainty import wrench_axes
from .closed_loop import THETA, LoopParameters

__all__ = ["UncertaintySets", "Samples", "Disturbance", "identified_wrench"]


#: Quantiles of the identified wrench box (lower q, upper 1 - q).
WRENCH_QUANTILE = 0.005


def identified_wrench(quantile: float = WRENCH_QUANTILE, settle: float = 0.1, period: float = 0.01) -> dict:
    """Bias and per-axis variation bounds of the low-level wrench uncertainty, from the embedded log.

    The paper's identification (F_unc = F_meas - F_est, tau_unc = tau_meas + F_meas x p_ft -
    tau_est) on ``symslide/data/push-and-slide-1.csv``, in contact, touchdown transients dropped.
    """
    from pathlib import Path

    from ..io import read_log
    from ..uncertainty import identify

    path = Path(__file__).resolve().parents[1] / "data" / "push-and-slide-1.csv"
    ident = identify(read_log(path), settle=settle)
    lo, hi = ident.bounds(quantile)
    bias = ident.bias
    ar = ident.noise_model().at_dt(period)
    return {"bias": bias, "half_width": np.maximum(hi - bias, bias - lo), "samples": ident.n_samples,
            "ar_phi": ar.phi, "ar_innovation_cov": ar.innovation_cov, "ar_std": ar.std,
            "quantile": quantile, "source": f"identified from {path.name} ({ident.n_samples} in-contact samples, "
                                              f"{quantile:g}/{1 - quantile:g} quantiles)"}


@dataclass
class Disturbance:
    """The disturbance wrench d (F_unc, tau_unc) at the CoM, in B: a static bias, a bounded part and coloured noise.

    ``bias`` (S, 6) is static; ``half_width`` (S, 6) bounds the part treated as worst case
    (peak-to-peak, l1); ``slide`` (S, 6) is the couple of sliding, constant between reversals of
    the reference acceleration (worst case over one reversal: the step response); ``ar_phi``
    (6,) and ``ar_innovation_cov`` (6, 6) are the AR(1) model d_{k+1} = phi d_k + e_k per
    controller period, treated at 3 sigma (None: no noise part).
    """

    bias: np.ndarray
    half_width: np.ndarray
    slide: np.ndarray  # (S, 6) amplitude of the sliding couple, reversing sign (quasi-static)
    ar_phi: np.ndarray | None = None
    ar_innovation_cov: np.ndarray | None = None


@dataclass
class Samples:
    """Sampled models: theta rows for the sampled loop plus what is structural or scenario-level."""

    theta: np.ndarray  # (S, len(THETA))
    pressure_delay_steps: np.ndarray  # (S,) int
    a_max: np.ndarray  # (S,) m/s^2
    contact_angle_deg: np.ndarray  # (S, 2) initial contact angles about x_B, y_B
    rigid: np.ndarray  # (S,) bool: rigid contact in the certificate (the linear model is compliant)
    push_shortfall: np.ndarray | None = None  # (S,) N: the surface receives f_d - this (None: the wrench bias)

    def __len__(self) -> int:
        return len(self.theta)

    def column(self, name: str) -> np.ndarray:
        """Return one parameter of every sampled model, by its :data:`THETA` name."""
        return self.theta[:, THETA.index(name)]


@dataclass
class UncertaintySets:
    """Ranges of everything the closed loop is uncertain about (SI units), with where each comes from.

    Defaults follow DESIGN.md's parameter table and the identification of the embedded log;
    every range is recorded in the report with its source.
    """

    stiffness: tuple = (1e3, 1e5)  # N/m per wheel, log-uniform
    damping_ratio: tuple = (0.1, 1.0)  # of each wheel's normal mode (mass m / N)
    mu: tuple = (0.04, 0.1)
    mass_scale: tuple = (0.9, 1.1)
    inertia_scale: tuple = (0.8, 1.2)
    com_offset_xy: float = 0.001  # m, half-width of the box in x_B, y_B
    com_offset_z: float = 0.005  # m
    actuator_lag: tuple = (0.01, 0.04)  # s
    pressure_delay_steps: tuple = (0, 3)  # plant steps (ms), inclusive
    pressure_gain: tuple = (0.9, 1.1)
    pressure_bias: tuple = (-0.2, 0.2)  # N
    pressure_noise: float = 0.10  # sigma as a fraction of the reading
    push_force: tuple = (10.0, 15.0)  # N
    a_max: tuple = (0.5, 2.5)  # m/s^2
    contact_angle_deg: tuple = (0.0, 20.0)  # initial contact angle (certificate: recovery included)
    rigid_fraction: float = 0.25  # share of certificate runs with rigid contact
    wrench_bias: tuple = (0.0,) * 6  # N, N m
    wrench_half_width: tuple = (0.0,) * 6
    wrench_ar_phi: tuple | None = None  # AR(1) coefficient per axis at the controller period
    wrench_ar_cov: tuple | None = None  # innovation covariance, 6 x 6 (row-major)
    wrench_model: str = "ar1"  # "ar1": bias + coloured noise at 3 sigma; "bounded": bias + worst-case box
    noise_axes: str = "correlated"  # "correlated": axes with phi > 0 (the rest is FT-sensor noise); "all"
    push_shortfall: tuple | None = None  # N: identified F_unc,z bias range; None: wrench_bias[2] for every model
    sources: dict = field(default_factory=dict)

    @classmethod
    def identified(cls, **overrides) -> "UncertaintySets":
        """Defaults with the wrench uncertainty identified from the embedded virtual experiment."""
        w = identified_wrench()
        sets = cls(wrench_bias=tuple(float(x) for x in w["bias"]),
                   wrench_half_width=tuple(float(x) for x in w["half_width"]),
                   wrench_ar_phi=tuple(float(x) for x in w["ar_phi"]),
                   wrench_ar_cov=tuple(float(x) for x in np.asarray(w["ar_innovation_cov"]).ravel()), **overrides)
        src = w["source"]
        sets.sources = {**cls.default_sources(), "wrench_bias": src, "wrench_half_width": src,
                        "wrench_ar_phi": f"AR(1) fit, {src}", "wrench_ar_cov": f"AR(1) fit, {src}"}
        return sets

    @staticmethod
    def default_sources() -> dict:
        """Return where each set's bounds come from (paper, identification or assumption)."""
        a = "assumption (DESIGN.md: the paper's Simscape contact is unreported)"
        return {
            "stiffness": a, "damping_ratio": a,
            "mu": "assumption (DESIGN.md: effective omniwheel friction); sampled isotropic, "
                  "mu_roll = mu_lateral = mu (the 120 deg layout slides on their mean)",
            "mass_scale": "assumption: +-10 % on the OMAV model's 4.04 kg",
            "inertia_scale": "assumption: +-20 % on the OMAV model's inertia",
            "com_offset_xy": "residual +-1 mm: the identified tau_unc bias already holds the flown vehicle's CoM "
                             "offset (the hint (2.1, -1.1) mm gives m g r_c = (0.044, 0.083) N m, the bias)",
            "com_offset_z": "assumption", "actuator_lag": "assumption around the presets' 20 ms",
            "pressure_delay_steps": "assumption: 0-3 ms sensor latency",
            "pressure_gain": "assumption: +-10 % calibration",
            "pressure_bias": "assumption: +-0.2 N offset", "pressure_noise": "paper: sigma = 10 % of the reading",
            "push_force": "paper: 10 N in the experiments to about 15 N in simulation (the 0.5x push is a "
                          "separate finding in the report)", "a_max": "paper: 1x and 5x of 0.5 m/s^2",
            "contact_angle_deg": "paper: initial contact angles 0-20 deg", "rigid_fraction": "assumption",
            "wrench_bias": "none (use UncertaintySets.identified())", "wrench_half_width": "none",
            "wrench_ar_phi": "none", "wrench_ar_cov": "none",
            "wrench_model": "choice: coloured noise at 3 sigma (ar1) or worst-case box (bounded)",
            "push_shortfall": "the wrench bias's f_z (none sampled: use identify_sets)",
            "noise_axes": "assumption: axes whose identified error is uncorrelated one period apart (phi <= 0) "
                          "are FT-sensor noise, not a wrench on the vehicle",
        }

    def __post_init__(self):
        for key in ("stiffness", "damping_ratio", "mu", "mass_scale", "inertia_scale", "actuator_lag",
                    "pressure_delay_steps", "pressure_gain", "pressure_bias", "push_force", "a_max",
                    "contact_angle_deg"):
            lo, hi = getattr(self, key)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ValueError(f"sets.{key}: expected (low, high) with low <= high, got {getattr(self, key)!r}")
        if self.stiffness[0] <= 0 or self.damping_ratio[0] < 0 or self.mu[0] < 0:
            raise ValueError("sets.stiffness must be > 0; sets.damping_ratio and sets.mu >= 0")
        for key in ("wrench_bias", "wrench_half_width"):
            if len(getattr(self, key)) != 6:
                raise ValueError(f"sets.{key}: six values (f_x, f_y, f_z, tau_x, tau_y, tau_z)")
        if self.push_shortfall is not None and not self.push_shortfall[0] <= self.push_shortfall[1]:
            raise ValueError(f"sets.push_shortfall: expected (low, high) with low <= high, got {self.push_shortfall!r}")
        if self.noise_axes not in ("correlated", "all"):
            raise ValueError(f"sets.noise_axes: 'correlated' or 'all', got {self.noise_axes!r}")
        if self.wrench_model not in ("ar1", "bounded"):
            raise ValueError(f"sets.wrench_model: 'ar1' or 'bounded', got {self.wrench_model!r}")
        if not self.sources:
            self.sources = self.default_sources()

    def to_dict(self) -> dict:
        """Return each bound as plain data with its source."""
        d = asdict(self)
        d.pop("sources")
        return {k: {"value": list(v) if isinstance(v, tuple) else v, "source": self.sources.get(k, "")}
                for k, v in d.items()}

    def scenario_uncertainty(self) -> dict:
        """Return the simulator's ``[uncertainty]`` that draws this set's low-level wrench model afresh per seed.

        The identified wrench of the embedded log as the synthesis models it: bias plus coloured
        noise on the axes that are a wrench (``noise_axes = "correlated"``: ``kind = "ar1-wrench"``;
        ``"all"``: ``"ar1"``), or a member of the identified box (``wrench_model = "bounded"``).
        """
        if self.wrench_model == "bounded":
            return {"source": "identified", "log": "embedded", "kind": "bounded", "quantile": WRENCH_QUANTILE}
        return {"source": "identified", "log": "embedded",
                "kind": "ar1-wrench" if self.noise_axes == "correlated" else "ar1"}

    # --- sampling ---------------------------------------------------------------------------
    def sample(self, n: int, base: LoopParameters, seed: int = 0) -> Samples:
        """N independent models around ``base`` (its structure: geometry, believed vehicle, gains)."""
        rng = np.random.default_rng(seed)
        u = lambda r: rng.uniform(r[0], r[1], n)  # noqa: E731
        N = base.geometry.n_wheels
        theta = np.tile(base.theta(), (n, 1))
        col = {k: i for i, k in enumerate(THETA)}
        k = 10 ** rng.uniform(np.log10(self.stiffness[0]), np.log10(self.stiffness[1]), n)
        mass = base.vehicle.mass * u(self.mass_scale)
        theta[:, col["stiffness"]] = k
        theta[:, col["damping"]] = damping_for_ratio(k, u(self.damping_ratio), mass, N)
        # The set is the measured effective sliding friction; the 120 deg layout slides on
        # (mu_roll + mu_lateral) / 2, so an isotropic law with mu_roll = mu_lateral = mu reproduces it.
        theta[:, col["mu_roll"]] = theta[:, col["mu_lateral"]] = u(self.mu)
        theta[:, col["mass"]] = mass
        inertia = np.asarray(base.vehicle.inertia_entries, float)
        for j, key in enumerate(("J_xx", "J_yy", "J_zz")):
            theta[:, col[key]] = inertia[j] * u(self.inertia_scale)
        theta[:, col["com_x"]] = u((-self.com_offset_xy, self.com_offset_xy))
        theta[:, col["com_y"]] = u((-self.com_offset_xy, self.com_offset_xy))
        theta[:, col["com_z"]] = u((-self.com_offset_z, self.com_offset_z))
        theta[:, col["actuator_lag"]] = u(self.actuator_lag)
        theta[:, col["pressure_gain"]] = u(self.pressure_gain)
        theta[:, col["pressure_bias"]] = u(self.pressure_bias)
        theta[:, col["push_force"]] = u(self.push_force)
        lo, hi = self.pressure_delay_steps
        delays = rng.integers(int(lo), int(hi) + 1, n)
        angles = np.column_stack([u(self.contact_angle_deg), u(self.contact_angle_deg) / 3])
        rigid = rng.uniform(size=n) < self.rigid_fraction
        # Drawn last so that the other columns stay those of the same seed without a shortfall range.
        short = None if self.push_shortfall is None else u(self.push_shortfall)
        return Samples(theta=theta, pressure_delay_steps=delays, a_max=u(self.a_max), contact_angle_deg=angles,
                       rigid=rigid, push_shortfall=short)

    def disturbance(self, samples: Samples, geometry, mu_hat: float = 0.0) -> Disturbance:
        """Return the disturbance wrench d at the CoM, in B, for each sampled model.

        The identified low-level uncertainty (bias; plus its coloured noise, or its worst-case box),
        and the couple of sliding. A lateral force at the CoM (the thrust that accelerates the
        vehicle, the lateral bias and noise of the low level) tips the end-effector only through
        the friction that reacts it at the tip: about the CoM, the normal forces balance
        h e_z x F_fric plus the torques, and |F_fric| <= mu F whatever the lateral load (what
        friction does not react accelerates the vehicle). So the lateral axes enter as one
        friction couple of amplitude h min(m a + |F_unc,lat| (bias + 3 sigma or box), mu F),
        about x_B and y_B, its sign set by the direction of sliding (a reversal is the worst case,
        taken in ``margins`` as a step), and not again as noise or box. Counting them twice (as a
        couple and as noise through the regularized friction of the linear model) would exceed
        the friction bound.

        The push: the identified F_unc,z bias (``push_shortfall`` per model, else the wrench bias)
        is the shortfall of the thrust along z_B, so the surface receives f_d - bias; it enters the
        equilibrium as the static f_z of d, and the friction bound as mu (f_d - bias).

        ``mu_hat`` > 0: the extended law's friction-couple feedforward h mu_hat f_d (e_z x v_hat)
        (it knows the reference f_d, not the true push) cancels that much of the couple; what is
        left reverses with the slide: h |F_fric - mu_hat f_d|. Quasi-static: the feedforward's own
        lag through v_hat's smoothing and the actuator is not in this amplitude.
        """
        S = len(samples)
        bias = np.tile(np.asarray(self.wrench_bias, float), (S, 1))
        if samples.push_shortfall is not None:
            bias[:, 2] = samples.push_shortfall
        half = np.zeros((S, 6))
        lateral_var = np.zeros(S)  # the lateral load's uncertain part, before the friction cap
        if self.wrench_model == "bounded":
            half += np.asarray(self.wrench_half_width, float)
            lateral_var += half[:, :2].max(axis=1)
            half[:, :2] = 0.0
        phi = cov = None
        if self.wrench_model == "ar1" and self.wrench_ar_phi is not None:
            phi = np.asarray(self.wrench_ar_phi, float)
            cov = np.asarray(self.wrench_ar_cov, float).reshape(6, 6)
            if self.noise_axes == "correlated":
                # An error uncorrelated from one controller period to the next (phi <= 0) is not
                # something the rotors produce through their lag: it is the FT sensor's noise in the
                # identification (F_meas - F_est), not a wrench on the vehicle.
                keep = wrench_axes(phi)
                cov = cov * np.outer(keep, keep)
                phi = np.where(keep, phi, 0.0)
            stationary = np.diag(cov)[:2] / np.maximum(1.0 - phi[:2] ** 2, 1e-12)
            lateral_var += 3.0 * np.sqrt(stationary.max())
            lateral = np.array([False, False, True, True, True, True])
            cov = cov * np.outer(lateral, lateral)
            phi = np.where(lateral, phi, 0.0)
        load = samples.column("mass") * samples.a_max + np.abs(bias[:, :2]).max(axis=1) + lateral_var
        push = samples.column("push_force")
        true_push = np.maximum(push - bias[:, 2], 0.0)
        mu = 0.5 * (samples.column("mu_roll") + samples.column("mu_lateral"))  # the effective sliding friction
        reacted = np.minimum(load, mu * true_push)
        slide = np.zeros((S, 6))
        slide[:, 3:5] = geometry.tip_height * np.abs(reacted - mu_hat * push)[:, None]
        return Disturbance(bias, half, slide, phi, cov)
