"""The compiled closed loop (symslide.loop) against the Python backend (symslide.loop.python).

The Python backend here steps the compiled plant (``plant="compiled"``): the plant's own step is
checked against the Python plant in test_compiled_plant.py (to round-off per step; in closed
loop the Python plant's LCP solutions drift from the compiled ones by up to ~4e-8 m on paper-d,
see the slow test below). What this file checks is the rest of the loop: reference, controller
(the generated C against the casadi law), low level, uncertainty, observer, sensors and their
counter-based noise: the state within 1e-9 and the same contact-mode sequence on every preset,
rigid and compliant, planar and spatial.
"""

import numpy as np
import pytest

from symslide.model.compiled import compile_count, compiler_available
from symslide.sim.noise import CounterNormal, normal_at, stream_key
from symslide.sim.scenario import PRESET_NAMES, load_scenario

pytestmark = pytest.mark.skipif(not compiler_available(), reason="no C compiler")

from symslide.loop import CompiledLoop, kernel_key, simulate, simulate_batch  # noqa: E402
from symslide.loop import compiled as compiled_loop  # noqa: E402

POSE = [f"pos_{c}" for c in "xyz"] + [f"quat_{c}" for c in "wxyz"]
TWIST = [f"vel_{c}" for c in "xyz"] + [f"omega_{c}" for c in "xyz"]


def _agree(a, b, tol=1e-9, columns=1e-7):
    """The state (pose and twist) within ``tol``, the same contact-mask sequence, every other
    column to round-off of its size, the same outcome."""
    assert a.error == b.error
    assert a.log.t.shape == b.log.t.shape
    for c in POSE:
        np.testing.assert_allclose(b.log.data[c], a.log.data[c], rtol=0, atol=tol, err_msg=c)
    for c in TWIST:
        np.testing.assert_allclose(b.log.data[c], a.log.data[c], rtol=0, atol=tol, err_msg=c)
    np.testing.assert_array_equal(b.log.data["contact_mask"], a.log.data["contact_mask"])
    for c in a.log.data:  # every other column (forces, sensors, commands) to round-off of its size
        scale = 1.0 + np.max(np.abs(a.log.data[c]))
        np.testing.assert_allclose(b.log.data[c], a.log.data[c], rtol=0, atol=columns * scale, err_msg=c)
    for key in ("tipover", "full_contact_reached", "detached", "status"):
        assert a.summary[key] == b.summary[key], key


def _duration(sc, slow: bool) -> float:
    # Fast: through the touchdown and the first second of the push; slow: the whole scenario.
    return sc.duration if slow else min(sc.duration, sc.reference.push_start + 1.0)


CASES = [(name, mode) for name in PRESET_NAMES for mode in ("rigid", "compliant")]


@pytest.mark.parametrize("name, mode", CASES)
def test_compiled_loop_is_the_python_loop(name, mode):
    sc = load_scenario(name).replace(contact={"mode": mode})
    d = _duration(sc, slow=False)
    a = simulate(sc, backend="python", plant="compiled", duration=d)
    b = simulate(sc, backend="compiled", duration=d)
    _agree(a, b)


@pytest.mark.slow
@pytest.mark.parametrize("name, mode", CASES)
def test_compiled_loop_is_the_python_loop_over_the_whole_scenario(name, mode):
    sc = load_scenario(name).replace(contact={"mode": mode})
    a = simulate(sc, backend="python", plant="compiled")
    b = simulate(sc, backend="compiled")
    _agree(a, b)


@pytest.mark.slow
def test_against_the_python_plant_the_loop_differs_by_the_plants_round_off():
    sc = load_scenario("paper-d")
    a = simulate(sc, backend="python", plant="symslide", duration=4.0)
    b = simulate(sc, backend="compiled", duration=4.0)
    _agree(a, b, tol=1e-6, columns=1e-5)


