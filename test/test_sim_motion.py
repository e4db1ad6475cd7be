"""The simulator with a moving robot: sweep_sim's /tf and /tf_static read back with rosbag follow the path, late
odometry is stamped late, every beam is cast from the robot's true pose at its own time, a standing robot gives
the bag it always gave, and bad motion options exit 2 with one line."""
import hashlib
import io
import math

import numpy as np
import pytest
import yaml

from lidar_sweep.geometry import Mount
from lidar_sweep.robot_motion import RobotBase, true_sweep_base_pose
from lidar_sweep.scene import load_scene, surface_error
from lidar_sweep.sim import RigSimulator
from lidar_sweep.tools.sweep_sim import main

rosbag = pytest.importorskip("rosbag")

T0 = 1700000000.0
RIG = (0.1, 0.0, 0.4)          # the default base_link -> sweep_base offset


def record(folder, name, *options):
    out = folder / (name + ".bag")
    assert main(list(options) + ["-o", str(out)]) == 0
    return out, yaml.safe_load(out.with_suffix(".truth.yaml").read_text())


def read_tf(path, topic="/tf"):
    """[(receive time, TransformStamped)] of every transform on ``topic``."""
    with rosbag.Bag(str(path)) as bag:
        return [(t.to_sec(), tf) for _, msg, t in bag.read_messages(topics=[topic]) for tf in msg.transforms]


def planar(transforms):
    """stamps, x, y, yaw arrays of TransformStamped messages (rotations about z only)."""
    stamps = np.array([tf.header.stamp.to_sec() for tf in transforms])
    x = np.array([tf.transform.translation.x for tf in transforms])
    y = np.array([tf.transform.translation.y for tf in transforms])
    q = [tf.transform.rotation for tf in transforms]
    assert max(abs(r.x) + abs(r.y) for r in q) < 1e-12
    yaw = np.unwrap([2.0 * math.atan2(r.z, r.w) for r in q])
    return stamps, x, y, yaw


@pytest.fixture(scope="module")
def circle(tmp_path_factory):
    return record(tmp_path_factory.mktemp("circle"), "circle", "--motion", "circle", "--duration", "6",
                  "--speed", "60")


def test_a_moving_recording_has_odometry_on_tf_and_the_rig_on_tf_static(circle):
    path, truth = circle
    with rosbag.Bag(str(path)) as bag:
        info = bag.get_type_and_topic_info().topics
        static_headers = [c.header for c in bag._get_connections(topics=["/tf_static"])]
    assert {t: i.msg_type for t, i in info.items()} == {
        "/scan": "sensor_msgs/LaserScan", "/servo/angle": "lidar_sweep/ServoAngle", "/tf": "tf2_msgs/TFMessage",
        "/tf_static": "tf2_msgs/TFMessage"}
    # Latched, so rosbag play latches it again (the header reads back as bytes).
    assert [h.get("latching") for h in static_headers] in (["1"], [b"1"])
    static = read_tf(path, "/tf_static")
    assert len(static) == 1
    received, rig = static[0]
    assert (rig.header.frame_id, rig.child_frame_id) == ("base_link", "sweep_base")
    translation, rotation = rig.transform.translation, rig.transform.rotation
    assert (translation.x, translation.y, translation.z) == RIG
    assert (rotation.x, rotation.y, rotation.z, rotation.w) == (0.0, 0.0, 0.0, 1.0)
    assert rig.header.stamp.to_sec() == pytest.approx(T0 - 0.02) and 0 < received - (T0 - 0.02) < 0.011
    odometry = read_tf(path)
    assert {(tf.header.frame_id, tf.child_frame_id) for _, tf in odometry} == {("odom", "base_link")}
    stamps = np.array([tf.header.stamp.to_sec() for _, tf in odometry])
    received = np.array([t for t, _ in odometry])
    # 50 Hz from one sample before the first beam to the first at or after the last, so TF covers every beam.
    np.testing.assert_allclose(np.diff(stamps), 0.02, atol=1e-6)      # float seconds near 1.7e9
    assert stamps[0] == pytest.approx(T0 - 0.02) and stamps[-1] == pytest.approx(T0 + 6.0) and len(stamps) == 302
    assert received[0] > static[0][0]                                 # the rig's transform comes first
    assert np.all((received - stamps > 0) & (received - stamps < 0.011))
    assert np.all(np.diff(received) > 0)
    assert truth["counts"]["tf_messages"] == 302 and truth["topics"]["tf"] == "/tf"


