"""The sweep_assembler node's own parameters, each against a node with another value fed the same `rosbag play`
(real roscore, real processes): obstacle_empty, obstacle_bins and a non-default height band, publish_tf,
reorder_window, max_pass_time, hold_time; its refusal of bad parameters; its diagnostics' rates."""
import math
import subprocess

import numpy as np
import pytest
import rosbag
import rosgraph

from lidar_sweep.live import ARRIVAL_GRACE
from lidar_sweep.rosmsg import msg_to_cloud

import bagtools
from test_live_support import (
    PY,
    REPO,
    Processes,
    assembler_argv,
    read_recording,
    record_argv,
    subscribed,
    wait_for,
    wait_for_scans,
)

RATE = 2.0      # rosbag play -r


@pytest.fixture
def sim_time(roscore):
    master = rosgraph.Master("/lidar_sweep_live_test")
    yield master
    if master.hasParam("/use_sim_time"):
        master.deleteParam("/use_sim_time")


@pytest.fixture
def procs(tmp_path):
    processes = Processes(tmp_path)
    yield processes
    processes.close()


def run_nodes(procs, tmp_path, bag, namespace, nodes, scans, rate=RATE):
    """Play ``bag`` into ``namespace`` for every node of ``nodes`` ({name: params}); each node's outputs are
    remapped to ``namespace/NAME/...``. Returns the recording (outputs, /tf, /diagnostics)."""
    recording = tmp_path / "recorded.bag"
    topics = ["/tf", "/diagnostics"]
    for name in nodes:
        topics += ["%s/%s/cloud" % (namespace, name), "%s/%s/obstacle_scan" % (namespace, name)]
    recorder = procs.start("record", record_argv(recording, topics, "recorder_params"))
    for name in nodes:
        wait_for(subscribed("%s/%s/cloud" % (namespace, name), "/recorder_params"), 30, "the recorder", procs=procs)
    rosgraph.Master("/lidar_sweep_live_test").setParam("/use_sim_time", True)
    for name, params in nodes.items():
        argv = assembler_argv(name, namespace, **params) + [
            "sweep/cloud:=%s/%s/cloud" % (namespace, name),
            "sweep/obstacle_scan:=%s/%s/obstacle_scan" % (namespace, name)]
        procs.start(name, argv)
    for name in nodes:
        node = "%s/%s" % (namespace, name)
        wait_for(subscribed("%s/scan" % namespace, node), 30, "%s to subscribe" % node, procs=procs)
        wait_for(subscribed("%s/servo/angle" % namespace, node), 30, "%s to subscribe" % node, procs=procs)
    player = procs.start("player", ["rosbag", "play", "--clock", "-q", "--wait-for-subscribers", "-d", "2",
                                    "-r", str(rate), str(bag), "/scan:=%s/scan" % namespace,
                                    "/servo/angle:=%s/servo/angle" % namespace])
    try:
        assert player.wait(120) == 0, procs.describe()
    except subprocess.TimeoutExpired:
        raise AssertionError("rosbag play did not finish\n" + procs.describe())
    for name in nodes:
        wait_for_scans(procs, "%s/%s" % (namespace, name), scans)
        node_proc = [p for p in procs.procs if p.name == name][0]
        assert node_proc.poll() is None, procs.describe()
    procs.stop(recorder)
    return recording


def statuses(recording, node):
    """[(receive time, {key: value})] of the node's diagnostics in the recording."""
    out = []
    for t, msg in read_recording(recording, "/diagnostics"):
        for status in msg.status:
            if status.name.startswith(node.strip("/") + ":"):
                out.append((t, {v.key: v.value for v in status.values}))
    return out


def clouds(recording, topic):
    return [msg_to_cloud(m) for m in sorted((m for _, m in read_recording(recording, topic)),
                                            key=lambda m: m.header.seq)]


def box_horizontal_distance(bearings):
    """Horizontal distance from the axis to the box's walls along each bearing (the walls are vertical)."""
    c, s = np.cos(bearings), np.sin(bearings)
    with np.errstate(divide="ignore"):
        along_x = np.where(c > 0, bagtools.BOX.high[0] / c, np.where(c < 0, bagtools.BOX.low[0] / c, np.inf))
        along_y = np.where(s > 0, bagtools.BOX.high[1] / s, np.where(s < 0, bagtools.BOX.low[1] / s, np.inf))
    return np.minimum(along_x, along_y)


