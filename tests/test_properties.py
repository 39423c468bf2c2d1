"""Property-based tests (hypothesis) of the inputs symslide accepts (issue 18).

Over generated input, the log reader, the scenario loader and the public API either return a
valid result or raise symslide's own input error (a ValueError) naming the input: never a bare
numpy / Python error, never a NaN result, never a silently coerced value. The strict JSON writer
never writes NaN and lists every value it nulled.
"""

from __future__ import annotations

import json
import math
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from symslide.errors import InputError, PlausibilityWarning, SymslideError
from symslide.geometry import preset
from symslide.io import Log, LogError, read_log, write_log
from symslide.output import dumps_strict, strict_json
from symslide.sim.scenario import SECTIONS, Scenario, ScenarioError, load_scenario, scenario_from_dict
from symslide.stability import contact_mask, flag_intervals, force_angle

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "symslide" / "data"

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _strict(text: str):
    def reject(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    return json.loads(text, parse_constant=reject)


# --- the error hierarchy ------------------------------------------------------------------------
def test_every_library_error_is_a_symslide_error():
    from symslide.campaign import CampaignError
    from symslide.cli import CliError
    from symslide.codegen.generator import CodegenError
    from symslide.discrepancy.base import DiscrepancyError
    from symslide.geometry import GeometryError
    from symslide.io.rosbag import BagError
    from symslide.model.compiled import CompilerNotFoundError
    from symslide.sim.lcp import LCPError
    from symslide.studies import StudyError
    from symslide.synthesis.closed_loop import LinearizationError
    from symslide.synthesis.robust import SynthesisError

    inputs = (LogError, GeometryError, ScenarioError, DiscrepancyError, CampaignError, BagError, CliError)
    runs = (CompilerNotFoundError, LCPError, StudyError, LinearizationError, SynthesisError, CodegenError)
    for cls in inputs:
        assert issubclass(cls, InputError) and issubclass(cls, ValueError) and cls.exit_code == 2, cls
    for cls in runs:
        assert issubclass(cls, SymslideError) and issubclass(cls, RuntimeError) and cls.exit_code == 1, cls


# --- the log reader -----------------------------------------------------------------------------
_META = json.loads((DATA / "push-and-slide-1.meta.json").read_text())
_LINES = (DATA / "push-and-slide-1.csv").read_text().splitlines()[:21]  # header + 20 rows
_HEADER = _LINES[0].split(",")


def _read(csv_text: str | bytes, meta=None):
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore", PlausibilityWarning)
        table = Path(d) / "x.csv"
        if isinstance(csv_text, bytes):
            table.write_bytes(csv_text)
        else:
            table.write_text(csv_text)
        (Path(d) / "x.meta.json").write_text(meta if isinstance(meta, str) else json.dumps(_META if meta is None
                                                                                            else meta))
        return read_log(table)


def _valid_or_log_error(csv_text, meta=None):
    try:
        log = _read(csv_text, meta)
    except LogError as exc:
        assert str(exc), "a LogError names what is wrong"
        return None
    for name, col in log.data.items():  # what is accepted is finite and ordered
        assert np.all(np.isfinite(np.asarray(col, float))), name
    assert np.all(np.diff(log.t) > 0)
    return log


def test_the_small_valid_log_is_read():
    assert _valid_or_log_error("\n".join(_LINES) + "\n").n_samples == 20


@FAST
@given(st.binary(max_size=400))
def test_any_bytes_are_a_log_or_a_log_error(blob):
    _valid_or_log_error(blob)


CELLS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", " ", "nan", "NaN", "inf", "-inf", "1e400", "abc", "1,2", '"', "0x10", "1_000", "--1"]),
    st.text(max_size=6),
)


@FAST
@given(row=st.integers(1, 20), col=st.integers(0, len(_HEADER) - 1), cell=CELLS)
def test_one_bad_cell_is_named_or_harmless(row, col, cell):
    lines = list(_LINES)
    fields = lines[row].split(",")
    fields[col] = cell
    lines[row] = ",".join(fields)
    try:
        _read("\n".join(lines) + "\n")
    except LogError as exc:
        message = str(exc)
        # a bad cell is found where it is: the row or the column is named
        assert f"row {row}" in message or _HEADER[col] in message or "column" in message, message


@FAST
@given(st.data())
def test_truncated_reordered_or_repeated_rows_are_errors_or_valid(data):
    lines = list(_LINES[1:])
    op = data.draw(st.sampled_from(["truncate", "swap", "repeat", "drop_field"]))
    k = data.draw(st.integers(0, len(lines) - 2))
    if op == "truncate":
        lines[k] = lines[k][: data.draw(st.integers(0, max(0, len(lines[k]) - 1)))]
    elif op == "swap":
        lines[k], lines[k + 1] = lines[k + 1], lines[k]
    elif op == "repeat":
        lines.insert(k, lines[k])
    else:
        lines[k] = ",".join(lines[k].split(",")[:-1])
    log = _valid_or_log_error("\n".join([_LINES[0], *lines]) + "\n")
    if op in ("swap", "repeat"):
        assert log is None  # time out of order or repeated is refused


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=10,
)
META_KEYS = ["format", "sample_rate_hz", "mass", "gravity", "inertia", "geometry", "surface", "controller",
             "source", "description", "run"]
