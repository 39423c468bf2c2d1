"""ROS bags -> logs: real bags written with rosbags (ROS 1 and ROS 2), converted and checked
against the analytic signals they were made from; bad bags and mappings get named errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags")

from rosbags.typesys import Stores, get_typestore  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from symslide.cli import main  # noqa: E402
from symslide.io import read_log  # noqa: E402
from symslide.io.rosbag import BagError, default_mapping, export_bag, import_bag, load_mapping  # noqa: E402

T0 = 1_700_000_000_500_000_000  # absolute start of the synthetic flight, ns
DURATION = 2.0
OMEGA_S = np.array([0.2, -0.1, 0.3])  # constant body rate in the source frame S, rad/s
R0 = Rotation.from_euler("xyz", [0.1, -0.05, 0.4])
# B from S: the tool points along S's x axis (a wall pusher's base_link): z_B = x_S.
BODY_AXES = {"x": [0.0, 0.0, -1.0], "y": [0.0, 1.0, 0.0], "z": [1.0, 0.0, 0.0]}
R_SB = np.column_stack([BODY_AXES[a] for a in "xyz"])
COM_S = np.array([0.01, -0.02, 0.03])  # nominal CoM in S, m
AREA = 2.0e-4  # pressure-sensor membrane area, m^2


def p_S(t):
    t = np.asarray(t, float)
    return np.column_stack([0.1 * t, 0.2 * np.sin(t), 1.0 + 0.05 * t**2])


def v_S(t):
    t = np.asarray(t, float)
    return np.column_stack([0.1 + 0 * t, 0.2 * np.cos(t), 0.1 * t])


def R_WS(t):
    return R0 * Rotation.from_rotvec(np.outer(np.atleast_1d(t), OMEGA_S))


def wrench_S(t):
    """A smooth wrench in S axes (force N, torque N m)."""
    t = np.asarray(t, float)
    f = np.column_stack([12.0 + np.sin(2 * t), 0.5 * np.cos(t), -0.3 + 0.1 * t])
    tq = np.column_stack([0.05 * np.sin(t), 0.1 + 0 * t, -0.02 * t])
    return f, tq


def fn(t, i):
    return 4.0 + i + 0.5 * np.sin(3 * np.asarray(t, float) + i)


def ns(t):
    """Absolute stamp of t seconds, exact (T0 + t * 1e9 in floats would round to 256 ns)."""
    return T0 + int(round(t * 1e9))


def _times(rate):
    return np.arange(0.0, DURATION + 1e-12, 1.0 / rate)


class BagWriter:
    """Write messages with rosbags' own writer and typestore (ROS 1 or ROS 2)."""

    def __init__(self, path, version, storage="sqlite3"):
        self.version = version
        self.ts = get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)
        if version == 1:
            from rosbags.rosbag1 import Writer

            self.writer = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
        self.conns = {}

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def T(self, name):
        return self.ts.types[name]

    def header(self, ns, frame="base_link"):
        stamp = self.T("builtin_interfaces/msg/Time")(sec=int(ns // 10**9), nanosec=int(ns % 10**9))
        H = self.T("std_msgs/msg/Header")
        return H(seq=0, stamp=stamp, frame_id=frame) if self.version == 1 else H(stamp=stamp, frame_id=frame)

    def write(self, topic, msg, ns):
        typ = msg.__msgtype__
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, typ, typestore=self.ts)
        ser = self.ts.serialize_ros1 if self.version == 1 else self.ts.serialize_cdr
        self.writer.write(self.conns[topic], int(ns), ser(msg, typ))

    def v3(self, v):
        return self.T("geometry_msgs/msg/Vector3")(x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(self, r):
        x, y, z, w = r.as_quat()
        return self.T("geometry_msgs/msg/Quaternion")(x=float(x), y=float(y), z=float(z), w=float(w))

    def pose(self, p, r):
        Pt, Pose = self.T("geometry_msgs/msg/Point"), self.T("geometry_msgs/msg/Pose")
        return Pose(position=Pt(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=self.quat(r))

    def odometry(self, topic, t, world=None):
        """The motion as Odometry; ``world``: rotation from W to the bag's world frame (e.g. NED)."""
        T = self.T
        body_v = R_WS(t).inv().apply(v_S([t]))[0]
        Rw = Rotation.identity() if world is None else Rotation.from_matrix(world)
        msg = T("nav_msgs/msg/Odometry")(
            header=self.header(ns(t), "world"), child_frame_id="base_link",
            pose=T("geometry_msgs/msg/PoseWithCovariance")(pose=self.pose(Rw.apply(p_S([t])[0]), Rw * R_WS(t)[0]),
                                                           covariance=np.zeros(36)),
            twist=T("geometry_msgs/msg/TwistWithCovariance")(
                twist=T("geometry_msgs/msg/Twist")(linear=self.v3(body_v), angular=self.v3(OMEGA_S)),
                covariance=np.zeros(36)))
        self.write(topic, msg, ns(t))

    def pose_stamped(self, topic, t, stamp=None):
        msg = self.T("geometry_msgs/msg/PoseStamped")(header=self.header(stamp if stamp is not None else ns(t)),
                                                      pose=self.pose(p_S([t])[0], R_WS(t)[0]))
        self.write(topic, msg, ns(t))

    def wrench(self, topic, t, scale_f=1.0, scale_t=1.0):
        f, tq = wrench_S([t])
        W = self.T("geometry_msgs/msg/Wrench")
        msg = self.T("geometry_msgs/msg/WrenchStamped")(
            header=self.header(ns(t)), wrench=W(force=self.v3(f[0] * scale_f), torque=self.v3(tq[0] * scale_t)))
        self.write(topic, msg, ns(t))

    def pressure(self, topic, t, i):
        msg = self.T("sensor_msgs/msg/FluidPressure")(header=self.header(ns(t)),
                                                      fluid_pressure=float(fn(t, i) / AREA), variance=0.0)
        self.write(topic, msg, ns(t))

    def float64(self, topic, value, t):
        self.write(topic, self.T("std_msgs/msg/Float64")(data=float(value)), ns(t))


def ros2_bag(path, storage="sqlite3"):
    """Odometry 200 Hz, command 100 Hz (mN, N mm), FT 500 Hz, pressure in Pa at 100 Hz."""
    with BagWriter(path, 2, storage) as w:
        for t in _times(200):
            w.odometry("/omav/odometry", t)
        for t in _times(100):
            w.wrench("/omav/wrench_command", t, scale_f=1e3, scale_t=1e3)
            for i in range(3):
                w.pressure(f"/omav/wheel_{i + 1}/pressure", t, i)
        for t in _times(500):
            w.wrench("/ft_sensor/wrench", t)
    return path


ROS2_MAPPING = {
    "time": {"rate_hz": 50.0},
    "frames": {"body_axes": BODY_AXES, "com": COM_S.tolist()},
    "meta": {"description": "synthetic ROS 2 flight", "geometry": {"preset": "3-wheel"}},
    "pose": {"topic": "/omav/odometry"},
    "cmd": {"topic": "/omav/wrench_command", "force_unit": "mN", "torque_unit": "N*mm", "point": [0.0, 0.0, 0.1]},
    "ft": {"topic": "/ft_sensor/wrench", "type": "geometry_msgs/WrenchStamped"},
    "wheels": {"topics": [f"/omav/wheel_{i}/pressure" for i in (1, 2, 3)], "unit": "Pa", "scale": AREA},
}


def expected(t):
    """The log's values at times t (s since the bag's start) from the analytic signals."""
    R = R_WS(t)
    Rm = R.as_matrix()
    out = {"pos": p_S(t) + R.apply(COM_S), "vel": v_S(t) + R.apply(np.cross(OMEGA_S, COM_S)),
           "omega": np.tile(R_SB.T @ OMEGA_S, (len(t), 1)), "R_WB": Rm @ R_SB}
    f, tq = wrench_S(t)
    out["f_B"], out["t_S_B"] = f @ R_SB, tq @ R_SB  # R_SB^T applied row-wise
    return out


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_odometry_wrench_pressure_round_trip(tmp_path, storage):
    bag = ros2_bag(tmp_path / "flight", storage)
    log = import_bag(bag, ROS2_MAPPING, out=tmp_path / "flight.parquet")
    assert log.meta["sample_rate_hz"] == 50.0
    assert log.meta["ros"]["t0_ns"] == T0
    assert log.n_samples == 101 and log.t[-1] == pytest.approx(2.0)
    ex = expected(log.t)
    np.testing.assert_allclose(log.position(), ex["pos"], atol=1e-12)  # samples coincide with messages
    np.testing.assert_allclose(log.velocity(), ex["vel"], atol=1e-9)
    np.testing.assert_allclose(log.omega(), ex["omega"], atol=1e-12)
    np.testing.assert_allclose(log.rotation(), ex["R_WB"], atol=1e-9)
    np.testing.assert_allclose(log.cmd_force(), ex["f_B"], atol=1e-9)
    # Torque about the CoM: the message's torque was about (0, 0, 0.1) in B.
    np.testing.assert_allclose(log.cmd_torque(), ex["t_S_B"] + np.cross([0.0, 0.0, 0.1], ex["f_B"]), atol=1e-9)
    ft = log.wrench("ft")
    np.testing.assert_allclose(ft[:, :3], ex["f_B"], atol=1e-9)
    np.testing.assert_allclose(ft[:, 3:], ex["t_S_B"], atol=1e-9)
    for i in range(3):
        np.testing.assert_allclose(log.normal_forces()[:, i], fn(log.t, i), rtol=1e-12)
    back = read_log(tmp_path / "flight.parquet")
    for c in log.columns:
        np.testing.assert_array_equal(back.data[c], log.data[c])
    assert back.meta["ros"]["topics"]["/omav/odometry"] == {"type": "nav_msgs/msg/Odometry", "messages": 401}


def test_ned_world_frame(tmp_path):
    """The same flight logged in a NED world frame (PX4) imports to the same log."""
    ned = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # ENU <-> NED
    with BagWriter(tmp_path / "ned.bag", 1) as w:
        for t in _times(100):
            w.odometry("/odom", t, world=ned)
            w.wrench("/cmd", t)
    mapping = {"frames": {"body_axes": BODY_AXES, "com": COM_S.tolist(), "world": "ned"},
               "pose": {"topic": "/odom"}, "cmd": {"topic": "/cmd"}}
    log = import_bag(tmp_path / "ned.bag", mapping)
    ex = expected(log.t)
    np.testing.assert_allclose(log.position(), ex["pos"], atol=1e-12)
    np.testing.assert_allclose(log.rotation(), ex["R_WB"], atol=1e-9)
    np.testing.assert_allclose(log.velocity(), ex["vel"], atol=1e-9)
    np.testing.assert_allclose(log.omega(), ex["omega"], atol=1e-12)


def test_references(tmp_path):
    """A position setpoint (PoseStamped, mm) and a push-force setpoint (Float64) -> ref_* columns."""
    with BagWriter(tmp_path / "ref.bag", 1) as w:
        for t in _times(100):
            w.odometry("/odom", t)
            w.wrench("/cmd", t)
            w.write("/setpoint", w.T("geometry_msgs/msg/PoseStamped")(
                header=w.header(ns(t)), pose=w.pose(1e3 * p_S([t])[0], R_WS(t)[0])), ns(t))
            w.float64("/push", 10.0 + t, t)
    mapping = {"pose": {"topic": "/odom"}, "cmd": {"topic": "/cmd"},
               "ref": {"topic": "/setpoint", "length_unit": "mm"}, "ref_force": {"topic": "/push"}}
    log = import_bag(tmp_path / "ref.bag", mapping)
    ref = np.column_stack([log.data[f"ref_{a}"] for a in "xyz"])
    np.testing.assert_allclose(ref, p_S(log.t), atol=1e-12)
    ref_v = np.column_stack([log.data[f"ref_v{a}"] for a in "xyz"])
    np.testing.assert_allclose(ref_v[1:-1], v_S(log.t)[1:-1], atol=1e-4)
    np.testing.assert_allclose(log.data["ref_az"][2:-2], 0.1, atol=1e-6)
    np.testing.assert_allclose(log.data["ref_fz"], 10.0 + log.t, atol=1e-12)


def test_resampling_between_messages_interpolates(tmp_path):
    """A time base off the message grid: linear for vectors, slerp for attitude, hold for cmd."""
    bag = ros2_bag(tmp_path / "flight")
    mapping = {**ROS2_MAPPING, "time": {"rate_hz": 30.0, "start": 0.013}}
    log = import_bag(bag, mapping)
    t = log.t + 0.013
    ex = expected(t)
    np.testing.assert_allclose(log.position(), ex["pos"], atol=2e-5)
    np.testing.assert_allclose(log.rotation(), ex["R_WB"], atol=1e-6)
    held = np.floor(t * 100 + 1e-9) / 100  # the command is held from its last message
    np.testing.assert_allclose(log.cmd_force(), expected(held)["f_B"], atol=1e-9)


def ros1_bag(path, stamps_ns=None):
    """PoseStamped 200 Hz (no twist: differentiated), command 100 Hz, Float64 wheels (receive time)."""
    with BagWriter(path, 1) as w:
        for k, t in enumerate(_times(200)):
            w.pose_stamped("/vicon/omav", t, None if stamps_ns is None else stamps_ns(k, t))
        for t in _times(100):
            w.wrench("/omav/wrench_command", t)
            for i in range(3):
                w.float64(f"/wheel{i + 1}/force", fn(t, i), t)
    return path


ROS1_MAPPING = {
    "frames": {"body_axes": BODY_AXES, "com": COM_S.tolist()},
    "pose": {"topic": "/vicon/omav", "type": "geometry_msgs/PoseStamped"},
    "cmd": {"topic": "/omav/wrench_command", "interpolation": "linear"},
    "wheels": {"topics": ["/wheel1/force", "/wheel2/force", "/wheel3/force"]},
}


def test_ros1_posestamped_float64_to_csv(tmp_path):
    bag = ros1_bag(tmp_path / "flight.bag")
    log = import_bag(bag, ROS1_MAPPING, out=tmp_path / "flight.csv")
    assert log.meta["ros"]["twist"] == "finite differences of the resampled pose"
    assert log.n_samples == 201
    ex = expected(log.t)
    np.testing.assert_allclose(log.position(), ex["pos"], atol=1e-12)
    np.testing.assert_allclose(log.rotation(), ex["R_WB"], atol=1e-9)
    inner = slice(1, -1)  # central differences inside, one-sided at the ends
    np.testing.assert_allclose(log.velocity()[inner], ex["vel"][inner], atol=2e-4)
    np.testing.assert_allclose(log.omega()[inner], ex["omega"][inner], atol=1e-4)
    np.testing.assert_allclose(log.cmd_force(), ex["f_B"], atol=1e-9)
    np.testing.assert_allclose(log.normal_forces()[:, 2], fn(log.t, 2), rtol=1e-12)
    back = read_log(tmp_path / "flight.csv")
    for c in log.columns:
        np.testing.assert_array_equal(back.data[c], log.data[c])


def test_export_then_import_is_the_identity(tmp_path):
    log = import_bag(ros2_bag(tmp_path / "flight"), ROS2_MAPPING)
    for version, target in ((1, tmp_path / "again.bag"), (2, tmp_path / "again")):
        export_bag(log, target, version=version)
        back = import_bag(target, default_mapping(log))
        assert back.n_samples == log.n_samples
        for c in log.columns:
            np.testing.assert_allclose(back.data[c], log.data[c], atol=1e-9, err_msg=f"{version}: {c}")


def test_cli_import_then_stability(tmp_path, capsys):
    bag = ros2_bag(tmp_path / "flight")
    mapping = tmp_path / "map.toml"
    mapping.write_text(
        '[frames]\nbody_axes = { x = [0.0, 0.0, -1.0], y = [0.0, 1.0, 0.0], z = [1.0, 0.0, 0.0] }\n'
        '[pose]\ntopic = "/omav/odometry"\n'
        '[cmd]\ntopic = "/omav/wrench_command"\nforce_unit = "mN"\ntorque_unit = "N*mm"\n'
        '[wheels]\ntopics = ["/omav/wheel_1/pressure", "/omav/wheel_2/pressure", "/omav/wheel_3/pressure"]\n'
        f'unit = "Pa"\nscale = {AREA}\n')
    out = tmp_path / "flight.parquet"
    assert main(["import", str(bag), "--map", str(mapping), "--out", str(out), "--json", str(tmp_path / "i.json")]) == 0
    info = json.loads((tmp_path / "i.json").read_text())
    assert info["n_samples"] == 201 and "fn_3" in info["columns"]
    assert main(["stability", str(out), "--json", str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["n_samples"] == 201 and math.isfinite(s["alpha_min"])
    assert isinstance(s["normal_force_criterion"], dict)
    capsys.readouterr()
    mapping.write_text(mapping.read_text().replace("/omav/odometry", "/omav/odom"))
    assert main(["import", str(bag), "--map", str(mapping), "--out", str(out)]) == 2
    assert "'/omav/odom' (pose.topic) not in the bag" in capsys.readouterr().err


# --- errors ---------------------------------------------------------------------------------


def test_missing_topic_is_named(tmp_path):
    bag = ros2_bag(tmp_path / "flight")
    bad = {**ROS2_MAPPING, "ft": {"topic": "/ft/missing"}}
    with pytest.raises(BagError, match=r"flight: topic '/ft/missing' \(ft.topic\) not in the bag; its topics: \["):
        import_bag(bag, bad)


def test_wrong_message_type_is_named(tmp_path):
    bag = ros1_bag(tmp_path / "flight.bag")
    bad = {"pose": ROS1_MAPPING["pose"], "cmd": {"topic": "/wheel1/force"}}
    with pytest.raises(BagError, match=r"topic '/wheel1/force' \(cmd.topic\) has message type std_msgs/msg/Float64, "
                                       r"expected geometry_msgs/msg/WrenchStamped"):
        import_bag(bag, bad)
    declared = {**ROS1_MAPPING, "pose": {"topic": "/vicon/omav", "type": "nav_msgs/Odometry"}}
    with pytest.raises(BagError, match=r"'/vicon/omav' \(pose.topic\) has message type geometry_msgs/msg/PoseStamped, "
                                       r"expected nav_msgs/msg/Odometry"):
        import_bag(bag, declared)


def test_non_monotonic_stamps_are_named(tmp_path):
    # Message 51 carries a header stamp earlier than message 50's (a clock jump).
    def stamps(k, t):
        return T0 + (t - 0.1 if k == 50 else t) * 1e9

    bag = ros1_bag(tmp_path / "flight.bag", stamps_ns=stamps)
    with pytest.raises(BagError, match=r"flight.bag: topic '/vicon/omav': header stamps not strictly "
                                       r"increasing at message 51"):
        import_bag(bag, ROS1_MAPPING)
    # The receive times are fine: importing on them works.
    log = import_bag(bag, {**ROS1_MAPPING, "bag": {"stamps": "receive"}})
    assert log.n_samples == 201


def test_gap_in_a_topic_is_named(tmp_path):
    with BagWriter(tmp_path / "gap.bag", 1) as w:
        for t in _times(100):
            if not 0.8 < t < 1.6:
                w.pose_stamped("/vicon/omav", t)
            w.wrench("/omav/wrench_command", t)
    mapping = {"pose": {"topic": "/vicon/omav"}, "cmd": {"topic": "/omav/wrench_command"}}
    with pytest.raises(BagError, match=r"topic '/vicon/omav': 0.8.? s without messages .* time.max_gap = 0.5 s"):
        import_bag(tmp_path / "gap.bag", mapping)
    assert import_bag(tmp_path / "gap.bag", {**mapping, "time": {"max_gap": 1.0}}).n_samples == 201


@pytest.mark.parametrize("change, message", [
    ({"pose": {"topic": "/p", "colour": "red"}}, r"pose.colour: unknown key"),
    ({"extra": {}}, r"unknown section\(s\) \['extra'\]"),
    ({"cmd": {"topic": "/c", "force_unit": "lbf"}}, r"cmd.force_unit: unknown unit 'lbf'"),
    ({"frames": {"body_axes": {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, -1]}}}, r"frames.body_axes: .*right-handed"),
    ({"wheels": {"topics": ["/a", "/b"]}}, r"wheels.topics: 2 topics for geometry.n_wheels = 3"),
    ({"time": {"rate_hz": 0}}, r"time.rate_hz: must be > 0"),
    ({"cmd": None}, r"cmd: missing"),
    ({"meta": {"geometry": "3-wheel"}}, r"meta.geometry: must be a table"),
    ({"meta": {"geometry": {"preset": "5-wheel"}}}, r"meta.geometry.preset: "),
    ({"pose": {"topic": "/p", "twist": "message"}, "twist": {"topic": "/t"}}, r"pose.twist: a \[twist\] section"),
])
def test_mapping_errors_name_the_key(change, message):
    raw = {"pose": {"topic": "/p"}, "cmd": {"topic": "/c"}}
    raw.update({k: v for k, v in change.items() if v is not None})
    for k in [k for k, v in change.items() if v is None]:
        raw.pop(k)
    with pytest.raises(BagError, match=message):
        load_mapping(raw, source="map.toml")


def test_missing_bag_and_mapping_files(tmp_path):
    with pytest.raises(BagError, match=r"nothere.bag: no such bag"):
        import_bag(tmp_path / "nothere.bag", ROS1_MAPPING)
    with pytest.raises(BagError, match=r"nomap.toml: no such mapping file"):
        load_mapping(tmp_path / "nomap.toml")


@pytest.mark.slow
def test_simulated_log_through_a_bag_is_accepted_by_discrepancy(tmp_path):
    """A simulated flight, written as a ROS 2 bag and imported back, goes through the model-gap workflow."""
    from symslide.cli import main
    from symslide.loop.python import simulate
    from symslide.sim.scenario import scenario_from_dict

    raw = {"scenario": {"name": "bagged", "model": "planar", "duration": 5.0, "dt": 5e-4, "seed": 3},
           "geometry": {"preset": "planar"},
           "contact": {"mode": "compliant", "stiffness": 5e3, "damping": 60.0, "mu_roll": 0.06, "mu_lateral": 0.06},
           "reference": {"standoff": 0.05, "press_depth": 0.15, "approach_time": 0.8, "push_start": 0.8,
                         "push_force": 15.0, "slide_start": 1.5, "slide_axes": ["x"], "a_max": 1.0, "period": 1.75,
                         "cycles": 2},
           "controller": {"name": "normal-force", "rate_hz": 100.0}}
    log = simulate(scenario_from_dict(raw), plant="compiled").log
    export_bag(log, tmp_path / "flight", version=2)
    back = import_bag(tmp_path / "flight", default_mapping(log), out=tmp_path / "flight.parquet")
    assert back.n_samples == log.n_samples
    out = tmp_path / "gap.json"
    assert main(["discrepancy", str(tmp_path / "flight.parquet"), "--quick", "--candidates", "pressure_gain",
                 "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert {"effects", "gap_before", "gap_after", "unexplained"} <= set(result)
