"""Poses from TF samples against tf2 itself (tf2_py.BufferCore, offline, no master): interpolation of every
link, composition of a chain, sampled poses between lookups, no extrapolation, jumps and the errors."""
import math

import numpy as np
import pytest
import rospy
import tf2_py
from geometry_msgs.msg import TransformStamped

from lidar_sweep.poses import PoseError, Poses, PoseTrack, TransformStore, rotate

SPEED, YAW_RATE = 0.5, 0.5            # m/s, rad/s: the fastest motion the fixed frame is specified for
T0, DURATION, RATE = 1000.0, 6.0, 50.0


def yaw_quaternion(yaw):
    return np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def odometry(times, wobble=True):
    """base_link in odom driving a circle of radius SPEED / YAW_RATE, with a little roll wobble (or none: a
    planar track, turning about z alone)."""
    tau = times - T0
    yaw = YAW_RATE * tau
    radius = SPEED / YAW_RATE
    xyz = np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), 0.01 * np.sin(3 * tau)], axis=1)
    roll = 0.05 * np.sin(2 * tau) * wobble
    q_roll = np.stack([np.sin(roll / 2), 0 * roll, 0 * roll, np.cos(roll / 2)], axis=1)
    # yaw then roll (R = Rz·Rx): Hamilton product written out for these two.
    qz = yaw_quaternion(yaw)
    q = np.stack([qz[:, 3] * q_roll[:, 0], qz[:, 2] * q_roll[:, 0], qz[:, 2] * q_roll[:, 3],
                  qz[:, 3] * q_roll[:, 3]], axis=1)
    return xyz, q


STATIC = {("base_footprint", "base_link"): ((0.0, 0.0, 0.05), (0.0, 0.0, 0.0, 1.0)),
          ("base_link", "sweep_base"): ((0.12, -0.02, 0.31), (0.0, 0.0, math.sin(0.1), math.cos(0.1)))}


def transform_msg(parent, child, stamp, xyz, q):
    msg = TransformStamped()
    msg.header.frame_id, msg.child_frame_id = parent, child
    msg.header.stamp = rospy.Time.from_sec(stamp)
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (float(v) for v in xyz)
    (msg.transform.rotation.x, msg.transform.rotation.y, msg.transform.rotation.z,
     msg.transform.rotation.w) = (float(v) for v in q)
    return msg


@pytest.fixture(scope="module", params=["rolling", "planar"])
def recorded(request):
    """The same TF given to our TransformStore and to tf2's BufferCore: odometry with a roll wobble (poses by
    quaternions) and without (a planar chain: poses by yaw)."""
    times = T0 + np.arange(int(DURATION * RATE) + 1) / RATE
    xyz, q = odometry(times, wobble=request.param == "rolling")
    store = TransformStore()
    store.add("odom", "base_footprint", times, xyz, q)
    buffer = tf2_py.BufferCore(rospy.Duration(3600))
    for t, p, r in zip(times, xyz, q):
        buffer.set_transform(transform_msg("odom", "base_footprint", t, p, r), "test")
    for (parent, child), (p, r) in STATIC.items():
        store.add(parent, child, [0.0], [p], [r], static=True)
        buffer.set_transform_static(transform_msg(parent, child, 0.0, p, r), "test")
    assert store.track("odom", "sweep_base").planar == (request.param == "planar")
    return store, buffer


def float64_apply(poses, points):
    """Points moved by the poses' float64 quaternions and translations (apply itself rotates in float32)."""
    return Poses(poses.rotations, poses.translations, poses.ok).apply(points)


def tf2_pose(buffer, target, source, time):
    tr = buffer.lookup_transform_core(target, source, rospy.Time.from_sec(time)).transform
    return (np.array([tr.translation.x, tr.translation.y, tr.translation.z]),
            np.array([tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w]))


