"""The generated C controller: builds clean, is current, and computes what the Python reference computes."""

import math
import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from symslide.codegen import generator, layout
from symslide.codegen.bindings import GeneratedController, load_library
from symslide.codegen.reference import python_controller_step, reference_step_many
from symslide.codegen.verify import compare_outputs, differential
from symslide.control import Gains, Measurements, NormalForceController
from symslide.geometry import planar_two_wheel, three_wheel
from symslide.loop import make_controller
from symslide.symbolic.export import REPO

GENERATED = REPO / "codegen" / "generated"
NM, NO = layout.flat_size(layout.MEASUREMENTS), layout.flat_size(layout.OUTPUTS)
OUT = layout.offsets(layout.OUTPUTS)
needs_cc = pytest.mark.skipif(shutil.which("cc") is None or shutil.which("make") is None,
                              reason="needs a C compiler and make")


@pytest.fixture(scope="module")
def lib():
    return load_library()


def _build(out, wheels):
    generator.write(out, wheels)
    return out, subprocess.run(["make", "-C", str(out)], capture_output=True, text=True)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A fresh generation (planar and 3 wheels: the paper's systems), built with the Makefile."""
    return _build(tmp_path_factory.mktemp("controller"), (2, 3))


def _nominal(n, load=5.0):
    return Measurements(t=0.0, position=np.array([0.1, -0.2, 1.0]), quaternion=np.array([1.0, 0, 0, 0]),
                        velocity=np.array([0.05, 0.0, -0.01]), omega=np.zeros(3),
                        est_wrench=np.array([0, 0, -9.0, 0, 0, 0]), pressure=np.full(n, load),
                        ref_position=np.array([0.0, 0.0, 1.0]), ref_velocity=np.zeros(3),
                        ref_acceleration=np.zeros(3), ref_quaternion=np.array([1.0, 0, 0, 0]), ref_force=10.0)


# --- the artifact -------------------------------------------------------------------------------
def test_committed_generated_code_is_current():
    problems = generator.stale(GENERATED)
    assert not problems, "run `python codegen/generate.py`:\n" + "\n".join(problems)


def test_a_stale_generated_file_is_caught(tmp_path):
    folder = tmp_path / "gen"
    shutil.copytree(GENERATED, folder)
    assert generator.stale(folder) == []
    gen = folder / "symslide_controller_gen.c"
    gen.write_text(gen.read_text().replace("a0", "a1", 1))
    assert any("symslide_controller_gen.c differs" in p for p in generator.stale(folder))
    info = folder / "symslide_controller.json"
    info.write_text(info.read_text().replace('"symslide/model/data/normal_force_controller_3.casadi": "',
                                             '"symslide/model/data/normal_force_controller_3.casadi": "0'))
    assert any("normal_force_controller_3.casadi changed" in p for p in generator.stale(folder))


def test_editing_the_symbolic_controller_changes_the_c(monkeypatch):
    from symslide import model

    before = generator.render((3,))["symslide_controller_gen.c"]
    original = model.function("normal_force_controller_3")
    sym = original.sx_in()
    out = original.call(sym)
    out[0] = out[0] * 2  # an edited law
    edited = ca.Function(original.name(), sym, out, original.name_in(), original.name_out())
    monkeypatch.setattr(model, "function", lambda name: edited if name == original.name() else original)
    generator.generated_function.cache_clear()
    try:
        after = generator.render((3,))["symslide_controller_gen.c"]
    finally:
        generator.generated_function.cache_clear()
    assert after != before


def test_the_laws_are_casadi_output_of_the_derived_functions():
    files = generator.render()
    gen, shell = files["symslide_controller_gen.c"], files["symslide_controller.c"]
    assert "CASADI_PREFIX" in gen and "casadi_f0" in gen
    for n in layout.SUPPORTED_WHEELS:
        name = generator.GEN_PREFIX + generator.function_for(n)
        assert f"int {name}(" in gen and f"{name}(arg, res, iw, w, 0)" in shell
    # the shell holds no law: no gains multiplied in it, only plumbing
    assert "k_n[0] *" not in shell and "* p->k_" not in shell


def test_unknown_wheel_count_is_named():
    with pytest.raises(generator.CodegenError, match="n_wheels"):
        generator.render((7,))


@needs_cc
def test_make_builds_without_warnings(built):
    out, proc = built
    assert proc.returncode == 0, proc.stderr
    assert "warning" not in proc.stderr.lower(), proc.stderr
    assert "-Werror" in proc.stdout and "-pedantic" in proc.stdout and "-std=c99" in proc.stdout
    assert (out / "libsymslide_controller.a").exists()


@needs_cc
def test_no_heap_and_no_mutable_globals(built):
    out, proc = built
    assert proc.returncode == 0, proc.stderr
    for obj in ("symslide_controller.o", "symslide_controller_gen.o"):
        symbols = subprocess.run(["nm", str(out / obj)], capture_output=True, text=True, check=True).stdout
        kinds = {line.split()[-2]: line for line in symbols.splitlines() if len(line.split()) >= 2}
        assert not set(kinds) & set("bBdDcCgGsS"), f"{obj} has data/bss symbols:\n{symbols}"
        undefined = subprocess.run(["nm", "-u", str(out / obj)], capture_output=True, text=True).stdout.split()
        assert not {"malloc", "calloc", "realloc", "free"} & set(undefined), undefined


def _check_harness(out, wheels):
    proc = subprocess.run(["make", "-C", str(out), "check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "-fsanitize=address,undefined" in proc.stdout
    assert proc.stdout.count(f"0 failures, {wheels} wheel counts") == 2, proc.stdout[-2000:]


@needs_cc
def test_c_harness_passes_plain_and_with_sanitizers(built):
    _check_harness(built[0], 2)


@needs_cc
@pytest.mark.slow
def test_every_wheel_count_builds_clean_and_passes_the_harness(tmp_path):
    out, proc = _build(tmp_path, layout.SUPPORTED_WHEELS)
    assert proc.returncode == 0 and "warning" not in proc.stderr.lower(), proc.stderr
    _check_harness(out, len(layout.SUPPORTED_WHEELS))


# --- C against the Python reference ---------------------------------------------------------------
def test_differential_batch_is_exact(lib):
    d = differential(cases_per_set=600, python_cases_per_set=40, seed=1, library=lib)
    assert d["cases"] == 600 * 3 * len(layout.SUPPORTED_WHEELS)
    assert d["max_abs_error"] <= 1e-12 and d["mode_mismatches"] == 0, d["per_set"]
    assert d["coverage"]["fault_cases"] > 0 and d["coverage"]["range_cases"] > 0
    assert d["coverage"]["saturated_torque"] > 0


def test_compare_outputs_sees_a_difference():
    a = np.zeros((3, NO))
    b = a.copy()
    b[1, OUT["wrench"].start] = 1e-9
    assert compare_outputs(a, b)["max_abs_error"] == pytest.approx(1e-9)
    b[2, OUT["mode"]] = 1
    assert compare_outputs(a, b)["mode_mismatches"] == 1


_SPECIAL = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1.0, math.nextafter(1.0, 0.0), math.nextafter(1.0, 2.0),
            0.0, -0.0, 1e4, math.nextafter(1e4, math.inf), 5.0, -5.0]
_value = st.one_of(st.floats(-30, 30), st.sampled_from(_SPECIAL), st.floats(allow_nan=True, allow_infinity=True))


def _check_case(lib, n, row, integral):
    params = layout.default_params(n)
    state = lib.new_state()
    lib.init(state, params)
    meas = np.array(row, dtype=float)[None, :]
    c = lib.step_many(state, meas, np.array([integral]))
    ref = reference_step_many(params, meas, np.array([integral]))
    geometry = planar_two_wheel() if n == 2 else layout._default_geometry(n)
    py = python_controller_step(NormalForceController(geometry), params, meas, np.array([integral]))
    assert np.all(np.isfinite(c[0, OUT["wrench"]]))
    assert np.all(np.abs(c[0, OUT["wrench"]][:3]) <= params["force_max"][0])
    assert np.all(np.abs(c[0, OUT["wrench"]][3:]) <= params["tau_max"])
    for other in (ref, py):
        cmp = compare_outputs(c, other)
        assert cmp["max_abs_error"] <= 1e-12 and cmp["mode_mismatches"] == 0, (c, other)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.sampled_from(layout.SUPPORTED_WHEELS), row=st.lists(_value, min_size=NM, max_size=NM),
       integral=st.floats(-50, 50))
def test_hypothesis_c_matches_python(lib, n, row, integral):
    _check_case(lib, n, row, integral)


@pytest.mark.slow
@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.sampled_from(layout.SUPPORTED_WHEELS), row=st.lists(_value, min_size=NM, max_size=NM),
       integral=st.floats(-50, 50))
