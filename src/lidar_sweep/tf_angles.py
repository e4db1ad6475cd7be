"""The servo angle from TF (`--angle-from-tf PARENT CHILD`, DESIGN.md Recordings): rigs that publish their
servo only as a moving transform (a JointState through robot_state_publisher, or their own broadcaster).

The angle is CHILD's rotation about the servo axis in PARENT, sampled at the moving transforms' own stamps on
the chain between the two frames (so no sample is invented between them). Poses come from
lidar_sweep.poses.TransformStore, the one TF implementation of the package.
"""
import numpy as np

from lidar_sweep import msgpath

TF_TOPICS = ("/tf", "/tf_static")


class TfError(Exception):
    """No usable transform between the frames; the message says why."""


def read_tf_messages(reader, decoder):
    """{"dynamic"/"static": [(parent, child, stamp, translation (3,), quaternion (4,) x y z w)]} of /tf and
    /tf_static, decoded from the recording's own definitions (either recording format)."""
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
                                      (q.x, q.y, q.z, q.w)))
    return out


def store_from(transforms):
    """A poses.TransformStore of read_tf_messages' transforms, and {(parent, child): sorted stamps} of the
    dynamic ones."""
    from lidar_sweep.poses import TransformStore
    store = TransformStore()
    stamps = {}
    for kind in ("static", "dynamic"):
        edges = {}
        for parent, child, stamp, translation, quaternion in transforms[kind]:
            edges.setdefault((parent, child), []).append((stamp, translation, quaternion))
        for (parent, child), samples in edges.items():
            samples.sort(key=lambda s: s[0])
            times = np.array([s[0] for s in samples], dtype=np.float64)
            store.add(parent, child, times, np.array([s[1] for s in samples], dtype=np.float64),
                      np.array([s[2] for s in samples], dtype=np.float64), static=(kind == "static"))
            if kind == "dynamic":
                stamps[(parent, child)] = times
    return store, stamps


def chain_edges(edges, frame, stop):
    """The (parent, child) edges from ``frame`` up its parents until ``stop`` (or the root)."""
    parent_of = {child: parent for parent, child in edges}
    out, seen = [], {frame}
    while frame in parent_of and frame != stop:
        parent = parent_of[frame]
        out.append((parent, frame))
        if parent in seen:
            break
        seen.add(parent)
        frame = parent
    return out


def servo_angles_from_tf(reader, decoder, frames, axis):
    """(times, angles in rad) of CHILD's rotation about ``axis`` in PARENT. Raises TfError."""
    parent, child = (f.lstrip("/") for f in frames)
    transforms = read_tf_messages(reader, decoder)
    edges = {(p, c) for kind in transforms for p, c, _, _, _ in transforms[kind]}
    frames_seen = sorted({f for edge in edges for f in edge})
    for frame in (parent, child):
        if frame not in frames_seen:
            raise TfError("--angle-from-tf: no frame %r in the recording's TF (its frames: %s)" % (
                frame, ", ".join(frames_seen) or "none"))
    store, stamps = store_from(transforms)
    moving = set(chain_edges(edges, child, parent)) | set(chain_edges(edges, parent, child))
    times = [stamps[edge] for edge in moving if edge in stamps]
    if not times:
        raise TfError("--angle-from-tf: nothing moves between %s and %s (no /tf transform on the chain "
                      "between them; only static ones)" % (parent, child))
    times = np.unique(np.concatenate(times))
    quaternions, _, ok = store.lookup(parent, child, times)
    if not np.any(ok):
        raise TfError("--angle-from-tf: %s and %s are not connected in the recording's TF" % (parent, child))
    angles = np.unwrap(msgpath.quaternion_angles(np.asarray(quaternions)[ok], axis))
    return times[ok], angles