def test_chain_lookup_matches_tf2_per_beam(recorded):
    store, buffer = recorded
    rng = np.random.default_rng(3)
    times = np.sort(rng.uniform(T0 + 0.01, T0 + DURATION - 0.01, 400))
    poses = store.lookup("odom", "sweep_base", times)
    assert poses.ok.all()
    point = np.array([2.0, -1.0, 0.5])      # a point 2.3 m from the laser: rotation errors show as distance
    moved = poses.apply(np.tile(point, (times.size, 1)))       # the per-beam path the assembler takes
    for i, t in enumerate(times):
        translation, rotation = tf2_pose(buffer, "odom", "sweep_base", t)
        # Rotations exactly as tf2's; positions within micrometres (the static lever arm on the turning link).
        assert abs(abs(np.dot(poses.rotations[i], rotation)) - 1) < 1e-12
        np.testing.assert_allclose(poses.translations[i], translation, atol=1e-5)
        expected = rotate(rotation, point) + translation
        np.testing.assert_allclose(rotate(poses.rotations[i], point) + poses.translations[i], expected, atol=1e-5)
        np.testing.assert_allclose(moved[i], expected, atol=1e-5)


def test_inverse_direction_and_siblings_match_tf2(recorded):
    store, buffer = recorded
    times = np.array([T0 + 1.234, T0 + 4.5])
    poses = store.lookup("sweep_base", "odom", times)
    for i, t in enumerate(times):
        translation, rotation = tf2_pose(buffer, "sweep_base", "odom", t)
        # odom's origin is ~0.7 m from sweep_base: a longer lever arm, still tens of micrometres.
        np.testing.assert_allclose(poses.translations[i], translation, atol=5e-5)
        assert abs(abs(np.dot(poses.rotations[i], rotation)) - 1) < 1e-12


def test_poses_sampled_per_scan_match_per_beam_lookups_within_half_a_millimetre(recorded):
    """The live node looks up a few poses per scan and interpolates per beam: at 0.5 m/s and 0.5 rad/s that
    stays within 0.5 mm of a tf2 lookup for every beam, for a point 5 m away."""
    store, buffer = recorded
    scan_start = T0 + 2.0
    knots = scan_start + np.linspace(0.0, 0.1, 3)          # both ends and the middle of a 10 Hz scan
    looked_up = [tf2_pose(buffer, "odom", "sweep_base", t) for t in knots]
    track = PoseTrack(knots, [p for p, _ in looked_up], [r for _, r in looked_up])
    beam_times = scan_start + np.linspace(0.0, 0.1, 455)
    sampled = track.at(beam_times)
    assert sampled.ok.all()
    point = np.array([3.0, 4.0, 0.0])
    moved = sampled.apply(np.tile(point, (beam_times.size, 1)))
    worst = worst_applied = 0.0
    for i, t in enumerate(beam_times):
        translation, rotation = tf2_pose(buffer, "odom", "sweep_base", t)
        exact = rotate(rotation, point) + translation
        worst = max(worst, float(np.linalg.norm(rotate(sampled.rotations[i], point) + sampled.translations[i] - exact)))
        worst_applied = max(worst_applied, float(np.linalg.norm(moved[i] - exact)))
    assert worst < 0.0005, worst
    assert worst_applied < 0.0005, worst_applied
    assert worst > 0.0   # the sampled track is an approximation, not the same lookups


def test_never_extrapolates(recorded):
    store, _ = recorded
    poses = store.lookup("odom", "sweep_base", [T0 - 0.001, T0, T0 + DURATION, T0 + DURATION + 0.001])
    assert poses.ok.tolist() == [False, True, True, False]
    assert store.coverage("odom", "sweep_base") == (T0, T0 + DURATION)
    # A static chain alone covers all time.
    assert store.coverage("base_footprint", "sweep_base") == (-math.inf, math.inf)


def test_no_pose_across_an_odometry_reset():
    times = np.arange(100) * 0.02
    xyz = np.zeros((times.size, 3))
    xyz[:, 0] = 0.25 * times
    xyz[50:, 0] -= 0.25      # odometry reset at the 50th sample (t = 1.0): back to 0 within one 20 ms step
    track = PoseTrack(times, xyz, yaw_quaternion(np.zeros(times.size)))
    poses = track.at(np.array([0.5, 0.97, 0.99, 1.01, 1.5]))
    assert poses.ok.tolist() == [True, True, False, True, True]


