"""The synthesis's sampled loop with the extended law: the friction-couple feedforward in the linearization.

About the static push the sliding friction is the simulator's regularized Coulomb law,
f_t = -mu F s / sqrt(|s|^2 + eps^2), so a lateral velocity v gives the tip couple
-h mu F v / eps about O_B to first order. The feedforward h mu_hat f_d v / sqrt(|v|^2 + eps_v^2)
linearizes to h mu_hat f_d v / eps_v: with mu_hat = mu, f_d = F and eps_v = eps it cancels the couple's
translational part exactly (what remains comes from the wheels' rotational slip, omega x r).
"""

import numpy as np
import pytest

from symslide.control import Gains
from symslide.geometry import three_wheel
from symslide.synthesis.closed_loop import LoopParameters, SampledLoop

MU, PUSH, EPS = 0.05, 10.0, 0.01


def _loop(**gains):
    p = LoopParameters(geometry=three_wheel(), gains=Gains(**gains), push_force=PUSH, mu=(MU, MU), slip_eps=EPS)
    return p, SampledLoop(p).linearize()[0]


def _peak(L, dt=0.01):
    """Peak over frequency of |G(e^{jw dt})| from the lateral disturbance force (x, y) to e_n."""
    A, B, C = L.A, L.B_d[:, :2], L.C_e
    peak = 0.0
    for w in np.logspace(-1, np.log10(np.pi / dt) - 0.01, 160):
        z = np.exp(1j * w * dt)
        peak = max(peak, float(np.abs(C @ np.linalg.solve(z * np.eye(len(A)) - A, B)).max()))
    return peak


@pytest.fixture(scope="module")
def pair():
    return _loop(), _loop(mu_hat=MU, slide_speed_eps=EPS)


def test_feedforward_gain_in_the_linearization_is_the_couple(pair):
    (p, L0), (_, L1) = pair
    # d tau_y / d v_x of the command, state -> torque: the feedforward adds h mu f_d / eps_v on v_x
    names = L0.state_names
    ix = names.index("v_x")
    h = float(p.geometry.contact_points[:, 2].mean())
    delta = L1.C_tau[1, ix] - L0.C_tau[1, ix]
    assert delta == pytest.approx(h * MU * PUSH / EPS, rel=1e-6)  # 15 N m s/m


def test_feedforward_reduces_the_sliding_couple_response_in_e_n(pair):
    (_, L0), (_, L1) = pair
    assert max(abs(np.linalg.eigvals(L1.A))) < 1.0  # still stable
    g0, g1 = _peak(L0), _peak(L1)
    assert g1 < 0.5 * g0, (g0, g1)  # measured: 0.31 -> 0.11 N per N


def test_integral_state_is_refused_until_the_loop_carries_it():
    with pytest.raises(ValueError, match="k_In"):
        _loop(k_In=1.0)
