"""Poses over time from TF samples: where the sweep base frame was, in the fixed frame, at each beam's own time
(DESIGN.md, Motion: clouds in a fixed frame).

A pose is a rotation (unit quaternion x, y, z, w) and a translation: ``p_parent = R(q)·p_child + t``, the
convention of a TF transform from ``parent`` (header.frame_id) to ``child`` (child_frame_id). Everything is
vectorised over query times: the assembler asks for one pose per beam.

- ``PoseTrack``: the samples of one moving transform, interpolated as tf2 does (position linearly, rotation
  by slerp), never extrapolated, and not across a jump (an odometry reset: a step no robot can make).
- ``TransformStore``: every link of a recording's /tf and /tf_static; ``lookup(target, source, times)``
  composes the chain between two frames link by link at each time, as tf2's lookup_transform does.
- ``FixedFramePoses``: the hook the assembler calls (pose of a frame in the fixed frame at given times).
Nothing here imports ROS; the live node fills a PoseTrack from a tf2 buffer instead.
"""
import math
from typing import NamedTuple

import numpy as np

# A step between two TF samples faster than this is a jump (an odometry reset, a relocalisation), not motion:
# nothing is interpolated across it.
MAX_LINEAR_SPEED = 10.0      # m/s
MAX_ANGULAR_SPEED = 4.0 * math.pi   # rad/s

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


class PoseError(ValueError):
    """No chain of transforms between two frames; the message names the frames there are and what is missing."""