def test_missing_links_name_the_frames_and_the_gap():
    store = TransformStore()
    with pytest.raises(PoseError, match="no TF"):
        store.chain("odom", "sweep_base")
    store.add("odom", "base_link", [0.0, 1.0], [[0, 0, 0], [1, 0, 0]], yaw_quaternion(np.zeros(2)))
    store.add("base_lnk", "sweep_base", [0.0], [[0, 0, 0.3]], [[0, 0, 0, 1]], static=True)
    with pytest.raises(PoseError) as misspelt:
        store.chain("odm", "sweep_base")
    assert "odm" in str(misspelt.value) and "base_link" in str(misspelt.value)
    with pytest.raises(PoseError) as broken:
        store.chain("odom", "sweep_base")
    message = str(broken.value)
    assert "not connected" in message and "base_lnk" in message and "odom -> base_link" in message


def test_no_pose_across_a_hole_in_the_tf_samples():
    """TF that stops for more than MAX_TF_GAP (1 s) and comes back: nothing is interpolated across the hole,
    as the live hook refuses it too (tf2 itself would interpolate)."""
    times = np.concatenate([np.arange(0.0, 2.0, 0.02), np.arange(3.5, 5.0, 0.02)])
    xyz = np.zeros((times.size, 3))
    xyz[:, 0] = 0.05 * times               # slow enough that the hole is no jump
    track = PoseTrack(times, xyz, yaw_quaternion(np.zeros(times.size)))
    poses = track.at(np.array([1.0, 2.5, 3.0, 4.0]))
    assert poses.ok.tolist() == [True, False, False, True]


def test_live_lookups_over_their_span_give_the_whole_chains_poses():
    """The live store (``keep`` set) composes the chain over each query's span only; it must give exactly what
    the chain composed over every sample gives: two moving links at different rates (one with an odometry
    reset, a hole and repeated stamps), samples added one message at a time and a few out of order, queries
    anywhere (inside, at the edges, across the reset and the hole, beyond the ends)."""
    rng = np.random.default_rng(3)
    odom_times = T0 + np.arange(int(DURATION * RATE) + 1) / RATE
    odom_times = np.delete(odom_times, np.arange(150, 215))          # a 1.3 s hole
    odom_times = np.insert(odom_times, 40, odom_times[40])           # a repeated stamp (the later wins)
    xyz, q = odometry(odom_times)
    xyz[200:] += (2.0, 0.0, 0.0)                                     # an odometry reset
    tilt_times = T0 + 0.013 + np.arange(int(DURATION * 33)) / 33.0
    tilt = 0.3 * np.sin(tilt_times)
    tilt_q = np.stack([0 * tilt, np.sin(tilt / 2), 0 * tilt, np.cos(tilt / 2)], axis=1)
    tilt_xyz = np.tile((0.1, 0.0, 0.3), (tilt_times.size, 1))
    whole, live = TransformStore(), TransformStore(keep=60.0)
    whole.add("odom", "base_link", odom_times, xyz, q)
    whole.add("base_link", "sweep_base", tilt_times, tilt_xyz, tilt_q)
    mast = ((0.0, 0.2, 0.5), (0.0, 0.0, math.sin(0.2), math.cos(0.2)))
    for store in (whole, live):                                      # a static link off the moving one
        store.add("base_link", "mast", [0.0], [mast[0]], [mast[1]], static=True)
    order = np.arange(odom_times.size)
    order[100:103] = order[100:103][::-1]                            # out of order
    for k in order:
        live.add("odom", "base_link", odom_times[k:k + 1], xyz[k:k + 1], q[k:k + 1])
    for k in range(tilt_times.size):
        live.add("base_link", "sweep_base", tilt_times[k:k + 1], tilt_xyz[k:k + 1], tilt_q[k:k + 1])
    points = rng.uniform(-3, 3, (500, 3))
    checked = 0
    for first in list(rng.uniform(T0 - 0.5, T0 + DURATION + 0.5, 40)) + [T0, odom_times[-1], tilt_times[0]]:
        times = np.sort(first + rng.uniform(0.0, rng.choice([0.0, 0.05, 0.3, 2.0]), 500))
        # Two moving links; one moving link (with and without a static one, up and down the tree).
        for target, source in (("odom", "sweep_base"), ("odom", "base_link"), ("odom", "mast"), ("mast", "odom")):
            expected = whole.lookup(target, source, times)
            got = live.lookup(target, source, times)
            np.testing.assert_array_equal(got.ok, expected.ok)
            # The float64 poses agree to rounding; apply (float32 rotation, per beam) to its own precision.
            np.testing.assert_allclose(float64_apply(got, points)[got.ok], float64_apply(expected, points)[got.ok],
                                       atol=1e-9)
            np.testing.assert_allclose(got.apply(points)[got.ok], expected.apply(points)[got.ok], atol=2e-6)
            checked += int(got.ok.sum())
    assert checked > 40000
    assert not whole.lookup("odom", "sweep_base", odom_times[199:201].mean() + np.zeros(1)).ok[0]