GEOMETRY_KEYS = ["n_wheels", "wheel_distance", "tip_height", "ft_offset", "wheel_radius", "wheel_angles_deg"]


@FAST
@given(key=st.sampled_from(META_KEYS + [f"geometry.{k}" for k in GEOMETRY_KEYS]), value=JSON_VALUES)
def test_any_metadata_value_is_valid_or_a_log_error(key, value):
    meta = json.loads(json.dumps(_META))
    if key.startswith("geometry."):
        meta["geometry"][key.split(".", 1)[1]] = value
    else:
        meta[key] = value
    _valid_or_log_error("\n".join(_LINES) + "\n", meta)


@pytest.mark.parametrize("run, ok", [
    ({"status": "completed"}, True), ({"status": "diverged", "t": 2.1, "reason": "non-finite state"}, True),
    ({"status": "exploded"}, False), ({"status": "diverged", "t": "soon"}, False), (5, False),
    ({"status": "diverged", "reason": 3}, False),
])
def test_the_run_marker_of_a_simulated_log_is_checked(run, ok):
    meta = {**_META, "run": run}
    log = _valid_or_log_error("\n".join(_LINES) + "\n", meta)
    assert (log is not None) == ok


@FAST
@given(st.text(max_size=200))
def test_any_metadata_text_is_valid_or_a_log_error(text):
    _valid_or_log_error("\n".join(_LINES) + "\n", text)


@FAST
@given(hnp.arrays(np.float64, (5, 3), elements=st.floats(-1e6, 1e6)))
def test_a_written_log_reads_back_bit_for_bit(values):
    log = _read("\n".join(_LINES[:6]) + "\n")
    data = dict(log.data)
    for j, name in enumerate(("cmd_fx", "cmd_fy", "cmd_fz")):
        data[name] = values[:, j]
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore", PlausibilityWarning)
        path = write_log(Log(log.meta, data), Path(d) / "y.csv")
        back = read_log(path)
    for name in ("cmd_fx", "cmd_fy", "cmd_fz"):
        assert np.array_equal(back.data[name], data[name])


# --- the scenario loader -------------------------------------------------------------------------
_RAW = load_scenario("paper-d").raw
TOML_SCALARS = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10**9, 10**9) | st.booleans()
                | st.text(max_size=8))
TOML_VALUES = TOML_SCALARS | st.lists(TOML_SCALARS, max_size=7) | st.dictionaries(st.text(max_size=5), TOML_SCALARS,
                                                                                   max_size=2)
SECTION_KEYS = sorted((s, k) for s, keys in SECTIONS.items() for k in keys if (s, k) not in {
    ("uncertainty", "file"), ("uncertainty", "log")})  # file paths: other tests


def _load(raw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PlausibilityWarning)
        return scenario_from_dict(raw, "fuzz.toml")


def _check_scenario(sc: Scenario) -> None:
    assert math.isfinite(sc.duration) and sc.duration > 0
    assert 0 < sc.dt <= 1e-3
    assert math.isfinite(sc.vehicle.mass) and sc.vehicle.mass > 0
    assert np.all(np.isfinite(np.asarray(sc.vehicle.com_offset, float)))
    assert np.all(np.isfinite(sc.geometry.contact_points))
    assert math.isfinite(sc.reference.push_force)


@FAST
@given(where=st.sampled_from(SECTION_KEYS), value=TOML_VALUES)
def test_any_value_for_a_known_key_is_a_scenario_or_a_scenario_error(where, value):
    section, key = where
    raw = json.loads(json.dumps(_RAW))
    raw.setdefault(section, {})[key] = value
    try:
        sc = _load(raw)
    except ScenarioError as exc:
        assert "fuzz.toml" in str(exc)
        return
    _check_scenario(sc)


@FAST
@given(st.sampled_from(["vehicle.mass", "vehicle.gravity", "vehicle.com_offset", "reference.push_force",
                        "reference.a_max", "contact.stiffness", "geometry.wheel_distance", "scenario.duration"]),
       st.sampled_from([math.nan, math.inf, -math.inf, "heavy", True]))
def test_nan_inf_strings_and_booleans_are_refused_by_name(key, value):
    section, name = key.split(".")
    raw = json.loads(json.dumps(_RAW))
    current = raw.get(section, {}).get(name)
    raw.setdefault(section, {})[name] = [value, 0.0, 0.0] if isinstance(current, list) or name == "com_offset" \
        else value
    with pytest.raises(ScenarioError, match=name):
        _load(raw)