def test_circle_odometry_follows_the_circle_at_the_speed_and_yaw_rate(circle):
    path, truth = circle
    stamps, x, y, yaw = planar([tf for _, tf in read_tf(path)])
    speed, yaw_rate = 0.25, math.radians(25.0)        # the defaults
    radius = speed / yaw_rate
    # base_link starts behind sweep_base (at the scene's origin), facing +x, and turns left about (−0.1, r).
    assert stamps[1] == pytest.approx(T0)
    assert (x[1], y[1], yaw[1]) == (pytest.approx(-RIG[0]), pytest.approx(0.0), pytest.approx(0.0))
    np.testing.assert_allclose(np.hypot(x + RIG[0], y - radius), radius, atol=1e-9)
    np.testing.assert_allclose(np.hypot(np.diff(x), np.diff(y)) / np.diff(stamps), speed, rtol=1e-3)
    np.testing.assert_allclose(np.diff(yaw) / np.diff(stamps), yaw_rate, rtol=1e-6)
    heights = [tf.transform.translation.z for _, tf in read_tf(path)]
    assert set(heights) == {-RIG[2]}                    # base_link on the floor, 0.4 m below the laser
    motion = truth["motion"]
    assert motion["kind"] == "circle" and motion["drive_speed"] == 0.25 and motion["yaw_rate"] == 25.0
    assert motion["radius"] == pytest.approx(radius) and motion["base_to_sweep"] == [0.1, 0.0, 0.4, 0.0]
    assert motion["odometry"]["latency"] == 0.0 and motion["odometry"]["noise"]["seed"][0] == 1


def compose(base, rig):
    """The sweep base pose in odom from planar odom->base_link and base_link->sweep_base (x, y, yaw)."""
    stamps, x, y, yaw = base
    bx, by, byaw = rig
    return x + np.cos(yaw) * bx - np.sin(yaw) * by, y + np.sin(yaw) * bx + np.cos(yaw) * by, yaw + byaw


def test_truth_rebuilds_the_pose_that_exact_odometry_reports(circle):
    path, truth = circle
    transforms = [tf for _, tf in read_tf(path)]
    stamps = planar(transforms)[0]
    x, y, yaw = compose(planar(transforms), (RIG[0], RIG[1], 0.0))
    rotations, translations = true_sweep_base_pose(path.with_suffix(".truth.yaml"), stamps)
    np.testing.assert_allclose(translations, np.stack([x, y, np.zeros_like(x)], axis=1), atol=1e-9)
    np.testing.assert_allclose(rotations[:, 0, 0], np.cos(yaw), atol=1e-9)
    np.testing.assert_allclose(rotations[:, 1, 0], np.sin(yaw), atol=1e-9)
    np.testing.assert_allclose(rotations[:, 2], [[0.0, 0.0, 1.0]] * len(stamps))
    # A standing recording's truth (no motion) is the scene's origin throughout.
    rotations, translations = true_sweep_base_pose({"seed": 1}, [T0, T0 + 5])
    np.testing.assert_array_equal(rotations, [np.eye(3)] * 2)
    np.testing.assert_array_equal(translations, np.zeros((2, 3)))


def test_points_at_the_true_pose_lie_on_the_scene(circle):
    """End to end from the bag: each beam projected by the true mount at its own time and moved by the truth's
    pose at that time lands on the scene's surfaces (noise only), while ignoring the motion smears it."""
    path, truth = circle
    mount = Mount.preset("perpendicular")
    times, bearings, ranges = [], [], []
    with rosbag.Bag(str(path)) as bag:
        for _, scan, _ in bag.read_messages(topics=["/scan"]):
            n = len(scan.ranges)
            # Stamped at the end of the revolution (the manufacturer's driver): beam i at end − scan_time + i·Δt.
            times.append(scan.header.stamp.to_sec() - scan.scan_time + np.arange(n) * scan.time_increment)
            bearings.append(scan.angle_min + np.arange(n) * scan.angle_increment)
            ranges.append(np.asarray(scan.ranges))
    times, bearings, ranges = (np.concatenate(a) for a in (times, bearings, ranges))
    ok = np.isfinite(ranges) & (ranges > 0.02)
    times, bearings, ranges = times[ok], bearings[ok], ranges[ok]
    from lidar_sweep.sim import ServoModel
    servo = ServoModel(**{k: v for k, v in truth["servo"].items() if k != "limits"}, limits=tuple(
        truth["servo"]["limits"]))
    local = mount.project(ranges, bearings, servo.shaft(times))
    rotations, translations = true_sweep_base_pose(truth, times)
    world = np.einsum("nij,nj->ni", rotations, local) + translations
    scene = load_scene("room")
    moved, unmoved = surface_error(scene, world), surface_error(scene, local)
    assert moved["rms"] < 0.012 and moved["p95"] < 0.022, moved
    assert unmoved["rms"] > 0.1, unmoved