def test_many_beams_are_posed_block_by_block_as_few_are(recorded):
    """More beams than a block (poses.BLOCK): the same poses, flags and moved points as asked a few at a time,
    across the ends of the samples (where there is no pose)."""
    from lidar_sweep import poses as poses_module

    store, _ = recorded
    track = store.track("odom", "sweep_base")
    n = 3 * poses_module.BLOCK + 17
    times = np.sort(np.random.default_rng(5).uniform(T0 - 0.5, T0 + DURATION + 0.5, n))
    points = np.random.default_rng(6).normal(size=(n, 3))
    whole = track.at(times)
    moved = whole.apply(points)
    for start in range(0, n, 1000):
        part = track.at(times[start:start + 1000])
        np.testing.assert_array_equal(part.ok, whole.ok[start:start + 1000])
        np.testing.assert_allclose(part.rotations, whole.rotations[start:start + 1000], rtol=0, atol=1e-12)
        np.testing.assert_allclose(part.translations, whole.translations[start:start + 1000], rtol=0, atol=1e-12)
        np.testing.assert_allclose(part.apply(points[start:start + 1000]), moved[start:start + 1000], rtol=0,
                                   atol=1e-12)
        # float32 rotation in apply: within micrometres of the float64 poses' result.
        np.testing.assert_allclose(moved[start:start + 1000], float64_apply(part, points[start:start + 1000]),
                                   rtol=0, atol=2e-6)
    assert 0 < whole.ok.sum() < n


def test_a_live_store_keeps_its_coverage_through_non_finite_and_zero_samples():
    """TF with a NaN stamp, an infinite position or a zero quaternion among good samples (a broken odometry
    publisher): those samples are left out as they come, so the newest covered time stays the newest good
    stamp (a NaN there once made every scan wait for TF and then lose its beams) and poses there are found."""
    store = TransformStore(keep=60.0)
    times = T0 + np.arange(50) / RATE
    xyz, q = odometry(times)
    store.add("odom", "sweep_base", times, xyz, q)
    store.add("odom", "sweep_base", [math.nan], [(0.0, 0.0, 0.0)], [(0.0, 0.0, 0.0, 1.0)])
    store.add("odom", "sweep_base", [times[-1] + 1.0], [(math.inf, 0.0, 0.0)], [(0.0, 0.0, 0.0, 1.0)])
    store.add("odom", "sweep_base", [times[-1] + 2.0], [(0.0, 0.0, 0.0)], [(0.0, 0.0, 0.0, 0.0)])
    assert store.newest("odom", "sweep_base") == times[-1]
    poses = store.lookup("odom", "sweep_base", times[[10, -1]])
    assert poses.ok.all() and np.isfinite(poses.translations).all()
    np.testing.assert_allclose(poses.translations, xyz[[10, -1]], atol=1e-12)