def test_impedance_and_an_uncertainty_series_with_lag_delay_and_sensor_errors():
    sc = load_scenario("paper-3wheel").replace(
        controller={"name": "impedance"}, actuator={"time_constant": 0.03, "delay_steps": 4},
        sensors={"pressure_gain": 1.1, "pressure_bias": 0.3, "pressure_time_constant": 0.01,
                 "pressure_delay_steps": 3, "ft_noise": 0.05},
        uncertainty={"source": "bounded", "lower": [-1, -1, -1, -0.1, -0.1, -0.1], "upper": [1, 1, 1, 0.1, 0.1, 0.1],
                     "kind": "random-walk", "axes": "all"})
    a = simulate(sc, backend="python", plant="compiled", duration=4.0)
    b = simulate(sc, backend="compiled", duration=4.0)
    assert a.summary["controller"] == b.summary["controller"] == "impedance"
    _agree(a, b)


def test_a_batch_steps_each_instance_as_alone_and_in_order():
    base = load_scenario("ceiling-push-3wheel")
    scs = [base.replace(scenario={"seed": s}, contact={"stiffness": k}) for s, k in ((0, 1e3), (1, 5e3), (2, 2e4))]
    batch = CompiledLoop(scs, duration=2.5, threads=2).run()
    for sc, res in zip(scs, batch):
        alone = CompiledLoop([sc], duration=2.5, threads=1).run()[0]
        for c in res.log.data:
            np.testing.assert_array_equal(res.log.data[c], alone.log.data[c])
    assert not np.array_equal(batch[0].log.data["fn_1"], batch[1].log.data["fn_1"])
    # the same numbers as arrays per instance, without logs
    loop = CompiledLoop(scs, duration=2.5)
    assert loop.run(results=False) == []
    for b, res in enumerate(batch):
        np.testing.assert_array_equal(loop.arrays_["true_fn_2"][b], res.log.data["true_fn_2"])
    assert loop.steps_.tolist() == [2500] * 3 and not loop.failed_.any()


def _varied(i: int, rng):
    """A 3-wheel scenario with every parameter a sample varies drawn at random."""
    sc = load_scenario("paper-3wheel")
    return sc.replace(
        scenario={"seed": i},
        vehicle={"mass": float(rng.uniform(3.5, 4.5)),
                 "inertia": np.diag(rng.uniform(0.06, 0.18, 3)).tolist(),
                 "com_offset": rng.uniform(-0.003, 0.003, 3).tolist()},
        contact={"mode": str(rng.choice(["rigid", "compliant"])), "stiffness": float(10 ** rng.uniform(3, 5)),
                 "damping": float(rng.uniform(10, 200)), "mu_roll": float(rng.uniform(0.02, 0.1)),
                 "mu_lateral": float(rng.uniform(0.02, 0.1))},
        geometry={"wheel_distance": float(rng.uniform(0.06, 0.12))},
        controller={"k_n": float(rng.uniform(0.05, 1.0)), "tau_max": float(rng.uniform(1.0, 6.0))},
        actuator={"time_constant": float(rng.uniform(0.0, 0.04)), "delay_steps": int(rng.integers(0, 5))},
        sensors={"pressure_gain": float(rng.uniform(0.9, 1.1)), "pressure_bias": float(rng.uniform(-0.3, 0.3)),
                 "pressure_noise": float(rng.uniform(0.0, 0.2)), "pressure_time_constant": float(rng.uniform(0, 0.01)),
                 "pressure_delay_steps": int(rng.integers(0, 4))},
        reference={"push_force": float(rng.uniform(5, 20)), "a_max": float(rng.uniform(0.2, 2.0)),
                   "attitude_error_deg": rng.uniform(-8, 8, 2).tolist()},
        uncertainty={"source": "identified", "log": "embedded", "kind": "series",
                     "scale": float(rng.uniform(0.5, 4.0))})


def test_a_monte_carlo_with_every_parameter_varied_compiles_at_most_once_per_library_kind():
    rng = np.random.default_rng(5)
    scs = [_varied(i, rng) for i in range(200)]
    kinds = {kernel_key(sc) for sc in scs}
    before, loaded = compile_count(), set(compiled_loop._KERNELS)
    results = simulate_batch(scs, duration=0.05)
    assert compile_count() - before <= len(kinds)
    assert len(set(compiled_loop._KERNELS) - loaded) <= len(kinds) == 1
    assert len(results) == 200 and all(r.summary["steps"] == 50 for r in results)
    # and the instances did differ: the last recorded states are not all alike
    z = np.array([r.log.data["pos_z"][-1] for r in results])
    assert np.ptp(z) > 1e-4