@FAST
@given(st.text(max_size=300))
def test_any_toml_text_is_a_scenario_or_a_scenario_error(text):
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore", PlausibilityWarning)
        path = Path(d) / "s.toml"
        path.write_text(text)
        try:
            _check_scenario(load_scenario(path))
        except ScenarioError:
            pass


def test_an_implausible_scenario_warns_naming_the_key():
    raw = json.loads(json.dumps(_RAW))
    raw["reference"]["push_force"] = 1e6
    raw.setdefault("vehicle", {})["mass"] = 4040.0
    with pytest.warns(PlausibilityWarning) as record:
        scenario_from_dict(raw, "odd.toml")
    text = " ".join(str(w.message) for w in record)
    assert "odd.toml: reference.push_force = 1e+06 N" in text and "vehicle.mass = 4040 kg" in text


# --- the public API -----------------------------------------------------------------------------
POINTS = preset("3-wheel").contact_points
WRENCH_VALUES = st.floats(allow_nan=True, allow_infinity=True, width=64)


@FAST
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 6), st.just(3)), elements=WRENCH_VALUES),
       hnp.arrays(np.float64, st.tuples(st.just(1), st.just(3)), elements=st.floats(-10, 10)))
def test_force_angle_is_finite_or_an_input_error(f_r, m_r):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning leaks
        try:
            fa = force_angle(POINTS, f_r, m_r, backend="numpy")
        except InputError as exc:
            assert not np.all(np.isfinite(f_r)) or np.abs(f_r).max() > 1e100, exc
            return
    assert np.all(np.isfinite(f_r))
    assert fa.alpha.shape == (len(f_r),) and np.all(np.isfinite(fa.alpha))


@pytest.mark.parametrize("points, f_r, m_r", [
    ("abc", [0, 0, 1], [0, 0, 0]),
    (POINTS, [["a", "b", "c"]], [0, 0, 0]),
    (POINTS, [0, 0], [0, 0, 0]),
    (POINTS, [0, 0, 1], np.zeros((2, 2))),
    (POINTS, np.zeros((3, 3)), np.zeros((2, 3))),
    (POINTS, [0, 0, math.nan], [0, 0, 0]),
    (POINTS, [0, 0, 1], [math.inf, 0, 0]),
    (POINTS[:1], [0, 0, 1], [0, 0, 0]),
])
def test_force_angle_names_bad_arguments(points, f_r, m_r):
    with pytest.raises(ValueError) as exc:
        force_angle(points, f_r, m_r, backend="numpy")
    assert isinstance(exc.value, SymslideError) and any(n in str(exc.value) for n in ("points", "f_r", "m_r"))


@FAST
@given(st.lists(st.booleans(), min_size=1, max_size=40), st.data())
def test_flag_intervals_cover_exactly_the_flagged_samples(flag, data):
    steps = data.draw(st.lists(st.floats(0.001, 1.0), min_size=len(flag), max_size=len(flag)))
    t = np.cumsum(steps)
    intervals = flag_intervals(t, flag)
    runs = sum(1 for i, f in enumerate(flag) if f and (i == 0 or not flag[i - 1]))
    assert len(intervals) == runs
    covered = np.zeros(len(t), bool)
    for a, b in intervals:
        assert a <= b
        covered |= (t >= a) & (t <= b)
    assert np.array_equal(covered, np.asarray(flag))
    assert all(b1 < a2 for (_, b1), (a2, _) in zip(intervals, intervals[1:]))


@FAST
@given(st.lists(st.floats(-10, 10), min_size=2, max_size=20), st.data())
def test_flag_intervals_refuse_bad_time(t, data):
    flag = data.draw(st.lists(st.booleans(), min_size=len(t), max_size=len(t)))
    if np.any(np.diff(t) < 0):
        with pytest.raises(InputError, match="decreases"):
            flag_intervals(t, flag)
    else:
        flag_intervals(t, flag)
    with pytest.raises(InputError, match="samples"):
        flag_intervals(t, flag + [True])
    with pytest.raises(InputError, match="not finite"):
        flag_intervals([math.nan, *t[1:]], flag)


@FAST
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 8), st.integers(2, 6)),
                  elements=st.floats(-50, 50) | st.just(math.nan)),
       st.floats(-5, 5))
def test_contact_mask_refuses_nan_instead_of_calling_it_out_of_contact(fn, delta):
    if np.isnan(fn).any():
        with pytest.raises(InputError, match="NaN"):
            contact_mask(fn, delta)
    else:
        assert np.array_equal(contact_mask(fn, delta), fn >= delta)
    with pytest.raises(InputError, match="delta_F"):
        contact_mask(np.nan_to_num(fn), math.nan)


