"""The servo angle from TF (`--angle-from-tf PARENT CHILD`, DESIGN.md Recordings): rigs that publish their
servo only as a moving transform (a JointState through robot_state_publisher, or their own broadcaster).

The angle is CHILD's rotation about the servo axis in PARENT, sampled at the moving transforms' own stamps on
the chain between the two frames (so no sample is invented between them). Poses come from
lidar_sweep.poses.TransformStore, the one TF implementation of the package.

Under ``--stamps receive|auto`` (DESIGN.md Timing) the moving links' stamps may come from a device's own clock:
``read_samples`` keeps each sample's receive time, so each moving link can be mapped onto the receive clock by
its own lower envelope (lidar_sweep.clocks) before ``store_of`` composes the chain.
"""
from typing import NamedTuple

import numpy as np

from lidar_sweep import msgpath

TF_TOPICS = ("/tf", "/tf_static")


class TfError(Exception):
    """No usable transform between the frames; the message says why."""


class LinkSamples(NamedTuple):
    """The samples of one link on /tf (moving) or /tf_static: stamps, the receive times of their messages,
    translations N×3, quaternions N×4 (x, y, z, w)."""
    times: np.ndarray
    receive: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray


def read_tf_messages(reader, decoder):
    """{"dynamic"/"static": [(parent, child, stamp, translation (3,), quaternion (4,) x y z w, receive time)]}
    of /tf and /tf_static, decoded from the recording's own definitions (either recording format)."""
    out = {"dynamic": [], "static": []}
    connections = {c.id: (c, "static" if c.topic == "/tf_static" else "dynamic")
                   for topic in TF_TOPICS for c in reader.connections_on(topic)}
    if not connections:
        return out
    for messages, _ in reader.chunk_messages(list(connections)):
        for conn_id, items in messages.items():
            conn, kind = connections[conn_id]
            for received, raw in items:
                try:
                    message = decoder.decode(raw, conn.type)
                    transforms = message.transforms
                except Exception:       # a message that does not decode adds no transform
                    continue
                for tf in transforms:
                    stamp = msgpath.header_stamp(tf)
                    t, q = tf.transform.translation, tf.transform.rotation
                    out[kind].append((tf.header.frame_id.lstrip("/"), tf.child_frame_id.lstrip("/"),
                                      received if stamp is None else stamp, (t.x, t.y, t.z),
                                      (q.x, q.y, q.z, q.w), received))
    return out


def read_samples(reader, decoder_of):
    """{(parent, child, static): LinkSamples} of the recording's /tf (static False) and /tf_static (True), with
    the receive time of every sample: a rosbag v2 file through bagread's decoder, a rosbag2 recording from its
    own definitions (``decoder_of()``)."""
    from lidar_sweep import bagread
    if reader.format == "ros1":
        parts = {}
        # The recording's own reader (its index read once), not a second one of the same file.
        for static, links in bagread.transform_chunks(reader, receive_times=True):
            for (parent, child), (times, translations, rotations, receive) in links.items():
                parts.setdefault((parent, child, static), []).append((times, receive, translations, rotations))
        return {key: LinkSamples(*(np.concatenate([chunk[i] for chunk in chunks]) for i in range(4)))
                for key, chunks in parts.items()}
    rows = {}
    transforms = read_tf_messages(reader, decoder_of())
    for kind in ("static", "dynamic"):
        for parent, child, stamp, translation, quaternion, received in transforms[kind]:
            rows.setdefault((parent, child, kind == "static"), []).append((stamp, received) + translation + quaternion)
    out = {}
    for key, values in rows.items():
        table = np.array(values, dtype=np.float64).reshape(-1, 9)
        out[key] = LinkSamples(table[:, 0], table[:, 1], table[:, 2:5], table[:, 5:9])
    return out


def store_of(samples, time_maps=None):
    """A poses.TransformStore of ``samples`` (read_samples), the stamps of each moving link in ``time_maps``
    ({(parent, child): clocks.ClockMap}) mapped by it first."""
    from lidar_sweep.poses import TransformStore
    time_maps = time_maps or {}
    store = TransformStore()
    for (parent, child, static), link in sorted(samples.items(), key=lambda item: item[0][2], reverse=True):
        times = link.times
        if not static and (parent, child) in time_maps:
            times = time_maps[(parent, child)](times)
        store.add(parent, child, times, link.translations, link.rotations, static=static)
    return store


def read_store(reader, decoder_of):
    """A poses.TransformStore of the recording's /tf (moving) and /tf_static, either recording format."""
    return store_of(read_samples(reader, decoder_of))


def moving_links(samples, frames):
    """The moving links ((parent, child), on /tf and never on /tf_static) of the chain between the frames
    (PARENT, CHILD) in ``samples`` (read_samples): the ones whose stamps time the TF angle. None when the
    frames have no chain (servo_angles_from_tf says why)."""
    from lidar_sweep.poses import PoseError
    parent, child = (f.lstrip("/") for f in frames)
    static = {(p, c) for p, c, s in samples if s}
    try:
        up, down = store_of(samples).chain(parent, child)
    except PoseError:
        return None
    return [link for link in up + down if link not in static]


def servo_angles_from_tf(store, frames, axis):
    """(times, angles in rad) of CHILD's rotation about ``axis`` in PARENT, at the sample times of the moving
    links between them (the knots of the store's composed track). Raises TfError."""
    from lidar_sweep.poses import PoseError
    parent, child = (f.lstrip("/") for f in frames)
    try:
        track = store.track(parent, child)
    except PoseError as error:
        raise TfError("--angle-from-tf: %s" % error)
    if track.static:
        raise TfError("--angle-from-tf: nothing moves between %s and %s (only static transforms link them: %s)"
                      % (parent, child, store.describe()))
    if track.size == 0:
        raise TfError("--angle-from-tf: the moving transforms between %s and %s never overlap in time"
                      % (parent, child))
    off_axis = off_axis_turn(track.rotations, axis)
    if off_axis > OFF_AXIS_LIMIT:
        raise TfError("--angle-from-tf: %s -> %s turns by up to %.0f° about other axes than the servo axis %s "
                      "(the angle is its turn about that axis alone): set servo_axis to the joint's axis"
                      % (parent, child, np.degrees(off_axis), np.round(axis, 3).tolist()))
    return track.times.copy(), np.unwrap(msgpath.quaternion_angles(track.rotations, axis))


# A TF angle's turns about other axes than the servo axis beyond this are not a slightly tilted joint but the wrong
# axis (a joint about x read about z gave an angle that never moved, and a cloud 225 mm off, without a word).
OFF_AXIS_LIMIT = np.radians(10.0)


def off_axis_turn(rotations, axis):
    """The largest turn (rad) of the rotations (N×4, x y z w) from the first one, in the parent frame, about axes
    other than ``axis``: the swing of q_i·q_0⁻¹ in a swing-twist split about the axis (0 for a servo)."""
    from lidar_sweep.poses import quaternion_conjugate, quaternion_multiply
    u = np.asarray(axis, dtype=np.float64)
    u = u / np.linalg.norm(u)
    relative = quaternion_multiply(rotations, quaternion_conjugate(rotations[0]))
    # The twist's share of the rotation: its scalar part's size, sqrt(w² + (v·u)²), is the swing's cos(θ/2).
    twist = np.sqrt(relative[:, 3] ** 2 + (relative[:, :3] @ u) ** 2)
    return float(2.0 * np.arccos(np.minimum(twist, 1.0)).max())