def test_hypothesis_c_matches_python_long(lib, n, row, integral):
    _check_case(lib, n, row, integral)


# --- the closed-loop block --------------------------------------------------------------------------
def test_make_controller_builds_the_generated_c_block():
    # The closed loop resolves generated-c (symslide.control does not import codegen).
    ctrl = make_controller("generated-c", three_wheel())
    assert isinstance(ctrl, GeneratedController) and ctrl.name == "generated-c"
    out = ctrl(_nominal(3))
    ref = NormalForceController(three_wheel())(_nominal(3))
    np.testing.assert_array_equal(out.wrench, ref.wrench)
    assert (out.mode, out.contact_mask, out.fault) == (ref.mode, ref.contact_mask, ref.fault) == (2, 7, False)
    assert ctrl.integral == pytest.approx(0.01 * (9.0 - 10.0))


def test_nonfinite_input_gives_fault_and_finite_saturated_output():
    ctrl = GeneratedController(three_wheel())
    m = _nominal(3)
    m.pressure = np.array([np.nan, 5.0, 5.0])
    m.omega = np.array([np.inf, 0.0, 1e300])
    out = ctrl(m)
    assert out.fault and out.info["fault_bits"] == 3
    assert np.all(np.isfinite(out.wrench)) and np.all(np.abs(out.wrench[3:]) <= 5.0)
    assert out.mode == 1 and out.contact_mask == 6  # the NaN reading counts as no load


