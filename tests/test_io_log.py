"""Tests for the symslide log format reader and writer."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from symslide import data
from symslide.geometry import four_wheel, planar_two_wheel, three_wheel
from symslide.io import (
    OPTIONAL_COLUMN_PATTERNS,
    REQUIRED_COLUMNS,
    Log,
    LogError,
    optional_columns,
    read_log,
    write_log,
)

EXAMPLE = data.path()  # the embedded copy of the virtual experiment
LAYOUTS = {2: planar_two_wheel, 3: three_wheel, 4: four_wheel}


# --- fixture helpers --------------------------------------------------------------------


def make_meta(n_wheels: int = 3, **overrides) -> dict:
    meta = {
        "format": "symslide-log/1",
        "source": "simulation",
        "description": "test log",
        "sample_rate_hz": 2.0,
        "geometry": LAYOUTS[n_wheels]().to_meta(),
        "mass": 4.04,
        "inertia": [[0.0784, 0, 0], [0, 0.0818, 0], [0, 0, 0.1534]],
        "gravity": 9.81,
        "controller": {"name": "impedance", "rate_hz": 100.0, "params": {"kf": 0.4}},
        "surface": {"point": [0, 0, 2.0], "normal": [0, 0, -1]},
    }
    meta.update(overrides)
    return meta


def make_data(n: int = 6, n_wheels: int = 3) -> dict[str, np.ndarray]:
    """A valid table: t = 0, 0.5, 1, ... (row r has t = (r - 1) / 2), every optional column."""
    rng = np.random.default_rng(n)
    data = {name: rng.standard_normal(n) for name in REQUIRED_COLUMNS + optional_columns(n_wheels)}
    data["t"] = 0.5 * np.arange(n)
    angle = rng.uniform(-1, 1, n)
    data.update(quat_w=np.cos(angle), quat_x=np.zeros(n), quat_y=np.zeros(n), quat_z=np.sin(angle))
    data["contact_mask"] = rng.integers(0, 2**n_wheels, n)
    return data


def write_csv_by_hand(directory: Path, data: dict, meta: dict, *, name: str = "bad",
                      cells: dict | None = None, drop: tuple = (), add: tuple = ()) -> Path:
    """Write NAME.csv (cells replaced by text, columns dropped/added) and NAME.meta.json."""
    header = [c for c in data if c not in drop] + list(add)
    n = len(data["t"])
    rows = [["%.17g" % data[c][i] if c in data else "0" for c in header] for i in range(n)]
    for (row, column), text in (cells or {}).items():
        rows[row - 1][header.index(column)] = text
    path = directory / f"{name}.csv"
    path.write_text("\n".join([",".join(header)] + [",".join(r) for r in rows]) + "\n")
    (directory / f"{name}.meta.json").write_text(json.dumps(meta))
    return path


def read_error(path) -> str:
    with pytest.raises(LogError) as info:
        read_log(path)
    return str(info.value)


@pytest.fixture(params=["pandas", "numpy-only"])
def csv_backend(request, monkeypatch):
    """Run a CSV test with pandas, and again as if pandas were not installed."""
    if request.param == "numpy-only":
        monkeypatch.setitem(sys.modules, "pandas", None)
    return request.param


# --- the embedded example ---------------------------------------------------------------


def test_example_log_reads_with_all_channels():
    log = read_log(EXAMPLE)
    assert log.n_samples == 4000 and log.t.shape == (4000,)
    assert log.n_wheels == 3 and log.geometry.wheel_angles_deg == (90.0, 210.0, 330.0)
    assert log.columns == list(REQUIRED_COLUMNS + optional_columns(3))
    assert log.mass == 4.04 and log.gravity == 9.81
    assert log.inertia.shape == (3, 3) and log.inertia[2, 2] == 0.1534
    assert np.all(np.diff(log.t) > 0)
    assert log.position().shape == log.velocity().shape == log.omega().shape == (4000, 3)
    assert log.cmd_force().shape == log.cmd_torque().shape == (4000, 3)
    assert log.wrench("est").shape == log.wrench("ft").shape == (4000, 6)
    assert log.normal_forces().shape == log.normal_forces(true=True).shape == log.gaps().shape == (4000, 3)
    assert log["contact_mask"].dtype.kind == "i"
    assert log.quaternion()[0].tolist() == [1, 1.86810237e-06, 3.24968975e-06, -4.72457819e-08]


def test_example_rotations_are_orthonormal():
    R = read_log(EXAMPLE).rotation()
    assert R.shape == (4000, 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_example_reads_identically_without_pandas(monkeypatch):
    with_pandas = read_log(EXAMPLE)
    monkeypatch.setitem(sys.modules, "pandas", None)
    without = read_log(EXAMPLE)
    for name in with_pandas.columns:
        assert np.array_equal(with_pandas[name], without[name]), name


def test_rotation_maps_body_into_world():
    data = make_data(2)
    half = np.pi / 4  # 90 deg about z: x_B -> y_W
    data.update(quat_w=np.full(2, np.cos(half)), quat_x=np.zeros(2), quat_y=np.zeros(2),
                quat_z=np.full(2, np.sin(half)))
    R = Log(make_meta(), data).rotation()
    np.testing.assert_allclose(R[0] @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-15)
    np.testing.assert_allclose(R[1] @ [0, 0, 1.0], [0, 0, 1.0], atol=1e-15)


# --- round trips ------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def random_logs(draw) -> tuple[dict, dict]:
    n = draw(st.integers(1, 10))
    n_wheels = draw(st.sampled_from([2, 3, 4]))
    names = [c for c in REQUIRED_COLUMNS + optional_columns(n_wheels) if c not in ("t", "contact_mask")]
    values = draw(hnp.arrays(np.float64, (n, len(names)), elements=finite))
    data = {name: values[:, j] for j, name in enumerate(names)}
    data["t"] = np.array(sorted(draw(st.lists(finite, min_size=n, max_size=n, unique=True))))
    q = draw(hnp.arrays(np.float64, (n, 4), elements=st.floats(-1, 1)))
    q[np.linalg.norm(q, axis=1) < 0.1] = [1.0, 0.0, 0.0, 0.0]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    data.update(quat_w=q[:, 0], quat_x=q[:, 1], quat_y=q[:, 2], quat_z=q[:, 3])
    data["contact_mask"] = draw(hnp.arrays(np.int64, n, elements=st.integers(0, 2**n_wheels - 1)))
    data["an extra"] = draw(hnp.arrays(np.float64, n, elements=finite))
    return make_meta(n_wheels), data


def assert_bit_exact(a: Log, b: Log) -> None:
    assert a.meta == b.meta
    assert a.columns == b.columns
    for name in a.columns:
        assert a[name].dtype == b[name].dtype, name
        assert a[name].tobytes() == b[name].tobytes(), name  # bit-exact, -0.0 included


@pytest.mark.parametrize("ext", ["csv", "parquet"])
@pytest.mark.filterwarnings("ignore::symslide.errors.PlausibilityWarning")  # random logs: any magnitude
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(log=random_logs())
def test_round_trip_is_bit_exact(tmp_path_factory, ext, log):
    original = Log(*log)
    path = write_log(original, tmp_path_factory.mktemp("rt") / f"log.{ext}")
    assert path.with_name("log.meta.json").is_file()
    assert_bit_exact(original, read_log(path))


def test_csv_without_pandas_round_trips_awkward_values(tmp_path, monkeypatch):
    meta, data = make_meta(), make_data(4)
    data["pos_x"] = np.array([-0.0, 5e-324, 1.7976931348623157e308, 0.1 + 0.2])
    original = Log(meta, data)
    monkeypatch.setitem(sys.modules, "pandas", None)
    assert_bit_exact(original, read_log(write_log(original, tmp_path / "a.csv")))


def test_write_orders_columns_and_keeps_extras(tmp_path):
    data = make_data(3)
    shuffled = {"zz extra": np.arange(3.0), **dict(reversed(list(data.items())))}
    path = write_log((make_meta(), shuffled), tmp_path / "o.csv")
    header = path.read_text().splitlines()[0].split(",")
    assert header == list(REQUIRED_COLUMNS + optional_columns(3)) + ["zz extra"]
    assert read_log(path)["zz extra"].tolist() == [0.0, 1.0, 2.0]


def test_write_refuses_an_invalid_log(tmp_path):
    data = make_data(4)
    data["t"][2] = data["t"][1]
    with pytest.raises(LogError, match=r"o\.csv \(not written\): row 3 \(t=0\.5\), column 't'"):
        write_log((make_meta(), data), tmp_path / "o.csv")
    with pytest.raises(LogError, match=r"o\.meta\.json \(not written\): mass: must be > 0, got -1"):
        write_log((make_meta(mass=-1), make_data(4)), tmp_path / "o.csv")
    assert list(tmp_path.iterdir()) == []


# --- rejections: the table --------------------------------------------------------------


def test_missing_required_columns_are_all_listed(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(), drop=("pos_y", "cmd_tz"))
    message = read_error(path)
    assert str(path) in message and "pos_y" in message and "cmd_tz" in message


def test_t_not_strictly_increasing(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(), cells={(4, "t"): "1"})
    message = read_error(path)
    assert str(path) in message
    assert "row 4 (t=1.0), column 't'" in message and "row 3 has t=1.0" in message


def test_quaternion_far_from_unit_norm(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(),
                             cells={(3, "quat_w"): "1.1", (3, "quat_z"): "0"})
    message = read_error(path)
    assert str(path) in message and "row 3 (t=1.0)" in message and "quat_w" in message
    assert "1.1" in message


def test_quaternion_within_tolerance_is_accepted(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(),
                             cells={(3, "quat_w"): "1.0009", (3, "quat_z"): "0"})
    assert read_log(path).n_samples == 6


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "1e400"])
def test_non_finite_cell(tmp_path, csv_backend, text):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(), cells={(5, "fn_2"): text})
    message = read_error(path)
    assert str(path) in message and "row 5 (t=2.0)" in message and "'fn_2'" in message
    assert "not finite" in message


def test_non_finite_t_names_the_row_without_t(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(), cells={(2, "t"): "nan"})
    message = read_error(path)
    assert "row 2, column 't'" in message and "not finite" in message


@pytest.mark.parametrize("text", ["abc", "", "1_000", "1,5"])
def test_non_numeric_cell_shows_row_column_and_text(tmp_path, csv_backend, text):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(), cells={(3, "omega_z"): text})
    message = read_error(path)
    assert str(path) in message and "row 3 (line 4, t=1.0)" in message
    if text == "1,5":  # the comma splits the row
        assert "fields" in message
    else:
        assert f"column 'omega_z': not a number: {text!r}" in message


def test_blank_line_inside_table_is_not_skipped(tmp_path, csv_backend):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta())
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:3] + [""] + lines[3:]) + "\n\n\n")
    assert "row 3 (line 4): empty line" in read_error(path)
    path.write_text("\n".join(lines) + "\n\n\n")  # trailing blank lines are fine
    assert read_log(path).n_samples == 6


def test_row_with_extra_field_is_not_truncated(tmp_path, csv_backend):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta())
    lines = path.read_text().splitlines()
    lines[2] += ",7"
    path.write_text("\n".join(lines) + "\n")
    message = read_error(path)
    assert "row 2 (line 3, t=0.5)" in message and "fields" in message


def test_index_column_is_rejected(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta())
    lines = path.read_text().splitlines()
    path.write_text("\n".join([","+ lines[0]] + [f"{i},{line}" for i, line in enumerate(lines[1:])]) + "\n")
    assert "index column" in read_error(path)


def test_wheel_column_beyond_n_wheels(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(), add=("fn_4",))
    message = read_error(path)
    assert str(path) in message and "'fn_4'" in message and "n_wheels = 3" in message


def test_wheel_column_gap(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(), drop=("true_gap_2",))
    message = read_error(path)
    assert "'true_gap_2' missing" in message and "true_gap_1" in message


def test_contact_mask_must_fit_the_wheels(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(), cells={(2, "contact_mask"): "8"})
    assert "row 2 (t=0.5), column 'contact_mask'" in read_error(path)


def test_optional_columns_may_be_absent_and_extras_are_kept(tmp_path):
    data = {c: v for c, v in make_data().items() if c in REQUIRED_COLUMNS}
    data["wind_speed"] = np.arange(6.0)
    log = read_log(write_log((make_meta(), data), tmp_path / "min.csv"))
    assert log.columns == list(REQUIRED_COLUMNS) + ["wind_speed"]
    assert not log.has("fn_1") and log.has("t", "wind_speed")


# --- rejections: the metadata -----------------------------------------------------------


@pytest.mark.parametrize(
    "overrides, expected",
    [
        ({"format": "symslide-log/2"}, "format: expected 'symslide-log/1', got 'symslide-log/2'"),
        ({"mass": -1}, "meta.json: mass: must be > 0, got -1"),
        ({"mass": True}, "mass: expected a number"),
        ({"gravity": 0}, "gravity: must be > 0, got 0"),
        ({"sample_rate_hz": "100"}, "sample_rate_hz: expected a number"),
        ({"inertia": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]}, "inertia: must be symmetric"),
        ({"inertia": [[1, 0, 0], [0, -1, 0], [0, 0, 1]]}, "inertia: must be positive definite"),
        ({"inertia": [[1, 0], [0, 1]]}, "inertia: expected a 3x3 array"),
        ({"surface": {"point": [0, 0, 2], "normal": [0, 0, 0]}}, "surface.normal: must have non-zero length"),
        ({"controller": {"rate_hz": -5}}, "controller: rate_hz: must be > 0"),
    ],
)
def test_bad_metadata_names_the_key(tmp_path, overrides, expected):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta(**overrides))
    message = read_error(path)
    assert str(tmp_path / "bad.meta.json") in message and expected in message


def test_missing_metadata_key_and_geometry_errors(tmp_path):
    meta = make_meta()
    del meta["inertia"]
    assert "inertia: missing" in read_error(write_csv_by_hand(tmp_path, make_data(), meta))
    meta = make_meta()
    meta["geometry"]["wheel_distance"] = -0.1
    assert "meta.json: geometry.wheel_distance: must be > 0" in read_error(
        write_csv_by_hand(tmp_path, make_data(), meta))


def test_optional_metadata_may_be_absent(tmp_path):
    meta = make_meta()
    del meta["controller"], meta["surface"]
    assert read_log(write_csv_by_hand(tmp_path, make_data(), meta)).meta == meta


def test_missing_or_broken_sidecar(tmp_path):
    path = write_csv_by_hand(tmp_path, make_data(), make_meta())
    (tmp_path / "bad.meta.json").write_text('{"format": ')
    assert "bad.meta.json: invalid JSON at line 1" in read_error(path)
    (tmp_path / "bad.meta.json").unlink()
    assert "no metadata" in read_error(path)


# --- Parquet ----------------------------------------------------------------------------


def test_parquet_sidecar_wins_over_embedded_metadata(tmp_path):
    path = write_log((make_meta(description="embedded"), make_data()), tmp_path / "p.parquet")
    sidecar = tmp_path / "p.meta.json"
    sidecar.write_text(json.dumps(make_meta(description="sidecar")))
    assert read_log(path).meta["description"] == "sidecar"
    sidecar.unlink()
    assert read_log(path).meta["description"] == "embedded"


def test_parquet_embedded_metadata_is_validated(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(make_data()).replace_schema_metadata({"symslide": json.dumps(make_meta(mass=-2))})
    pq.write_table(table, tmp_path / "e.parquet")
    message = read_error(tmp_path / "e.parquet")
    assert "e.parquet [embedded 'symslide' metadata]: mass: must be > 0, got -2" in message


def test_parquet_null_cell_is_reported(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = {k: pa.array(v) for k, v in make_data().items()}
    data["vel_y"] = pa.array([0.0, 1.0, None, 0.0, 0.0, 0.0])
    pq.write_table(pa.table(data), tmp_path / "n.parquet")
    (tmp_path / "n.meta.json").write_text(json.dumps(make_meta()))
    message = read_error(tmp_path / "n.parquet")
    assert "n.parquet: row 3, column 'vel_y': missing value (null)" in message


def test_parquet_without_pyarrow_says_what_to_install(tmp_path, monkeypatch):
    path = write_log((make_meta(), make_data()), tmp_path / "p.parquet")
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    assert "install symslide[data]" in read_error(path)
    with pytest.raises(LogError, match=r"symslide\[data\]"):
        write_log((make_meta(), make_data()), tmp_path / "q.parquet")


# --- paths, access, selection -----------------------------------------------------------


def test_path_with_or_without_extension(tmp_path):
    write_log((make_meta(), make_data()), tmp_path / "run.1.csv")
    assert read_log(tmp_path / "run.1").path == tmp_path / "run.1.csv"
    assert read_log(tmp_path / "run.1.meta.json").n_samples == 6
    write_log((make_meta(), make_data()), tmp_path / "run.1.parquet")
    assert "ambiguous" in read_error(tmp_path / "run.1")
    assert "no such log" in read_error(tmp_path / "other")


def test_require_names_the_analysis_and_the_missing_columns():
    data = {c: v for c, v in make_data().items() if c in REQUIRED_COLUMNS or c.startswith("est_")}
    log = Log(make_meta(), data)
    log.require("est_fx", "est_tz", analysis="uncertainty identification")  # present: no error
    with pytest.raises(LogError) as info:
        log.require("ft_fz", "fn_1", "est_fx", analysis="discrepancy workflow")
    assert "discrepancy workflow needs column(s) ft_fz, fn_1," in str(info.value)
    with pytest.raises(LogError, match="force-torque sensor wrench needs column"):
        log.wrench("ft")
    with pytest.raises(LogError, match="fn_1, fn_2, fn_3"):
        log.normal_forces()
    assert log.wrench("est").shape == (6, 6)


def test_getitem_lists_present_columns():
    log = Log(make_meta(), make_data())
    with pytest.raises(KeyError, match="no column 'nope'; present: .*'pos_x'"):
        log["nope"]


def test_where_names_the_file_or_says_in_memory(tmp_path):
    """``Log.where`` (public: the discrepancy package's messages start with it) is the table file's
    path, or ``<in-memory log>``; a slice is in memory."""
    write_log((make_meta(), make_data()), tmp_path / "run.csv")
    log = read_log(tmp_path / "run.csv")
    assert log.where == str(tmp_path / "run.csv")
    assert Log(make_meta(), make_data()).where == "<in-memory log>" == log.slice(0.0, 1.0).where
    with pytest.raises(KeyError, match=f"{log.where}: no column 'nope'"):
        log["nope"]


def test_slice_selects_a_closed_time_window():
    log = Log(make_meta(), make_data(10))
    part = log.slice(1.0, 2.5)
    assert part.t.tolist() == [1.0, 1.5, 2.0, 2.5] and part.path is None
    assert np.array_equal(part["fn_3"], log["fn_3"][2:6]) and part.meta == log.meta
    assert log.slice(t1=0.5).n_samples == 2
    with pytest.raises(LogError, match="no samples"):
        log.slice(100, 200)


def test_optional_patterns_follow_the_spec():
    assert OPTIONAL_COLUMN_PATTERNS[0] == "est_fx" and "fn_{i}" in OPTIONAL_COLUMN_PATTERNS
    assert optional_columns(2)[-4:] == ("true_fn_1", "true_fn_2", "true_gap_1", "true_gap_2")
    assert len(REQUIRED_COLUMNS) == 20