def test_counter_noise_is_standard_normal_and_a_pure_function_of_the_counter():
    s = CounterNormal(3, "PressureSensors")
    a = s.standard_normal(20000)
    assert abs(a.mean()) < 0.03 and abs(a.std() - 1) < 0.03
    assert abs(np.mean(a[:-1] * a[1:])) < 0.03  # pairs of a Box-Muller draw are uncorrelated
    key = stream_key(3, "PressureSensors")
    assert normal_at(key, 12345) == a[12345]
    s.reset()
    np.testing.assert_array_equal(s.standard_normal(5), a[:5])
    other = CounterNormal(3, "FTSensor").standard_normal(2000)
    assert abs(np.corrcoef(a[:2000], other)[0, 1]) < 0.1
    with pytest.raises(ValueError, match="seed"):
        stream_key(-1, "x")


def test_bad_batches_and_parameters_are_refused_with_the_reason():
    planar, spatial = load_scenario("paper-d"), load_scenario("paper-3wheel")
    with pytest.raises(ValueError, match="one library kind per batch"):
        CompiledLoop([planar, spatial])
    with pytest.raises(ValueError, match="delay_steps: the compiled loop takes up to 64"):
        CompiledLoop([spatial.replace(actuator={"delay_steps": 65})], duration=0.1)
    with pytest.raises(ValueError, match="threads: must be >= 1"):
        CompiledLoop([spatial], duration=0.1, threads=0)
    with pytest.raises(ValueError, match="backend: expected one of"):
        simulate(spatial, backend="fortran")
    with pytest.raises(ValueError, match="plant: the compiled backend"):
        simulate(spatial, backend="compiled", plant="mujoco")


def test_a_diverging_instance_ends_with_its_error_and_the_others_finish():
    # A 1e6 N push drives both backends' state to overflow (the loop runs the generated
    # controller without its plausibility clamps, as the Python controller has none).
    good = load_scenario("paper-d")
    bad = good.replace(reference={"push_force": 1e6})
    a = simulate(bad, backend="python", plant="compiled", duration=3.0)
    res = CompiledLoop([good, bad], duration=3.0).run()
    assert res[0].error is None and res[0].summary["status"] == "completed"
    assert res[1].summary["status"] == "diverged" and res[1].error is not None
    assert a.error is not None and res[1].summary["steps"] == a.summary["steps"]
    assert res[1].error.split(":")[0] == a.error.split(":")[0]  # the same step and kind of failure
    assert res[1].summary["controller_fault_ticks"] == a.summary["controller_fault_ticks"] == 0


def test_the_discrepancy_replay_runs_on_the_compiled_loop_as_on_the_python_one():
    import copy

    from symslide.discrepancy import ModelConfig, closed_loop

    sc = load_scenario("paper-3wheel")
    log = simulate(sc, duration=3.5).log
    raw = copy.deepcopy(sc.raw)
    raw["discrepancy"] = {"force_scale": {"x": 1.1, "y": 0.9, "z": 1.05}}
    config = ModelConfig(raw, "hidden-scale")
    a, error_a = closed_loop(log, config, backend="python")
    b, error_b = closed_loop(log, config, backend="compiled")
    assert error_a is None and error_b is None
    np.testing.assert_array_equal(a.t, b.t)
    for c in POSE + TWIST:
        np.testing.assert_allclose(b.data[c], a.data[c], rtol=0, atol=1e-9, err_msg=c)
    np.testing.assert_array_equal(b.data["contact_mask"], a.data["contact_mask"])
    for c in ("ref_x", "ref_vz", "ref_fz"):  # the logged references drove both
        np.testing.assert_array_equal(b.data[c], log.data[c])
    # and the scale acted: the replay differs from the log it replays
    assert np.max(np.abs(b.data["pos_z"] - log.data["pos_z"])) > 1e-4