def test_a_gain_edit_changes_behaviour_without_regeneration():
    ctrl = GeneratedController(planar_two_wheel())
    m = _nominal(2)
    m.pressure = np.array([6.0, 2.0])
    path = ctrl.library.path
    base = ctrl(m).wrench[4]
    ctrl.set_params(k_n=np.full(layout.MAX_WHEELS, 1.0))
    ctrl.reset()
    edited = ctrl(m).wrench[4]
    assert edited != base and ctrl.library.path == path
    ref = NormalForceController(planar_two_wheel(), gains=Gains(k_n=1.0))(m).wrench[4]
    assert edited == ref


def test_bad_parameters_name_the_field(lib):
    params = layout.default_params(3)
    params["k_p"] = np.array([20.0, -1.0, 30.0])
    with pytest.raises(ValueError, match="params.k_p"):
        lib.init(lib.new_state(), params)
    params = layout.default_params(3)
    params["points"][3:6] = params["points"][0:3]
    with pytest.raises(ValueError, match="params.points"):
        lib.init(lib.new_state(), params)
    with pytest.raises(ValueError, match="limits: unknown key"):
        GeneratedController(three_wheel(), force_maximum=3.0)
    with pytest.raises(ValueError, match="params.speed"):
        GeneratedController(three_wheel()).set_params(speed=1.0)


def test_closed_loop_with_the_c_controller_reproduces_python():
    from symslide.loop.python import simulate
    from symslide.sim.scenario import load_scenario

    sc = load_scenario("paper-a")  # approach and touchdown; the compiled complementarity plant, for speed
    py = simulate(sc, "normal-force", plant="compiled", duration=2.5)
    c = simulate(sc, "generated-c", plant="compiled", duration=2.5)
    assert c.summary["controller"] == "generated-c"
    for key in ("pos_x", "pos_z", "quat_y", "vel_x", "omega_y", "cmd_fz", "cmd_ty", "fn_1"):
        np.testing.assert_array_equal(c.log.data[key], py.log.data[key], err_msg=key)


def test_cli_codegen_out_check_and_errors(tmp_path, capsys):
    from symslide.cli import main

    out = tmp_path / "c"
    assert main(["codegen", "--out", str(out), "--wheels", "3", "--json", str(tmp_path / "g.json")]) == 0
    assert (out / "symslide_controller.h").exists() and (out / "Makefile").exists()
    assert main(["codegen", "--check", str(out)]) == 0
    (out / "symslide_controller.c").write_text("/* edited */\n")
    assert main(["codegen", "--check", str(out)]) == 1
    assert main(["codegen", "--out", str(out), "--wheels", "9"]) == 2
    assert "n_wheels" in capsys.readouterr().err
    assert main(["codegen"]) == 2


@pytest.mark.slow
def test_verify_passes_on_a_short_run(tmp_path):
    from symslide.codegen.verify import verify

    result = verify(scenarios=("paper-a", "paper-3wheel"), plants=("symslide", "mujoco"), duration=3.0,
                    cases_per_set=7000)
    assert set(result) >= {"differential", "closed_loop", "passed"}
    assert result["differential"]["cases"] >= 100_000
    assert result["passed"], result["closed_loop"]