# --- quaternions (x, y, z, w), vectorised over the first axis --------------------------------------------
def quaternion_multiply(a, b):
    """a·b (the rotation b, then a) for quaternions of shape (4,) or (N, 4), broadcast."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def quaternion_conjugate(q):
    q = np.array(q, dtype=np.float64)
    q[..., :3] *= -1.0
    return q


def rotate(q, v):
    """Vectors v (N×3 or 3) rotated by unit quaternions q (N×4 or 4), broadcast: v + 2w(u×v) + 2u×(u×v)."""
    q = np.asarray(q, dtype=np.float64)
    u, w = q[..., :3], q[..., 3:]
    uv = np.cross(u, v)
    return v + 2.0 * (w * uv + np.cross(u, uv))


def quaternion_to_matrix(q):
    """3×3 rotation matrix of one unit quaternion."""
    x, y, z, w = (float(c) for c in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def normalise(q):
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def slerp(q0, q1, s):
    """Spherical linear interpolation between unit quaternions q0 and q1 (N×4) at fractions s (N,), along the
    shorter arc."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where((dot < 0)[:, None], -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.minimum(dot, 1.0))
    sin_theta = np.sin(theta)
    # Close quaternions: the linear blend, renormalised, is slerp to far below a micro-radian.
    close = sin_theta < 1e-6
    safe = np.where(close, 1.0, sin_theta)
    w0 = np.where(close, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(close, s, np.sin(s * theta) / safe)
    return normalise(w0[:, None] * q0 + w1[:, None] * q1)


# --- one moving transform ----------------------------------------------------------------------------------
class Poses(NamedTuple):
    """Poses at query times: ``rotations`` N×4 quaternions, ``translations`` N×3, ``ok`` where there is one
    (elsewhere the rotation is the identity and the translation 0)."""
    rotations: np.ndarray
    translations: np.ndarray
    ok: np.ndarray

    def select(self, index):
        return Poses(self.rotations[index], self.translations[index], self.ok[index])

    def apply(self, points):
        """Points (N×3, one per pose) moved by their poses."""
        return rotate(self.rotations, points) + self.translations

    def inverse(self):
        conjugate = quaternion_conjugate(self.rotations)
        return Poses(conjugate, -rotate(conjugate, self.translations), self.ok)

    def compose(self, other):
        """self·other: the pose ``other`` expressed through ``self`` (T_a←b · T_b←c = T_a←c)."""
        return Poses(quaternion_multiply(self.rotations, other.rotations),
                     rotate(self.rotations, other.translations) + self.translations, self.ok & other.ok)


def constant_poses(count, rotation=IDENTITY, translation=(0.0, 0.0, 0.0)):
    return Poses(np.tile(np.asarray(rotation, dtype=np.float64), (count, 1)),
                 np.tile(np.asarray(translation, dtype=np.float64), (count, 1)), np.ones(count, dtype=bool))


class PoseTrack:
    """The samples of one transform over time (sorted by time; a later sample at the same time replaces the
    earlier), interpolated between samples and never beyond them or across a jump."""

    def __init__(self, times, translations, rotations):
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        translations = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
        rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 4)
        finite = np.isfinite(times) & np.isfinite(translations).all(1) & np.isfinite(rotations).all(1)
        norms = np.linalg.norm(rotations, axis=1)
        finite &= norms > 1e-9
        times, translations, rotations = times[finite], translations[finite], rotations[finite] / norms[finite, None]
        order = np.argsort(times, kind="stable")
        times, translations, rotations = times[order], translations[order], rotations[order]
        if times.size > 1:   # the last of equal stamps wins, as in tf2
            last = np.concatenate([np.diff(times) > 0, [True]])
            times, translations, rotations = times[last], translations[last], rotations[last]
        # One hemisphere from sample to sample, so slerp takes the short way.
        if rotations.shape[0] > 1:
            flips = np.sum(rotations[1:] * rotations[:-1], axis=1) < 0
            sign = np.cumprod(np.concatenate([[1.0], np.where(flips, -1.0, 1.0)]))
            rotations = rotations * sign[:, None]
        self.times, self.translations, self.rotations = times, translations, rotations
        # Segments no robot can cover: a jump. Queries inside one get no pose.
        if times.size > 1:
            dt = np.diff(times)
            distance = np.linalg.norm(np.diff(translations, axis=0), axis=1)
            dot = np.minimum(np.abs(np.sum(rotations[1:] * rotations[:-1], axis=1)), 1.0)
            turn = 2.0 * np.arccos(dot)
            self.jumps = (distance > MAX_LINEAR_SPEED * dt) | (turn > MAX_ANGULAR_SPEED * dt)
        else:
            self.jumps = np.zeros(0, dtype=bool)

    @property
    def size(self):
        return int(self.times.size)

    @property
    def start(self):
        return float(self.times[0]) if self.size else math.inf

    @property
    def end(self):
        return float(self.times[-1]) if self.size else -math.inf

    def at(self, times):
        """Poses at ``times`` (N,): ok only within [first, last] sample and not inside a jump."""
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        n = times.size
        if self.size == 0:
            return Poses(np.tile(IDENTITY, (n, 1)), np.zeros((n, 3)), np.zeros(n, dtype=bool))
        ok = (times >= self.times[0]) & (times <= self.times[-1])
        if self.size == 1:
            return Poses(np.tile(self.rotations[0], (n, 1)), np.tile(self.translations[0], (n, 1)), ok)
        upper = np.clip(np.searchsorted(self.times, times, side="right"), 1, self.size - 1)
        lower = upper - 1
        t0, t1 = self.times[lower], self.times[upper]
        s = np.clip((times - t0) / (t1 - t0), 0.0, 1.0)
        if self.jumps.any():
            ok &= ~(self.jumps[lower] & (s > 0.0) & (s < 1.0))
        translations = self.translations[lower] + s[:, None] * (self.translations[upper] - self.translations[lower])
        rotations = slerp(self.rotations[lower], self.rotations[upper], s)
        rotations[~ok], translations[~ok] = IDENTITY, 0.0
        return Poses(rotations, translations, ok)


