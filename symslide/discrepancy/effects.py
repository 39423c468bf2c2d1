"""The library of candidate effects: each a parametric change of the model configuration.

Every effect names parameters with physical units, says which knob of the window predictor
(:class:`~symslide.discrepancy.replay.Knobs`) each parameter sets, how the fit scales it, its
admissible range, and how the fitted value is written into a model configuration (a scenario key
of the simulator where one exists, else the ``[discrepancy]`` table that
:func:`~symslide.discrepancy.replay.closed_loop` applies). Effect names are fixed (scripts rely
on them): ``com_offset``, ``force_scale``, ``force_bias``, ``actuator_lag``, ``actuator_delay``,
``contact_stiffness``, ``contact_damping``, ``friction``, ``friction_anisotropy``,
``surface_tilt``, ``pressure_gain``, ``pressure_bias``, ``pressure_delay``, ``mass_error``,
``inertia_error``, ``wheel_distance_error``; and, only where the surface was estimated from a log
in partial contact, the nuisance ``surface_offset``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import ModelConfig

__all__ = ["Parameter", "CandidateEffect", "library", "EFFECT_NAMES", "apply_effects"]


@dataclass(frozen=True)
class Parameter:
    """One parameter of an effect.

    ``knob``: the predictor knob it sets; ``scale``: the fit's unit step (a typical magnitude;
    for ``log`` parameters the fit works on ln(value) and ``scale`` is in that space);
    ``lower``/``upper``: admissible values; ``grid``: coarse values spanning the physically
    plausible range, tried before the local fit where the cost is not convex in the parameter
    (contact stiffness: the transient after each window start depends on the measured
    penetration times the stiffness, and a fit started a factor 2 off can settle in a local
    minimum).
    """

    name: str
    knob: str
    unit: str
    scale: float
    lower: float
    upper: float
    log: bool = False
    grid: tuple = ()  #: coarse start values (physical range) tried before Gauss-Newton; see gauss_newton


@dataclass(frozen=True)
class CandidateEffect:
    """A candidate effect of the library: a name, its parameters, and whether the predictor can fit it."""

    name: str
    parameters: tuple
    description: str
    available: bool = True
    why_not: str = ""
    nuisance_key: str = ""  #: the configuration key that makes it a nuisance when unknown

    @property
    def units(self) -> dict:
        """Parameter name -> SI unit."""
        return {p.name: p.unit for p in self.parameters}


#: Coarse start values of a surface tilt (rad, about 3 and 6 deg): a tilt of a few degrees that the
#: nuisance absorbs from zero (a softer, more damped board) is found from one of them.
TILT_GRID = (-0.1, -0.05, 0.05, 0.1)

#: Coarse start values of a surface offset (m): a loaded wheel's penetration into a board, from a
#: stiff one (1 mm) to a soft one (8 mm), and the other side.
OFFSET_GRID = (-0.002, 0.001, 0.002, 0.004, 0.008)

EFFECT_NAMES = ("com_offset", "force_scale", "force_bias", "actuator_lag", "actuator_delay",
                "contact_stiffness", "contact_damping", "friction", "friction_anisotropy", "surface_tilt",
                "pressure_gain", "pressure_bias", "pressure_delay", "mass_error", "inertia_error",
                "wheel_distance_error")


def library(planar: bool, n_wheels: int, max_pressure_delay: float = 0.02,
            wheel_distance: float | None = None, surface_offset: bool = False) -> dict[str, CandidateEffect]:
    """Return the candidate effects for a planar or spatial model with ``n_wheels`` wheels.

    Planar models have no y axis (CoM y, force y, tilt about x) and no lateral friction
    (anisotropy); those parameters are left out, and ``friction_anisotropy`` is unavailable.
    ``wheel_distance`` (the model's r_d, m) bounds the wheel-distance error: the true r_d is
    kept above half the nominal one (default bound: -0.05 m). ``surface_offset`` adds the
    ``surface_offset`` nuisance (the surface's position along its normal, configuration key
    ``surface.offset``): the workflow asks for it where the surface was estimated from a log in
    partial contact (:func:`~symslide.discrepancy.base.config_from_log`), whose contact points
    give the plane only up to the loaded wheels' penetration into it.
    """
    wd_lower = -0.05 if wheel_distance is None else max(-0.05, -0.5 * float(wheel_distance))
    axes = "xz" if planar else "xyz"
    P, E = Parameter, CandidateEffect
    wheels = range(1, n_wheels + 1)
    effects = [
        E("com_offset", tuple(P(a, f"com_{a}", "m", 0.01, -0.1, 0.1) for a in axes),
               "true centre of mass in B, relative to the nominal one"),
        E("force_scale", tuple(P(a, f"fscale_{a}", "1", 0.05, 0.5, 1.5) for a in axes),
               "force produced / force commanded, per body axis"),
        E("force_bias", tuple(P(a, f"fbias_{a}", "N", 0.5, -20.0, 20.0) for a in axes),
               "force produced - scale x force commanded, per body axis"),
        E("actuator_lag", (P("tau", "lag_tau", "s", 0.01, 0.0, 0.2),),
               "first-order time constant of the produced wrench"),
        E("actuator_delay", (P("delay", "delay", "s", 0.005, 0.0, 0.1),),
               "transport delay of the commanded wrench"),
        E("contact_stiffness", (P("stiffness", "stiffness", "N/m", 0.3, 1e2, 1e6, log=True,
                                                  grid=(1e3, 2e3, 5e3, 1e4, 2e4, 5e4, 1e5)),),
               "normal stiffness per wheel (compliant contact)", nuisance_key="contact.stiffness"),
        E("contact_damping", (P("damping", "damping", "N s/m", 0.3, 1.0, 1e3, log=True,
                                                grid=(10.0, 30.0, 100.0, 300.0)),),
               "normal damping per wheel (compliant contact)", nuisance_key="contact.damping"),
        E("friction", (P("mu", "mu", "1", 0.02, 0.0, 1.0, grid=(0.02, 0.05, 0.1, 0.2, 0.4)),),
               "effective Coulomb coefficient along the rolling direction", nuisance_key="contact.mu_roll"),
        E("friction_anisotropy", (P("ratio", "mu_ratio", "1", 0.3, 0.0, 20.0),),
               "lateral / rolling friction coefficient",
               available=not planar, why_not="the planar model has no lateral friction"),
        E("surface_tilt", tuple(P(f"about_{a}", f"tilt_{a}", "rad", 0.01, -0.3, 0.3, grid=TILT_GRID)
                                     for a in ("y",) if planar) if planar else
               tuple(P(f"about_{a}", f"tilt_{a}", "rad", 0.01, -0.3, 0.3, grid=TILT_GRID) for a in "xy"),
               "rotation of the surface normal from the believed one (about x_W, then y_W)"),
        E("pressure_gain", tuple(P(f"wheel_{i}", f"pgain_{i}", "1", 0.05, 0.3, 3.0) for i in wheels),
               "pressure reading / true normal force, per wheel"),
        E("pressure_bias", tuple(P(f"wheel_{i}", f"pbias_{i}", "N", 0.3, -10.0, 10.0) for i in wheels),
               "pressure reading offset, per wheel"),
        E("pressure_delay", (P("delay", "pdelay", "s", 0.005, 0.0, max_pressure_delay),),
               "delay of the pressure readings"),
        E("mass_error", (P("delta", "mass_delta", "kg", 0.1, -2.0, 2.0),),
               "true mass - nominal mass"),
        E("inertia_error", tuple(P(a, f"inertia_{a}", "1", 0.1, -0.8, 2.0)
                                      for a in (("yy",) if planar else ("xx", "yy", "zz"))),
               "relative error of the principal inertias"),
        E("wheel_distance_error", (P("delta", "wheel_delta", "m", 0.005, wd_lower, 0.05),),
               "true wheel distance r_d - nominal (same wheel angles, tip height and rim radius)"),
    ]
    if surface_offset:
        effects.insert(0, E("surface_offset", (P("offset", "surface_offset", "m", 0.001, -0.02, 0.02,
                                                 grid=OFFSET_GRID),),
                            "displacement of the surface along its normal, toward the vehicle",
                            nuisance_key="surface.offset"))
    return {e.name: e for e in effects}


def apply_effects(config: ModelConfig, effects: dict[str, dict[str, float]], nominal_knobs=None) -> ModelConfig:
    """Return the configuration with fitted effects folded in.

    ``effects`` maps effect names to {parameter: value} as reported (absolute knob values; a
    mass error as kg added). Values go to the scenario keys of the simulator where one exists
    (delays rounded to plant steps there, the exact value kept under ``[discrepancy]``; a
    wheel-distance error as ``geometry.wheel_distance`` = nominal + delta); force scale and bias,
    which the simulator has no block for, go to ``[discrepancy]`` only.
    """
    out = config.copy()
    raw = out.raw
    sc = config.scenario()
    n = sc.geometry.n_wheels
    ex = raw.setdefault("discrepancy", {})
    for name, values in effects.items():
        values = {k: float(v) for k, v in values.items()}
        if name == "com_offset":
            c = list(np.asarray(sc.vehicle.com_offset, float))
            for i, a in enumerate("xyz"):
                c[i] = values.get(a, c[i])
            raw.setdefault("vehicle", {})["com_offset"] = c
        elif name == "mass_error":
            raw.setdefault("vehicle", {})["mass"] = float(sc.vehicle.mass + values["delta"])
        elif name == "inertia_error":
            J = np.array(sc.vehicle.inertia, float)
            for i, a in enumerate(("xx", "yy", "zz")):
                J[i, i] *= 1.0 + values.get(a, 0.0)
            raw.setdefault("vehicle", {})["inertia"] = J.tolist()
        elif name == "actuator_lag":
            raw.setdefault("actuator", {})["time_constant"] = values["tau"]
        elif name == "actuator_delay":
            raw.setdefault("actuator", {})["delay_steps"] = int(round(values["delay"] / sc.dt))
            ex[name] = values
        elif name == "contact_stiffness":
            raw.setdefault("contact", {}).update(mode="compliant", stiffness=values["stiffness"])
        elif name == "contact_damping":
            raw.setdefault("contact", {})["damping"] = values["damping"]
        elif name == "friction":
            c = raw.setdefault("contact", {})
            ratio = float(np.mean(sc.contact.per_wheel("mu_lateral", n)) /
                          max(float(np.mean(sc.contact.per_wheel("mu_roll", n))), 1e-12))
            c["mu_roll"], c["mu_lateral"] = values["mu"], values["mu"] * ratio
        elif name == "friction_anisotropy":
            c = raw.setdefault("contact", {})
            c["mu_lateral"] = float(np.mean(sc.contact.per_wheel("mu_roll", n))) * values["ratio"]
        elif name == "surface_tilt":
            rx, ry = values.get("about_x", 0.0), values.get("about_y", 0.0)
            Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
            Ry = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
            nrm = Ry @ Rx @ sc.surface.unit_normal
            point = raw.get("surface", {}).get("point", sc.surface.point)  # an offset folded in before
            raw["surface"] = {"point": list(map(float, point)), "normal": list(map(float, nrm))}
        elif name == "surface_offset":
            surf = raw.get("surface", {})
            nrm = np.asarray(surf.get("normal", sc.surface.unit_normal), float)
            nrm = nrm / np.linalg.norm(nrm)
            point = np.asarray(surf.get("point", sc.surface.point), float) + values["offset"] * nrm
            raw["surface"] = {"point": list(map(float, point)), "normal": list(map(float, nrm))}
        elif name in ("pressure_gain", "pressure_bias"):
            key = "pressure_gain" if name == "pressure_gain" else "pressure_bias"
            base = np.broadcast_to(np.asarray(sc.sensors.get(key, 1.0 if key == "pressure_gain" else 0.0),
                                              float), (n,)).copy()
            for i in range(n):
                base[i] = values.get(f"wheel_{i + 1}", base[i])
            raw.setdefault("sensors", {})[key] = base.tolist()
        elif name == "pressure_delay":
            raw.setdefault("sensors", {})["pressure_delay_steps"] = int(round(values["delay"] / sc.dt))
            ex[name] = values
        elif name == "wheel_distance_error":
            raw.setdefault("geometry", {})["wheel_distance"] = float(sc.geometry.wheel_distance + values["delta"])
        elif name in ("force_scale", "force_bias"):
            ex[name] = values
        else:
            raise ValueError(f"apply_effects: {name!r} cannot be written into a configuration")
    if not ex:
        raw.pop("discrepancy")
    out.source = f"{config.source} + {', '.join(effects) or 'nothing'}"
    out.scenario()
    return out