# --- strict JSON ----------------------------------------------------------------------------------
ANY_FLOATS = st.floats(allow_nan=True, allow_infinity=True)
PAYLOADS = st.recursive(
    st.none() | st.booleans() | st.integers() | ANY_FLOATS | st.text(max_size=5)
    | hnp.arrays(np.float64, st.integers(0, 3), elements=ANY_FLOATS),
    lambda inner: st.lists(inner, max_size=4) | st.tuples(inner, inner)
    | st.dictionaries(st.text(max_size=4).filter(lambda k: k != "non_finite"), inner, max_size=4),
    max_leaves=12,
)


def _count_non_finite(value) -> int:
    if isinstance(value, np.ndarray):
        return int((~np.isfinite(value)).sum())
    if isinstance(value, float):
        return 0 if math.isfinite(value) else 1
    if isinstance(value, dict):
        return sum(_count_non_finite(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return sum(_count_non_finite(v) for v in value)
    return 0


def _resolve(doc, pointer: str):
    node = doc
    for part in pointer.split("/")[1:]:
        part = part.replace("~1", "/").replace("~0", "~")
        node = node[int(part)] if isinstance(node, list) else node[part]
    return node


@FAST
@given(st.dictionaries(st.text(max_size=4).filter(lambda k: k != "non_finite"), PAYLOADS, max_size=5))
def test_strict_json_nulls_and_lists_every_non_finite_value(payload):
    doc = _strict(dumps_strict(payload))
    _, replaced = strict_json(payload)
    assert len(replaced) == _count_non_finite(payload)
    if replaced:
        assert doc["non_finite"] == sorted(set(replaced))
        for pointer in replaced:
            assert _resolve(doc, pointer) is None
    else:
        assert "non_finite" not in doc


# --- geometry and in-memory logs ----------------------------------------------------------------
GEOMETRY_VALUES = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-5, 5) | st.text(max_size=3)
                   | st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=2), max_size=7))


@FAST
@given(key=st.sampled_from(["wheel_distance", "tip_height", "wheel_angles_deg", "ft_offset", "wheel_radius",
                            "rolling_angles_deg"]), value=GEOMETRY_VALUES)
def test_an_end_effector_is_valid_or_a_geometry_error(key, value):
    from symslide.geometry import EndEffector, GeometryError

    kw = {"wheel_distance": 0.084, "tip_height": 0.3, "wheel_angles_deg": (90.0, 210.0, 330.0), key: value}
    try:
        ee = EndEffector(**kw)
    except GeometryError as exc:
        assert key in str(exc) or "wheel" in str(exc) or "points" in str(exc), exc
        return
    assert np.all(np.isfinite(ee.contact_points)) and ee.wheel_distance > 0 and ee.tip_height > 0


@FAST
@given(column=st.sampled_from(["t", "pos_x", "quat_w", "cmd_fz", "fn_1"]), row=st.integers(0, 4),
       value=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_write_log_refuses_non_finite_data_and_writes_nothing(column, row, value):
    log = _read("\n".join(_LINES[:6]) + "\n")
    data = {k: np.array(v, dtype=float) for k, v in log.data.items()}
    data[column][row] = value
    with tempfile.TemporaryDirectory() as d:
        with pytest.raises(LogError, match=column):
            write_log((log.meta, data), Path(d) / "z.csv")
        assert list(Path(d).iterdir()) == []


# --- the command line ---------------------------------------------------------------------------
OPTION_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**6, 10**6).map(str),
    st.sampled_from(["nan", "-inf", "1e999", "0", "-0", "1e-320", "", "abc", "0x1p3", "1_0", " 2"]),
)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--delta-f", "--r-d-scale", "--h-scale"]), text=OPTION_TEXT)
def test_stability_options_are_used_or_refused_by_name(option, text, capsys):
    from symslide.cli import main

    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "small.csv"
        log.write_text("\n".join(_LINES) + "\n")
        (Path(d) / "small.meta.json").write_text(json.dumps(_META))
        out = Path(d) / "s.json"
        code = main(["stability", str(log), option, text, "--json", str(out)])
        err = capsys.readouterr().err
        assert "Traceback" not in err
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        usable = math.isfinite(value) and (value >= 0 if option == "--delta-f" else value > 0)
        if code == 0:
            assert usable, (text, err)  # only finite values in range are accepted
            assert math.isfinite(_strict(out.read_text())["alpha_min"])
        else:
            assert code == 2 and not out.exists(), err
            # refused by name: the option, or the geometry field an extreme scale breaks
            assert option in err if not usable else any(k in err for k in ("wheel_distance", "tip_height",
                                                                           "force_angle", "points")), err
            assert len(err.strip().splitlines()) <= 3, err