def true_pose_by_hand(kind, times, t_start, speed=0.25, yaw_rate=25.0):
    """sweep_base (x, y, yaw) in the world for the default start and rig, worked out independently."""
    tau = np.asarray(times) - t_start
    omega = math.radians(yaw_rate)
    if kind == "circle":
        heading = omega * tau
        bx, by = -RIG[0] + speed / omega * np.sin(heading), speed / omega * (1 - np.cos(heading))
    elif kind == "spin":
        heading = omega * tau
        bx, by = np.full(tau.shape, -RIG[0]), np.zeros(tau.shape)
    else:
        heading = np.zeros(tau.shape)
        bx, by = -RIG[0] + speed * tau, np.zeros(tau.shape)
    return bx + RIG[0] * np.cos(heading), by + RIG[0] * np.sin(heading), heading


@pytest.mark.parametrize("kind, scene", [("circle", "room"), ("spin", "room"), ("straight", "corridor")])
def test_exact_ranges_agree_with_an_independent_ray_cast_from_the_true_pose(kind, scene):
    scene = load_scene(scene)
    mount = Mount.preset("perpendicular")
    base = RobotBase(kind, t_start=T0, yaw_rate=30.0 if kind == "spin" else None)
    moving = RigSimulator(scene, mount, seed=4, base=base)
    standing = RigSimulator(scene, mount, seed=4)
    checked = 0
    for revolution, still in zip(moving.revolutions(3.0, t0=T0), standing.revolutions(3.0, t0=T0)):
        origins, directions = mount.rays(revolution.bearings, revolution.shaft_angles)
        x, y, yaw = true_pose_by_hand(kind, revolution.times, T0, yaw_rate=30.0 if kind == "spin" else 25.0)
        c, s = np.cos(yaw), np.sin(yaw)
        world_origins = np.stack([c * origins[:, 0] - s * origins[:, 1] + x,
                                  s * origins[:, 0] + c * origins[:, 1] + y, origins[:, 2]], axis=1)
        world_directions = np.stack([c * directions[:, 0] - s * directions[:, 1],
                                     s * directions[:, 0] + c * directions[:, 1], directions[:, 2]], axis=1)
        np.testing.assert_allclose(revolution.exact_ranges, scene.ray_cast(world_origins, world_directions),
                                   rtol=1e-9, atol=1e-9)
        checked += revolution.exact_ranges.size
        np.testing.assert_array_equal(revolution.shaft_angles, still.shaft_angles)   # the servo is untouched
    assert checked > 25 * 447
    # Late in the run the robot has moved: the rays see other ranges than a standing rig's (along the corridor
    # only those that reach its ends and the objects in it).
    differ = np.abs(np.nan_to_num(revolution.exact_ranges - still.exact_ranges, posinf=9, neginf=9))
    assert np.mean(differ > 0.02) > (0.02 if kind == "straight" else 0.2)


def test_spin_turns_in_place_at_its_rate(tmp_path):
    path, _ = record(tmp_path, "spin", "--motion", "spin", "--duration", "3")
    stamps, x, y, yaw = planar([tf for _, tf in read_tf(path)])
    np.testing.assert_allclose(x, -RIG[0], atol=1e-12)
    np.testing.assert_allclose(y, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.diff(yaw) / np.diff(stamps), math.radians(30.0), rtol=1e-6)


def test_stop_and_go_stops_and_goes(tmp_path):
    path, truth = record(tmp_path, "sng", "--motion", "stop-and-go", "--duration", "9", "--stop-and-go", "2", "1")
    stamps, x, y, yaw = planar([tf for _, tf in read_tf(path)])
    middle = (stamps[1:] + stamps[:-1]) / 2 - T0
    speed = np.hypot(np.diff(x), np.diff(y)) / np.diff(stamps)
    turn = np.diff(yaw) / np.diff(stamps)
    phase = np.mod(middle, 3.0)
    standing, cruising = phase > 2.0, (phase > 0.3) & (phase < 1.7)
    assert standing.sum() > 100 and cruising.sum() > 150
    np.testing.assert_allclose(speed[standing], 0.0, atol=1e-9)
    np.testing.assert_allclose(turn[standing], 0.0, atol=1e-9)
    np.testing.assert_allclose(speed[cruising], 0.25, rtol=1e-3)
    np.testing.assert_allclose(turn[cruising], math.radians(25.0), rtol=1e-6)
    # Speeding up and slowing down take a moment, no jump: the speed changes by little from sample to sample.
    assert np.max(np.abs(np.diff(speed))) < 0.25 * 0.02 / 0.25 * 1.7
    assert truth["motion"]["stop_and_go"] == [2.0, 1.0] and truth["motion"]["kind"] == "stop-and-go"
    # Along the same circle as the circle motion.
    radius = 0.25 / math.radians(25.0)
    np.testing.assert_allclose(np.hypot(x + RIG[0], y - radius), radius, atol=1e-9)