def test_a_track_turning_about_z_alone_is_moved_by_its_yaw_and_any_tilt_by_quaternions():
    """Planar (x and y of every quaternion within PLANAR_TOLERANCE of 0): points moved by the interpolated yaw,
    as the float64 slerp's poses move them, across a turn through ±180° (the yaw wraps there); a tilt of
    2e-6 rad makes the track not planar."""
    times = T0 + np.arange(0.0, 4.0, 0.02)
    yaw = 2.5 + 1.5 * (times - T0)           # through 180° at about 0.43 s
    xyz = np.stack([np.cos(times), np.sin(times), 0.1 * times], axis=1)
    points = np.random.default_rng(8).uniform(-8, 8, (5000, 3))
    queries = np.sort(np.random.default_rng(9).uniform(T0 - 0.1, T0 + 4.0, 5000))
    level = xyz.copy()
    level[:, 2] = 0.07                       # a ground robot's one height: the gather takes six rows, not eight
    for tilt, planar, positions in ((0.0, True, xyz), (1e-12, True, xyz), (1e-6, False, xyz), (0.0, True, level)):
        q = yaw_quaternion(yaw)
        q[:, 0] = tilt
        track = PoseTrack(times, positions, q / np.linalg.norm(q, axis=1)[:, None])
        assert track.planar == planar and (track.height == 0.07) == (positions is level)
        poses = track.at(queries)
        assert 0 < poses.ok.sum() < queries.size
        np.testing.assert_allclose(poses.apply(points), float64_apply(poses, points), rtol=0,
                                   atol=1e-9 if planar else 2e-5)


def test_points_moved_in_place_are_those_moved_into_a_new_array():
    """apply(points, overwrite=True) (the beam pipeline's own temporary, rows of a 3×N array) moves them where
    they are: the same values as into a new array, planar and tilted, over more than one block, with beams that
    have no pose left as they were; without it, or for points not laid out as rows, the input is not touched."""
    from lidar_sweep import poses as poses_module

    n = poses_module.BLOCK + 999
    times = T0 + np.arange(0.0, 4.0, 0.02)
    xyz = np.stack([np.cos(times), np.sin(times), 0.1 * times], axis=1)
    queries = np.sort(np.random.default_rng(10).uniform(T0 - 0.1, T0 + 4.1, n))
    rows = np.random.default_rng(11).uniform(-8, 8, (3, n))
    for tilt in (0.0, 1e-3):
        q = yaw_quaternion(2.5 + 1.5 * (times - T0))
        q[:, 0] = tilt
        track = PoseTrack(times, xyz, q / np.linalg.norm(q, axis=1)[:, None])
        assert track.planar == (tilt == 0.0)
        poses = track.at(queries)
        assert 0 < poses.ok.sum() < n
        expected = poses.apply(rows.T)
        np.testing.assert_array_equal(rows, np.random.default_rng(11).uniform(-8, 8, (3, n)))   # untouched
        own = rows.copy()
        moved = poses.apply(own.T, overwrite=True)
        assert np.shares_memory(moved, own)
        np.testing.assert_array_equal(moved, expected)
        np.testing.assert_array_equal(moved[~poses.ok], rows.T[~poses.ok])
        row_major = np.ascontiguousarray(rows.T)       # not rows of a 3×N array: a new array, the input kept
        np.testing.assert_array_equal(poses.apply(row_major, overwrite=True), expected)
        np.testing.assert_array_equal(row_major, rows.T)


def test_a_links_samples_grow_in_place_let_the_oldest_go_and_merge_what_comes_out_of_order():
    """_LinkSamples against the plain way (everything concatenated, sorted stably, the last of equal stamps
    kept, then cut at the keep time), sample by sample: in order (appended in place, past several growths),
    out of order, a repeated stamp; a view handed out earlier keeps its values."""
    from lidar_sweep.poses import _in_time_order, _LinkSamples

    rng = np.random.default_rng(12)
    times = np.arange(3000) * 0.02
    times[1500:1503] = times[1500:1503][::-1]          # out of order
    times[2000] = times[1999]                          # a repeated stamp: the later one counts
    translations, rotations = rng.normal(size=(3000, 3)), rng.normal(size=(3000, 4))
    samples, keep = _LinkSamples(), 10.0
    views = []
    for k in range(3000):
        samples.add(times[k:k + 1], translations[k:k + 1], rotations[k:k + 1])
        if k % 7 == 0 or k > 1990:
            newest = times[:k + 1].max()
            samples.settle(newest - keep)
            expected = _in_time_order(times[:k + 1], translations[:k + 1], rotations[:k + 1])
            recent = expected[0] >= newest - keep
            for got, want in zip(samples.view(), expected):
                np.testing.assert_array_equal(got, want[recent])
            if k % 700 == 0:
                views.append(([v.copy() for v in samples.view()], samples.view()))
    assert samples.size == int(np.count_nonzero(np.unique(times) >= times.max() - keep))
    for copies, view in views:
        for copy, array in zip(copies, view):
            np.testing.assert_array_equal(copy, array)


