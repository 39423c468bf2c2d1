"""The generated C controller with the extended law on: the terms act, and C equals the reference."""

import numpy as np
import pytest

from symslide.codegen import layout
from symslide.codegen.reference import reference_step_many
from symslide.codegen.verify import adversarial_cases, compare_outputs, param_sets
from symslide.model.compiled import compiler_available

pytestmark = pytest.mark.skipif(not compiler_available(), reason="no C compiler")

EXTENSION = ("k_n_recovery", "k_rate", "k_In", "mu_hat", "slide_speed_eps", "hysteresis")


@pytest.fixture(scope="module")
def lib():
    from symslide.codegen.bindings import load_library

    return load_library()


@pytest.mark.parametrize("n", [2, 3, 4])
def test_random_set_turns_the_extension_on_and_c_matches_the_reference(lib, n):
    rng = np.random.default_rng(11)
    sets = dict(param_sets(n, rng))
    params, base = sets["random"], sets["defaults"]
    assert all(np.any(params[k] != base[k]) for k in EXTENSION)
    meas, state = adversarial_cases(params, 1500, rng)
    c_state = lib.new_state()
    lib.init(c_state, params)
    c_out = lib.step_many(c_state, meas, state)
    cmp = compare_outputs(c_out, reference_step_many(params, meas, state))
    assert cmp["max_abs_error"] <= 1e-12 and cmp["mode_mismatches"] == 0
    # The same cases with the extension at the paper's law: the torques and the contact flags differ.
    paper = dict(params, k_n_recovery=params["k_n"].copy(), k_rate=np.zeros(1), k_In=np.zeros(1),
                 mu_hat=np.zeros(1), hysteresis=np.zeros(1))
    lib.init(c_state, paper)
    p_out = lib.step_many(c_state, meas, state)
    sl = layout.offsets(layout.OUTPUTS)
    finite = np.all(np.isfinite(c_out[:, sl["wrench"]]), axis=1)
    changed = np.abs(c_out[finite, sl["wrench"]][:, 3:5] - p_out[finite, sl["wrench"]][:, 3:5]).max(axis=1) > 1e-9
    assert changed.mean() > 0.3, changed.mean()
    assert np.any(c_out[:, sl["contact_mask"]] != p_out[:, sl["contact_mask"]])  # the hysteresis band acts


def test_c_state_carries_the_e_n_integral_and_the_flags(lib):
    from test_control_extended import _meas  # the same hand-made measurements

    from symslide.codegen.bindings import GeneratedController
    from symslide.control import Gains, NormalForceController
    from symslide.geometry import three_wheel

    gains = Gains(k_In=1.0, hysteresis=0.5)
    c = GeneratedController(three_wheel(), gains=gains, library=lib)
    py = NormalForceController(three_wheel(), gains=gains)
    for p in [(4.0, 3.0, 5.0)] * 3 + [(1.2, 3.0, 5.0), (0.6, 3.0, 5.0), (0.4, 3.0, 5.0), (1.2, 3.0, 5.0)]:
        a, b = c(_meas(p)), py(_meas(p))
        np.testing.assert_array_equal(a.wrench, b.wrench)
        assert a.contact_mask == b.contact_mask and a.mode == b.mode
    assert b.contact_mask == 6  # 1.2 N after unloading at 0.4 N: below delta_F + band, still unloaded
