"""The lateral-force ramp of the MuJoCo peer tests, spatial and planar (not a test module)."""

import numpy as np


def lateral_ramp(plant, wrench_of, gravity, dt, rate, t0, f_max):
    """Where a growing lateral force unloads a wheel, and where it lifts one.

    ``plant`` steps from rest under ``gravity(x)`` (its gravity compensation) plus
    ``wrench_of(f)``, the lateral force f growing at ``rate`` N/s after ``t0`` s of settling
    under the push, up to ``f_max``. Returns (f, wheel) where a wheel's normal force first drops
    below 1 N, (f, wheel) where a wheel first lifts off (None if none does), and the largest f
    with every wheel still in contact before that.
    """
    x = plant.resting_state(standoff=-1e-5)
    below_1N = lift = None
    all_in_contact_until = 0.0
    for k in range(int((t0 + f_max / rate) / dt)):
        f = max(0.0, (k * dt - t0) * rate)
        x, info = plant.step(x, gravity(x) + wrench_of(f), k)
        if k * dt <= t0:  # settling under the push
            continue
        if below_1N is None and info.normal_forces.min() < 1.0:
            below_1N = (f, int(np.argmin(info.normal_forces)))
        if lift is None:
            if np.any(info.mode == 0):
                lift = (f, int(np.flatnonzero(info.mode == 0)[0]))
            else:
                all_in_contact_until = f
    return below_1N, lift, all_in_contact_until