def test_tf_samples_left_out_are_counted_and_named_where_a_frame_is_missing():
    """Samples that are not finite or have no rotation, and a frame's transform to itself, are left out as they
    come: counted per link in what the store describes, so a frame known only from such samples is missing
    with the reason beside it, not as if the recording never had it."""
    store = TransformStore()
    times = T0 + np.arange(10) / RATE
    xyz, q = odometry(times)
    bad = q.copy()
    bad[3] = np.nan
    store.add("odom", "base_footprint", times, xyz, bad)
    store.add("odom", "odom", times, xyz, q)
    store.add("map", "odom", times[:4], xyz[:4], np.zeros((4, 4)))
    assert store.left_out == {("odom", "base_footprint"): 1, ("odom", "odom"): 10, ("map", "odom"): 4}
    described = store.describe()
    assert described.startswith("odom -> base_footprint (moving, 9 samples); left out: ")
    assert "map -> odom 4 samples, odom -> base_footprint 1 sample, odom -> odom 10 samples" in described
    with pytest.raises(PoseError, match="map not in the recording's TF .* left out: map -> odom 4 samples"):
        store.chain("map", "base_footprint")


def test_clearing_the_moving_links_keeps_the_static_ones():
    """Time jumped back (a looping bag): the old timeline's odometry goes, the static links, sent once, stay, and
    the new timeline's odometry alone gives poses again."""
    store = TransformStore(keep=60.0)
    for (parent, child), (p, r) in STATIC.items():
        store.add(parent, child, [0.0], [p], [r], static=True)
    times = T0 + np.arange(100) / RATE
    xyz, q = odometry(times)
    store.add("odom", "base_footprint", times, xyz, q)
    assert store.lookup("odom", "sweep_base", times[10:20]).ok.all()
    store.clear_moving()
    assert sorted(store._samples) == sorted(STATIC)
    with pytest.raises(PoseError, match="odom not in the TF received"):
        store.lookup("odom", "sweep_base", times[10:20])
    earlier = times - 50.0
    store.add("odom", "base_footprint", earlier, xyz, q)
    assert store.lookup("odom", "sweep_base", earlier[10:20]).ok.all()


def test_a_static_link_that_changes_or_a_frame_given_another_parent_is_said():
    """tf2 lets the last /tf_static pose hold (offline at every time, live from when it came): a change, or a
    frame re-parented, is named in the store's description (bag_to_cloud's summary, the node's warning)."""
    store = TransformStore()
    store.add("base_link", "sweep_base", [0.0, 1.0], [(0.1, 0.0, 0.3)] * 2, [(0.0, 0.0, 0.0, 1.0)] * 2, static=True)
    assert not store.static_changes and "changed" not in store.describe()       # re-sent as it was
    store.add("base_link", "sweep_base", [5.0], [(0.15, 0.0, 0.3)], [(0.0, 0.0, 0.0, 1.0)], static=True)
    store.add("base_footprint", "sweep_base", [6.0], [(0.0, 0.0, 0.3)], [(0.0, 0.0, 0.0, 1.0)], static=True)
    assert store.static_changes == {("base_link", "sweep_base"): 1}
    text = store.describe()
    assert "static links changed after they were first sent: base_link -> sweep_base 1 time (the last pose holds " \
           "at every time)" in text, text
    assert "frames given another parent: sweep_base (base_link -> base_footprint)" in text, text
