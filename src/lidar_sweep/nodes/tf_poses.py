"""The live node's pose hook: poses of the sweep base frame in the fixed frame from /tf and /tf_static (DESIGN.md,
Motion: clouds in a fixed frame).

The node keeps the TF it receives in the same lidar_sweep.poses.TransformStore that bag_to_cloud fills from a
recording, for as long as a pass may need it (``cache_time``), and asks it for every beam's pose, vectorised:
the live and the offline paths place each beam with the same code, so they give the same points. Each chain is
composed at its links' sample times as tf2 composes it and interpolated between them (position linearly,
rotation by slerp); nothing is extrapolated, and nothing is interpolated across an odometry reset or a hole in
the TF samples (tf2 would interpolate across both).

Why not a tf2_ros.Buffer and TransformListener: a lookup from Python costs about 32 µs, so even a few per scan
cost as much as the whole projection of the scan, and tf2 keeps no record of the holes between its samples.
The subscriber here takes the messages raw (rospy.AnyMsg) and decodes them with the recording reader's decoder
(lidar_sweep.bagread.decode_transforms). The node's own sweep base → laser transforms (50 a second, on no chain it
asks for) never reach it: rospy, unlike roscpp, would connect the node's /tf subscriber to its own /tf publisher
over TCP loopback, and reading them back only to drop them cost about 3 % of a core (bench_live).
"""
import math

import numpy as np
import rospy

from lidar_sweep.bagread import BagError, decode_transforms
from lidar_sweep.poses import IDENTITY, FixedFramePoses, PoseError, Poses, TransformStore


def _no_poses(count):
    return Poses(np.tile(IDENTITY, (count, 1)), np.zeros((count, 3)), np.zeros(count, dtype=bool))


class LivePoses(FixedFramePoses):
    """FixedFramePoses on a store that fills as TF comes: a chain not there (yet) is no pose, not an error.
    ``lookups`` counts the pose queries (one per batch of beams), ``last_error`` names what was missing.

    Messages are kept as they come and decoded together when the store is next used (a pose, a coverage or
    a count asked for, or PENDING_MESSAGES of them waiting): one decode and one store update for the many
    messages between two batches of beams, where one of each per message cost more than the beams' poses."""

    PENDING_MESSAGES = 200

    def __init__(self, store, fixed_frame):
        self._pending = []           # (serialised TFMessage, static) not decoded yet, in the order received
        self._transforms = 0         # transforms received and stored
        self._undecodable = 0
        self._last_error = None
        super().__init__(store, fixed_frame)
        self.lookups = 0

    @property
    def store(self):
        self._decode_pending()
        return self._store

    @store.setter
    def store(self, store):
        self._store = store

    @property
    def transforms(self):
        self._decode_pending()
        return self._transforms

    @property
    def undecodable(self):
        self._decode_pending()
        return self._undecodable

    @property
    def last_error(self):
        self._decode_pending()
        return self._last_error

    def covered_until(self, frame):
        """Newest time with a pose of ``frame`` (+inf for a chain of static links, -inf without a chain)."""
        try:
            return self.store.newest(self.fixed_frame, frame)
        except PoseError as error:
            self._last_error = str(error)
            return -math.inf

    def poses(self, frame, times):
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        self.lookups += 1
        try:
            poses = self.store.lookup(self.fixed_frame, frame, times)
        except PoseError as error:
            self._last_error = str(error)
            return _no_poses(times.size)
        # What the last lookup lacked, not what one at start-up lacked before TF came.
        missing = int(poses.ok.size - np.count_nonzero(poses.ok))
        self._last_error = None if not missing else (
            "no pose of %s in %s at %d of %d beams' times: the TF received does not cover them (late, stopped, "
            "a hole in it or an odometry reset)" % (frame, self.fixed_frame, missing, poses.ok.size))
        return poses

    def add_message(self, data, static):
        """One serialised tf2_msgs/TFMessage for the store."""
        self._pending.append((data, static))
        if len(self._pending) >= self.PENDING_MESSAGES:
            self._decode_pending()

    def _decode_pending(self):
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        for static in (True, False):
            messages = [(0.0, data) for data, is_static in pending if is_static == static]
            if not messages:
                continue
            try:
                decoded = [decode_transforms(messages)]
            except BagError:        # one bad message: the others still count
                decoded = []
                for message in messages:
                    try:
                        decoded.append(decode_transforms([message]))
                    except BagError as error:
                        self._undecodable += 1
                        self._last_error = "an undecodable TF message (%s)" % error
            for links in decoded:
                for (parent, child), (times, translations, rotations) in links.items():
                    self._store.add(parent, child, times, translations, rotations, static=static)
                    self._transforms += times.size

    def clear_moving(self):
        """Time jumped back: the moving links' samples (waiting ones too) belong to the old timeline and go; the
        static links stay, as tf2's static cache keeps them: /tf_static is latched and sent once, so clearing
        it left the node without its static links, and without clouds, for good."""
        self._pending = [(data, static) for data, static in self._pending if static]
        self._store.clear_moving()
        self._last_error = None


def _refuse_own_publisher(topic):
    """Keep this node's subscriber of ``topic`` from connecting to this node's own publisher of it.

    rospy's registration manager connects a subscriber to every publisher the master lists, its own node's
    included; its handler's ``_connect_topic`` is wrapped to answer "connected" for that one URI. Without the
    internals (another rospy), nothing is refused and the callerid check in ``receive`` drops the messages."""
    try:
        from rospy.impl.registration import RegManager, get_registration_listeners
        managers = [listener for listener in get_registration_listeners().listeners
                    if isinstance(listener, RegManager)]
    except (ImportError, AttributeError):
        return False
    own_uri = rospy.core.get_node_uri()
    for manager in managers:
        connect = manager.handler._connect_topic

        def connect_except_own(name, publisher_uri, connect=connect):
            if name == topic and publisher_uri == own_uri:
                return 1, "own publisher of %s not connected (lidar_sweep.nodes.tf_poses)" % topic, 0
            return connect(name, publisher_uri)

        manager.handler._connect_topic = connect_except_own
    return bool(managers)


def make_tf_poses(fixed_frame, cache_time, lock, on_tf=None, own_name=None):
    """A LivePoses fed by subscribers of /tf and /tf_static (raw; messages published by ``own_name``, this node,
    not received). Each message is stored under ``lock`` (the node's), then ``on_tf()`` is called, so the node
    learns at once that TF has come to cover held scans."""
    hook = LivePoses(TransformStore(keep=cache_time), fixed_frame)
    if own_name is not None:
        _refuse_own_publisher(rospy.resolve_name("/tf"))

    def receive(msg, static):
        if own_name is not None and msg._connection_header.get("callerid") == own_name:
            return
        with lock:
            hook.add_message(msg._buff, static)
        if on_tf is not None:
            on_tf()

    hook.subscribers = [rospy.Subscriber("/tf", rospy.AnyMsg, receive, callback_args=False, queue_size=500,
                                         tcp_nodelay=True),
                        rospy.Subscriber("/tf_static", rospy.AnyMsg, receive, callback_args=True, queue_size=100)]
    return hook