@pytest.mark.parametrize("latency", [0.02, 0.05])
def test_late_odometry_carries_the_pose_from_latency_before_its_stamp(tmp_path, circle, latency):
    exact_path, _ = circle
    path, truth = record(tmp_path, "late", "--motion", "circle", "--duration", "6", "--speed", "60",
                         "--odom-latency", str(latency))
    assert truth["motion"]["odometry"]["latency"] == latency
    exact = planar([tf for _, tf in read_tf(exact_path)])
    late = planar([tf for _, tf in read_tf(path)])
    np.testing.assert_array_equal(late[0], exact[0])                # same stamps ...
    x, y, yaw = true_pose_by_hand("circle", late[0] - latency, T0)
    base_x, base_y = x - RIG[0] * np.cos(yaw), y - RIG[0] * np.sin(yaw)
    np.testing.assert_allclose(late[1], base_x, atol=1e-9)          # ... the poses from latency s earlier
    np.testing.assert_allclose(late[2], base_y, atol=1e-9)
    np.testing.assert_allclose(late[3], yaw, atol=1e-9)
    lag = np.hypot(late[1] - exact[1], late[2] - exact[2])
    assert np.median(lag) == pytest.approx(0.25 * latency, rel=0.01)
    # The scans are those of exact odometry: only the TF is late.
    with rosbag.Bag(str(exact_path)) as a, rosbag.Bag(str(path)) as b:
        first = [m.ranges for _, m, _ in a.read_messages(topics=["/scan"])]
        second = [m.ranges for _, m, _ in b.read_messages(topics=["/scan"])]
    assert len(first) == len(second)
    for one, other in zip(first, second):
        np.testing.assert_array_equal(one, other)


def test_odometry_noise_is_a_reproducible_random_walk(tmp_path, circle):
    exact = planar([tf for _, tf in read_tf(circle[0])])
    runs = [planar([tf for _, tf in read_tf(record(tmp_path, name, "--motion", "circle", "--duration", "6",
                                                   "--speed", "60", "--odom-noise", "0.01", "1", "--seed", seed
                                                   )[0])])
            for name, seed in (("a", "1"), ("b", "1"), ("c", "2"))]
    for k in (1, 2, 3):
        np.testing.assert_array_equal(runs[0][k], runs[1][k])           # same seed, same drift
        assert not np.array_equal(runs[0][k], runs[2][k])
    error = runs[0][1] - exact[1]
    assert error[0] == 0.0                                             # starts at the true pose
    steps = np.diff(error)
    assert np.std(steps) == pytest.approx(0.01 * math.sqrt(0.02), rel=0.15)   # σ per √s at 50 Hz
    yaw_steps = np.diff(runs[0][3] - exact[3])
    assert np.std(yaw_steps) == pytest.approx(math.radians(1.0) * math.sqrt(0.02), rel=0.15)


def bag_digest(path):
    """md5 over every message in order: topic, receive time (ns) and serialised bytes."""
    digest = hashlib.md5()
    with rosbag.Bag(str(path)) as bag:
        for topic, msg, t in bag.read_messages():
            buffer = io.BytesIO()
            msg.serialize(buffer)
            digest.update(topic.encode())
            digest.update(str(t.to_nsec()).encode())
            digest.update(buffer.getvalue())
    return digest.hexdigest()


# Digests of bags written by sweep_sim before the robot could move (main at e495dc9), by bag_digest.
STANDING = [
    (["--duration", "3"], "24e729ccbd411882dfe44bf2f488382a"),
    (["--format", "student", "--duration", "2", "--seed", "4"], "efe6711c80a2f76c92383f7168b1fe7b"),
    (["--mount", "parallel", "--duration", "2.5", "--speed", "50", "--profile", "smooth", "--angle-stamp-jitter",
      "0.001", "--scene", "corridor"], "d93e2c32f718bed241442563ddb09176"),
]