def test_obstacle_scan_parameters_height_band_tf_and_rates(roscore, sim_time, procs, tmp_path):
    bag = tmp_path / "box.bag"
    scans = bagtools.write_wall_bag(str(bag), duration=12.0, scene="box")
    common = {"scan_stamp": "end"}
    nodes = {
        # A band at table height, free bearings reported as inf, 2 degree bins, no TF.
        "band": dict(common, obstacle_empty="inf", obstacle_bins=180, min_height=0.5, max_height=1.0,
                     publish_tf="false"),
        # A band around the floor (z = -0.45) only, 4 degree bins, TF on (the default).
        "floor": dict(common, obstacle_bins=90, min_height=-0.5, max_height=-0.4),
    }
    recording = run_nodes(procs, tmp_path, bag, "/lp", nodes, scans)

    band = [m for _, m in read_recording(recording, "/lp/band/obstacle_scan")][-1]
    floor = [m for _, m in read_recording(recording, "/lp/floor/obstacle_scan")][-1]
    assert len(band.ranges) == 180 and band.angle_increment == pytest.approx(math.radians(2.0))
    assert len(floor.ranges) == 90 and floor.angle_increment == pytest.approx(math.radians(4.0))
    # The perpendicular sweep of +-60 deg sees bearings -60..60 and (backwards) 120..240 only.
    ranges = np.asarray(band.ranges, dtype=np.float64)
    bearings = band.angle_min + np.arange(180) * band.angle_increment
    degrees = np.mod(np.degrees(bearings) + 180.0, 360.0) - 180.0
    seen = (np.abs(degrees) < 58) | (np.abs(degrees) > 122)
    unseen = (np.abs(degrees) > 62) & (np.abs(degrees) < 118)
    assert not np.isnan(ranges).any()                          # obstacle_empty: inf, never NaN
    assert np.isinf(ranges[unseen]).all()
    # Scan planes 3 deg apart (30 deg/s, 10 Hz) in 2 deg bins: about one bin in three between them is free.
    assert 0.55 < np.isfinite(ranges[seen]).mean() < 0.8, ranges[seen]
    seen &= np.isfinite(ranges)
    # In the band at table height only the walls: each bin's range lies within the walls' horizontal
    # distances over the bin (the walls are at different distances on every side; corners inside a bin).
    around = bearings[:, None] + np.linspace(-1.0, 1.0, 81) * band.angle_increment
    walls = box_horizontal_distance(around.ravel()).reshape(around.shape)
    low, high = walls.min(axis=1), walls.max(axis=1)
    bad = seen & ~((ranges > low - 0.01) & (ranges < high + 0.01))
    assert not bad.any(), (degrees[bad], ranges[bad], low[bad], high[bad])
    # In the band around the floor: the floor's nearest points, well inside every wall; unseen bins NaN.
    floor_ranges = np.asarray(floor.ranges, dtype=np.float64)
    finite = np.isfinite(floor_ranges)
    assert finite.mean() > 0.3 and not np.isinf(floor_ranges).any()
    assert floor_ranges[finite].max() < 0.6, floor_ranges

    # TF: only the node with publish_tf on sends sweep_base -> laser.
    senders = set()
    with rosbag.Bag(str(recording)) as recorded:
        for _, msg, _, header in recorded.read_messages(topics=["/tf"], return_connection_header=True):
            if any(t.child_frame_id == "laser" for t in msg.transforms):
                caller = header["callerid"]
                senders.add(caller.decode() if isinstance(caller, bytes) else caller)
    assert senders == {"/lp/floor"}, senders

    # Diagnostics while the bag played at RATE x real time: 10 Hz scans, 50 Hz angles.
    for node in ("/lp/band", "/lp/floor"):
        during = [values for _, values in statuses(recording, node)
                  if 0.3 * scans < int(values["scans received"]) < 0.8 * scans]
        assert during, statuses(recording, node)[-3:]
        for values in during:
            assert float(values["scan rate (Hz)"]) == pytest.approx(10.0 * RATE, rel=0.15), values
            assert float(values["angle rate (Hz)"]) == pytest.approx(50.0 * RATE, rel=0.15), values