# --- a recording's TF tree -----------------------------------------------------------------------------------
class TransformStore:
    """Every link of a TF tree, each a PoseTrack (moving, /tf) or one fixed pose (/tf_static). Samples are added
    in any order; the tracks are built once on first use."""

    def __init__(self):
        self._samples = {}      # (parent, child) -> [(times, translations, rotations), ...]
        self._static = {}       # (parent, child) -> (rotation, translation)
        self._tracks = None

    def add(self, parent, child, times, translations, rotations, static=False):
        """Samples of the transform parent → child (p_parent = R·p_child + t), quaternions x, y, z, w."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if static:
            self._static[(parent, child)] = (normalise(np.asarray(rotations, dtype=np.float64).reshape(-1, 4)[-1]),
                                             np.asarray(translations, dtype=np.float64).reshape(-1, 3)[-1])
        else:
            self._samples.setdefault((parent, child), []).append(
                (np.asarray(times, dtype=np.float64).reshape(-1), np.asarray(translations, dtype=np.float64),
                 np.asarray(rotations, dtype=np.float64)))
        self._tracks = None

    def _build(self):
        if self._tracks is None:
            self._tracks = {}
            for edge, parts in self._samples.items():
                self._tracks[edge] = PoseTrack(np.concatenate([p[0] for p in parts]),
                                               np.concatenate([np.reshape(p[1], (-1, 3)) for p in parts]),
                                               np.concatenate([np.reshape(p[2], (-1, 4)) for p in parts]))
            # The parent of each child: a frame has one parent in a TF tree; a static link wins over a moving one.
            self._parent = {child: parent for parent, child in self._tracks}
            self._parent.update({child: parent for parent, child in self._static})
        return self._tracks

    @property
    def empty(self):
        return not self._samples and not self._static

    def frames(self):
        frames = set()
        for parent, child in list(self._samples) + list(self._static):
            frames.update((parent, child))
        return frames

    def describe(self):
        """One line of the tree's links, for messages: ``odom -> base_link (moving, 500 samples), ...``."""
        tracks = self._build()
        links = ["%s -> %s (moving, %d samples)" % (p, c, tracks[(p, c)].size) for p, c in sorted(tracks)]
        links += ["%s -> %s (static)" % link for link in sorted(self._static)]
        return ", ".join(links) if links else "none"

    def _path_to_root(self, frame):
        path = [frame]
        while path[-1] in self._parent and len(path) <= len(self._parent):
            path.append(self._parent[path[-1]])
        return path

    def chain(self, target, source):
        """The links from ``source`` up to the common ancestor and down to ``target``: (up, down) lists of
        (parent, child). Raises PoseError naming what is missing."""
        self._build()
        target, source = target.lstrip("/"), source.lstrip("/")
        frames = self.frames()
        if self.empty:
            raise PoseError("no transform from %s to %s: the recording has no TF (/tf, /tf_static)"
                            % (target, source))
        missing = [f for f in (target, source) if f not in frames]
        if missing:
            raise PoseError("no transform from %s to %s: %s not in the recording's TF (frames: %s; links: %s)"
                            % (target, source, " and ".join(missing), ", ".join(sorted(frames)), self.describe()))
        up, down = self._path_to_root(source), self._path_to_root(target)
        common = next((f for f in up if f in down), None)
        if common is None:
            raise PoseError("no transform from %s to %s: their TF trees are not connected (%s ends at %s, %s at %s;"
                            " the link between them is missing; links: %s)"
                            % (target, source, source, up[-1], target, down[-1], self.describe()))
        up_links = [(up[i + 1], up[i]) for i in range(up.index(common))]
        down_links = [(down[i + 1], down[i]) for i in range(down.index(common))]
        return up_links, down_links

    def _link(self, link, times):
        if link in self._static:
            rotation, translation = self._static[link]
            return constant_poses(times.size, rotation, translation)
        return self._tracks[link].at(times)

    def lookup(self, target, source, times):
        """Poses of ``source`` in ``target`` at ``times``: p_target = R·p_source + t (tf2's
        lookup_transform(target, source, time)), each link interpolated at each time."""
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        up_links, down_links = self.chain(target, source)
        ancestor_from_source = constant_poses(times.size)
        for link in reversed(up_links):            # root side first: T_anc←a · T_a←b · … · T_y←source
            ancestor_from_source = ancestor_from_source.compose(self._link(link, times))
        ancestor_from_target = constant_poses(times.size)
        for link in reversed(down_links):
            ancestor_from_target = ancestor_from_target.compose(self._link(link, times))
        return ancestor_from_target.inverse().compose(ancestor_from_source)

    def coverage(self, target, source):
        """(first, last) time at which every moving link between the two frames has samples."""
        up_links, down_links = self.chain(target, source)
        moving = [self._tracks[link] for link in up_links + down_links if link not in self._static]
        if not moving:
            return -math.inf, math.inf
        return max(track.start for track in moving), min(track.end for track in moving)


class FixedFramePoses:
    """The assembler's pose hook for a recording: poses of a frame in ``fixed_frame`` from a TransformStore."""

    def __init__(self, store, fixed_frame):
        self.store = store
        self.fixed_frame = fixed_frame

    def check(self, frame):
        """Raises PoseError when ``frame`` has no chain to the fixed frame."""
        self.store.chain(self.fixed_frame, frame)

    def poses(self, frame, times):
        return self.store.lookup(self.fixed_frame, frame, times)

    def covered_until(self, frame):
        return self.store.coverage(self.fixed_frame, frame)[1]