@pytest.mark.parametrize("argv, digest", STANDING)
def test_a_standing_robot_writes_the_bag_it_always_wrote(tmp_path, argv, digest):
    path, truth = record(tmp_path, "standing", *argv)
    assert bag_digest(path) == digest
    assert truth["motion"]["kind"] == "none" and truth["motion"]["tf"] is False
    path, _ = record(tmp_path, "none", *(argv + ["--motion", "none"]))
    assert bag_digest(path) == digest


def test_odom_tf_with_a_standing_robot_adds_only_the_frames(tmp_path):
    plain, _ = record(tmp_path, "plain", "--duration", "2")
    framed, truth = record(tmp_path, "framed", "--duration", "2", "--odom-tf")
    def messages(bag):
        out = []
        for topic, msg, t in bag.read_messages(topics=["/scan", "/servo/angle"]):
            buffer = io.BytesIO()
            msg.serialize(buffer)
            out.append((topic, t, buffer.getvalue()))
        return out

    with rosbag.Bag(str(plain)) as a, rosbag.Bag(str(framed)) as b:
        assert messages(a) == messages(b)
    stamps, x, y, yaw = planar([tf for _, tf in read_tf(framed)])
    assert len(stamps) == 102 and set(x) == {-RIG[0]} and set(y) == {0.0} and set(yaw) == {0.0}
    assert truth["motion"]["tf"] is True and len(read_tf(framed, "/tf_static")) == 1


def exit_status(argv):
    try:
        return main(argv)
    except SystemExit as stop:
        return stop.code


@pytest.mark.parametrize("args, expected", [
    (["--motion", "fly"], "invalid choice"),
    (["--motion", "straight", "--duration", "30"], "leaves room 'walls'"),
    (["--motion", "circle", "--start", "0.8", "-0.5", "0"], "runs into sphere 'ball'"),
    (["--motion", "circle", "--radius", "2.5"], "leaves room 'walls'"),
    (["--motion", "circle", "--scene", "corridor"], "leaves room 'walls'"),
    (["--drive-speed", "0.3"], "--drive-speed is not used by --motion none"),
    (["--motion", "spin", "--drive-speed", "0.3"], "--drive-speed is not used by --motion spin"),
    (["--motion", "straight", "--yaw-rate", "10"], "--yaw-rate is not used by --motion straight"),
    (["--motion", "circle", "--radius", "0.5", "--yaw-rate", "20"], "--radius and --yaw-rate"),
    (["--motion", "circle", "--radius", "0.01"], "--radius"),
    (["--motion", "spin", "--yaw-rate", "0"], "--yaw-rate must not be 0"),
    (["--motion", "circle", "--drive-speed", "9"], "--drive-speed"),
    (["--motion", "circle", "--odom-rate", "0"], "--odom-rate"),
    (["--motion", "circle", "--odom-latency", "-0.1"], "--odom-latency"),
    (["--motion", "circle", "--odom-noise", "-1", "0"], "--odom-noise"),
    (["--odom-latency", "0.02"], "--odom-latency is for the odometry"),
    (["--motion", "stop-and-go", "--stop-and-go", "0", "1"], "--stop-and-go"),
    (["--motion", "circle", "--stop-and-go", "2", "1"], "--stop-and-go is not used by --motion circle"),
    (["--motion", "circle", "--start", "0", "0"], "expected 3 arguments"),
    (["--motion", "circle", "--clearance", "-1"], "--clearance"),
])
def test_bad_motion_options_exit_2_with_one_line(tmp_path, capsys, args, expected):
    assert exit_status(["-o", str(tmp_path / "out.bag"), "--duration", "20"] + args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sweep_sim: error: ") and expected in err, err
    assert not list(tmp_path.iterdir())


def test_the_default_paths_leave_room_to_drive_in_the_room_and_straight_runs_fit_the_corridor():
    room, corridor = load_scene("room"), load_scene("corridor")
    for kind in ("circle", "spin", "stop-and-go"):
        assert RobotBase(kind).clearance_problem(room, 0.0, 600.0) is None, kind
    assert RobotBase("straight").clearance_problem(corridor, 0.0, 55.0) is None
    assert "leaves room" in RobotBase("straight").clearance_problem(corridor, 0.0, 70.0)
    # Under the table between its legs there is room (the top is above the rig); into a leg there is not.
    assert RobotBase("straight", start=(1.0, -1.4, 0.0)).clearance_problem(room, 0.0, 8.0) is None
    problem = RobotBase("straight", start=(1.0, -1.075, 0.0)).clearance_problem(room, 0.0, 8.0)
    assert problem and "table_leg_3" in problem, problem