def test_reorder_window_max_pass_time_and_hold_time(roscore, sim_time, procs, tmp_path):
    # 24 s of the box: reversals at 2 and 6 s; the scans ending just before a reversal arrive 0.25 s late
    # (after newer scans); the servo stops at 8 s and its angles stop at 22 s.
    def delay(t_start):
        end = t_start + 0.1
        return 0.25 if any(0.0 < reversal - end < 0.3 for reversal in (2.0, 6.0)) else 0.001

    bag = tmp_path / "stops.bag"
    scans = bagtools.write_wall_bag(str(bag), duration=24.0, scene="box", hold_from=8.0, angles_until=22.0,
                                    receive_delay=delay)
    nodes = {
        "patient": {"scan_stamp": "end", "reorder_window": 0.4, "max_pass_time": 4.5, "hold_time": 0.5},
        "strict": {"scan_stamp": "end", "hold_time": 3.0},        # reorder 0, max_pass_time 120
    }
    rate = 4.0
    recording = run_nodes(procs, tmp_path, bag, "/lq", nodes, scans, rate=rate)
    patient, strict = clouds(recording, "/lq/patient/cloud"), clouds(recording, "/lq/strict/cloud")

    # The passes [0, 2] and [2, 6] s: with the reorder window they hold every beam of their scans, late ones
    # too (as bag_to_cloud makes them from the whole recording); without, the late scans' beams are missing.
    offline = tmp_path / "offline.bag"
    result = subprocess.run([PY, str(REPO / "scripts" / "bag_to_cloud"), str(bag), "-o", str(tmp_path / "o.ply"),
                             "--bag-out", str(offline), "--scan-stamp", "end", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True, timeout=120)
    assert result.returncode == 0, result.stderr
    expected = [msg_to_cloud(m) for _, m in read_recording(offline, "/sweep/cloud")]
    assert len(patient) >= 2 and len(strict) == 2, ([c.stamp for c in patient], [c.stamp for c in strict])
    for got, want in zip(patient[:2], expected[:2]):
        assert got.stamp == pytest.approx(want.stamp, abs=1e-6) and got.size == want.size
    assert strict[0].size + strict[1].size < patient[0].size + patient[1].size - 400
    for cloud in patient + strict:
        assert np.sqrt(np.mean(bagtools.BOX.distance(cloud.points) ** 2)) < 1e-3

    # max_pass_time 4.5 s (a leg takes 4 s): with the servo stopped from 8 s, the pass open since 6 s is
    # published once it is 4.5 s old, and so is every pass begun by that restart (the node looks at least
    # every ~process_period = 2 s of data); the strict node (120 s) publishes nothing after 6 s.
    stopped = patient[2:]
    spans = [(c.times.min() - bagtools.T0, c.times.max() - bagtools.T0) for c in stopped]
    assert len(stopped) >= 3, spans
    for first, last in spans[:-1]:
        assert 4.5 - 0.2 <= last - first <= 4.5 + 2.0 + 0.2, spans
    assert max(c.times.max() for c in strict) - bagtools.T0 < 6.2

    # hold_time: scans that cannot be projected yet (no angles after 22 s; and while the servo stands the
    # reversal detector cannot settle where the dwell ends) wait at most hold_time s of newer scans: about
    # 5 scans for 0.5 s, 30 for 3 s, plus those since the last processing (up to process_period, 2 s) and
    # those that came in the last ARRIVAL_GRACE s of wall time (rate times as many s of data).
    waiting = {name: int(statuses(recording, "/lq/" + name)[-1][1]["scans waiting for angles"])
               for name in nodes}
    grace = int(round(10 * ARRIVAL_GRACE * rate))
    assert 3 <= waiting["patient"] <= 12 + grace, waiting
    assert 27 <= waiting["strict"] <= 55 + grace, waiting


@pytest.mark.parametrize("param, message", [
    ("_obstacle_empty:=zero", "~obstacle_empty must be nan or inf"),
    ("_hold_time:=-1", "~hold_time must be at least 0"),
    ("_obstacle_bins:=many", "~obstacle_bins must be a finite number"),
    ("_max_pass_time:=0.5", "~max_pass_time must be at least 1"),
    ("_mount:=sideways", "mount must be one of"),
    ("_servo_lag:=fast", "servo_lag"),
    # 20 million bins took 1.25 GB and stalled the node; a fraction was cut off; "maybe" was taken for true.
    ("_obstacle_bins:=2000000000", "~obstacle_bins must be in [1, 36000]"),
    ("_obstacle_bins:=2.5", "~obstacle_bins must be a whole number"),
    ("_publish_tf:=maybe", "~publish_tf must be true or false, not 'maybe'"),
    ("_laser_frame:=sweep_base", "~laser_frame must differ from frame_id (sweep_base)"),
])
def test_bad_parameters_are_refused_by_name(roscore, tmp_path, param, message):
    # A node name of its own per case: private parameters stay on the master after a node ends.
    name = "refuse_" + param.strip("_").split(":=")[0]
    result = subprocess.run([PY, str(REPO / "scripts" / "sweep_assembler"), "__name:=" + name, "__ns:=/refuse",
                             param], stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True,
                            timeout=60)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert "sweep_assembler: error: " in result.stderr and message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_the_scans_frame_becomes_the_laser_frame_only_where_it_can_be_one():
    """The sweep_base -> laser transform takes the scans' frame as its child: not a name tf2 refuses, not the
    node's own frame_id (a transform of a frame to itself), and two lasers taking turns are warned of (under
    a throttle), not logged at every scan."""
    from types import SimpleNamespace

    from lidar_sweep.nodes.sweep_assembler import SweepAssemblerNode
    said = []
    rospy = SimpleNamespace(loginfo=lambda text, *args: said.append(("info", text % args)),
                            logwarn_throttle=lambda period, text: said.append(("warn", text)))
    node = SimpleNamespace(frame_id="sweep_base", laser_frame="laser", laser_frame_from_scans=False, rospy=rospy)
    for named in ("sweep_base", "my laser", "/sweep_base"):
        SweepAssemblerNode._adopt_laser_frame(node, named)
        assert node.laser_frame == "laser" and said.pop()[0] == "warn"
    SweepAssemblerNode._adopt_laser_frame(node, "/base_scan")
    assert node.laser_frame == "base_scan" and said.pop() == ("info", "laser frame is base_scan (from the scans)")
    SweepAssemblerNode._adopt_laser_frame(node, "other_laser")
    assert node.laser_frame == "other_laser" and "one laser is expected" in said.pop()[1] and not said


def parameter_server(node, server, said):
    """The rospy calls AskedParams makes, for node ``node`` on a parameter server holding ``server`` (full names);
    warnings go to ``said``."""
    from types import SimpleNamespace
    return SimpleNamespace(resolve_name=lambda name: node + "/" + name[1:], get_name=lambda: node,
                           get_param=lambda name, default=None: server.get(node + "/" + name[1:], default),
                           has_param=lambda name: node + "/" + name[1:] in server,
                           get_param_names=lambda: list(server), logwarn=said.append)


def test_private_parameters_set_but_never_read_are_named():
    """A typo (~rolling_windw) is no parameter of the node: read_params never asks for it, and the node warns of
    it by name, where it was silently ignored. A dictionary parameter read by its name counts as read."""
    from lidar_sweep.nodes.params import AskedParams
    server = {"/ns/node/rolling_window": 2.0, "/ns/node/rolling_windw": 5.0, "/ns/node/crop/a": 1,
              "/ns/node/crop/b": 2, "/ns/node/bogus/x": 3, "/ns/other/rolling_windw": 1, "/rosdistro": "noetic"}
    said = []
    asked = AskedParams(parameter_server("/ns/node", server, said))
    assert asked.get("~rolling_window", 0.0) == 2.0 and asked.get("~crop") is None and not asked.has("~mount")
    assert asked.warn_unread("node") == ["~bogus", "~rolling_windw"]
    assert said == ["node: private parameters ~bogus, ~rolling_windw set but not one of this node's: ignored "
                    "(a typo?)"]


def test_the_live_simulator_names_private_parameters_it_does_not_have():
    """sweep_sim (live) reads every option as a private parameter too; one that is none of its options (a typo,
    ~sped for ~speed) is named in a warning, where it was silently ignored. A flag still wins over a parameter."""
    from lidar_sweep.nodes.params import AskedParams
    from lidar_sweep.nodes.sweep_sim_node import build_parser, read_params
    server = {"/sim/speed": 20.0, "/sim/sped": 5.0, "/sim/scene": "corridor", "/sim/wait_for_subscribers": True}
    said = []
    options, wait = read_params(build_parser().parse_args(["--scene", "room"]),
                                AskedParams(parameter_server("/sim", server, said)))
    assert options["speed"] == 20.0 and options["scene"] == "room" and wait
    assert said == ["sweep_sim: private parameter ~sped set but not one of this node's: ignored (a typo?)"]


def test_a_change_to_the_static_tf_is_warned_of_once():
    """A /tf_static pose re-sent otherwise (or a frame re-parented) holds from when it came, so the clouds before
    and after it differ: the node warns of each change once (its diagnostics' TF line names it too)."""
    from types import SimpleNamespace

    from lidar_sweep.nodes.sweep_assembler import SweepAssemblerNode
    from lidar_sweep.poses import TransformStore
    store = TransformStore(keep=60.0)
    said = []
    node = SimpleNamespace(poses=SimpleNamespace(store=store), static_changes_warned=0,
                           rospy=SimpleNamespace(logwarn=said.append))
    identity = [(0.0, 0.0, 0.0, 1.0)]
    store.add("base_link", "sweep_base", [0.0], [(0.1, 0.0, 0.3)], identity, static=True)
    SweepAssemblerNode._warn_static_changes(node)
    store.add("base_link", "sweep_base", [1.0], [(0.1, 0.0, 0.3)], identity, static=True)    # latched, re-sent
    SweepAssemblerNode._warn_static_changes(node)
    assert said == []
    store.add("base_link", "sweep_base", [2.0], [(0.15, 0.0, 0.3)], identity, static=True)
    SweepAssemblerNode._warn_static_changes(node)
    SweepAssemblerNode._warn_static_changes(node)
    assert len(said) == 1 and "the static TF changed while running" in said[0] and \
        "base_link -> sweep_base 1 time (the last pose holds from when it came)" in said[0], said
