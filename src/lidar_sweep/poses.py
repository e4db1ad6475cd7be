"""Poses over time from TF samples: where the sweep base frame was, in the fixed frame, at each beam's own time
(DESIGN.md, Motion: clouds in a fixed frame).

A pose is a rotation (unit quaternion x, y, z, w) and a translation: ``p_parent = R(q)·p_child + t``, the
convention of a TF transform from ``parent`` (header.frame_id) to ``child`` (child_frame_id). Everything is
vectorised over query times: the assembler asks for one pose per beam.

- ``PoseTrack``: the samples of one moving transform, interpolated as tf2 does (position linearly, rotation
  by slerp), never extrapolated, and not across a jump (an odometry reset: a step no robot can make).
  ``at(times)`` gives a ``BeamPoses``: the poses evaluated block by block as they are used, ``apply`` moving
  points by them in one pass (by the yaw alone where the track turns about z alone).
- ``TransformStore``: every link of a recording's /tf and /tf_static; ``lookup(target, source, times)``
  gives what tf2's lookup_transform does, from the chain composed once at the links' sample times.
- ``FixedFramePoses``: the hook the assembler calls (pose of a frame in the fixed frame at given times).
Nothing here imports ROS; the live node (nodes/tf_poses) feeds a TransformStore the /tf it receives.
"""
import math
from typing import NamedTuple

import numpy as np

from lidar_sweep import timing

# A step between two TF samples faster than this is a jump (an odometry reset, a relocalisation), not motion:
# nothing is interpolated across it.
MAX_LINEAR_SPEED = 10.0      # m/s
MAX_ANGULAR_SPEED = 4.0 * math.pi   # rad/s
# Samples of a moving link farther apart than this are a hole (TF stopped), not motion to interpolate: tf2 would
# interpolate across any gap in its cache; the live hook (nodes/tf_poses.py) refuses it with the same limit.
MAX_TF_GAP = 1.0             # s

# A track whose rotations are all about z (x and y of every quaternion within this of 0: a tilt below 2e-9 rad,
# 0.1 µm at 40 m) turns about z alone: a ground robot's odometry, with the links that do not tilt it.
PLANAR_TOLERANCE = 1e-9

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
_WXYZ = [3, 0, 1, 2]     # quaternion rows x, y, z, w reordered w, x, y, z
# Beams a pose step works on at once: its temporaries then stay in the CPU's cache (a whole recording's beams
# at once take half as long again per beam), and the live node's batch of about 16 scans (some 8000 beams) is
# one block, not one and a scrap (each block costs some 20 µs of NumPy calls). Measured ad hoc: 8192, 16384 and
# 32768 beams a block cost 49, 31 and 34 ns a beam on 130 000 beams.
BLOCK = 16384


class PoseError(ValueError):
    """No chain of transforms between two frames; the message names the frames there are and what is missing."""


# --- quaternions (x, y, z, w), vectorised over the first axis --------------------------------------------
def quaternion_multiply(a, b):
    """a·b (the rotation b, then a) for quaternions of shape (4,) or (N, 4), broadcast. With one side a single
    quaternion (a chain's static link, composed at every knot) it is one matrix product."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if b.ndim == 1 or (b.shape[0] == 1 and a.ndim == 2):
        bx, by, bz, bw = b.reshape(4).tolist()
        product = a @ np.array([[bw, -bz, by, -bx], [bz, bw, -bx, -by], [-by, bx, bw, -bz], [bx, by, bz, bw]])
        return product if b.ndim == 2 or a.ndim == 2 else product.reshape(4)
    if a.ndim == 1 or a.shape[0] == 1:
        ax, ay, az, aw = a.reshape(4).tolist()
        return b @ np.array([[aw, az, -ay, -ax], [-az, aw, ax, -ay], [ay, -ax, aw, -az], [ax, ay, az, aw]])
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def quaternion_conjugate(q):
    q = np.array(q, dtype=np.float64)
    q[..., :3] *= -1.0
    return q


def rotate(q, v):
    """Vectors v (N×3 or 3) rotated by unit quaternions q (N×4 or 4), broadcast: v + 2w(u×v) + 2u×(u×v).
    The result is stored coordinate by coordinate, so its columns are contiguous like the projection's."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    shape = np.broadcast(q[..., 0], v[..., 0]).shape
    return _rotate_cyclic(_cyclic(q[..., :3], shape), q[..., 3], _cyclic(v, shape)).T


def _cyclic(vectors, shape, dtype=np.float64):
    """Vectors (N×3, or one of 3 broadcast to ``shape``) as the rows x, y, z, x, y (5 × shape): rows[1:4] and
    rows[2:5] are then the components shifted by one and by two, so a cross product takes three whole-array
    operations instead of nine."""
    rows = np.empty((5,) + shape, dtype=dtype)
    rows[0:3] = vectors.T if vectors.ndim == 2 else vectors.reshape((3,) + (1,) * len(shape))
    rows[3:5] = rows[0:2]
    return rows


def _rotate_cyclic(u, w, v):
    """The vectors v rotated by the unit quaternions (u, w), element by element: v + w·c + u×c with c = 2·u×v
    (u and v as _cyclic rows, w broadcast against them). Returns the 3 rows x, y, z. In place where it can be:
    on a batch of beams the temporaries cost as much as the arithmetic."""
    c = np.empty_like(v)
    np.multiply(u[1:4], v[2:5], out=c[0:3])
    c[0:3] -= u[2:5] * v[1:4]
    c[0:3] += c[0:3]
    c[3:5] = c[0:2]
    rotated = c[0:3] * w
    rotated += v[0:3]
    rotated += u[1:4] * c[2:5]
    rotated -= u[2:5] * c[1:4]
    return rotated


# --- one moving transform ----------------------------------------------------------------------------------
def _valid_samples(times, translations, rotations):
    """The samples with finite values and a rotation that is one (normalised): arrays N, N×3, N×4."""
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    translations = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 4)
    norms = np.sqrt(np.einsum("ij,ij->i", rotations, rotations))   # not finite where a component is not
    good = np.isfinite(times) & np.isfinite(translations).all(1) & np.isfinite(norms) & (norms > 1e-9)
    if not good.all():
        times, translations, rotations, norms = times[good], translations[good], rotations[good], norms[good]
    return times, translations, rotations / norms[:, None]


def _in_time_order(times, translations, rotations):
    """The samples sorted by time (stably), the last of equal stamps kept, as in tf2."""
    if times.size > 1 and not np.all(times[1:] > times[:-1]):
        order = np.argsort(times, kind="stable")
        times, translations, rotations = times[order], translations[order], rotations[order]
        last = np.concatenate([np.diff(times) > 0, [True]])
        times, translations, rotations = times[last], translations[last], rotations[last]
    return times, translations, rotations


class Poses(NamedTuple):
    """Poses at query times: ``rotations`` N×4 quaternions, ``translations`` N×3, ``ok`` where there is one
    (elsewhere the rotation is the identity and the translation 0)."""
    rotations: np.ndarray
    translations: np.ndarray
    ok: np.ndarray

    def select(self, index):
        return Poses(self.rotations[index], self.translations[index], self.ok[index])

    def apply(self, points, overwrite=False):
        """Points (N×3, one per pose) moved by their poses (into a new array: ``overwrite``, as BeamPoses.apply
        takes it, is allowed but not needed here)."""
        if self.ok.size <= BLOCK:
            moved = rotate(self.rotations, points)
            moved += self.translations
            return moved
        moved = np.empty((3, self.ok.size)).T
        for start in range(0, self.ok.size, BLOCK):
            block = slice(start, start + BLOCK)
            moved[block] = rotate(self.rotations[block], points[block])
            moved[block] += self.translations[block]
        return moved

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
    earlier), interpolated between samples and never beyond them, across a jump or across a hole longer than
    MAX_TF_GAP. ``static``: one pose that holds at every time (a /tf_static link).

    ``at`` is the per-beam hot path: each segment's slerp angle and direction are worked out once here, so a
    query costs a search, a cosine, a sine and a few products per beam, in blocks of BLOCK beams."""

    def __init__(self, times, translations, rotations, static=False, checked=False):
        """``checked``: the samples are known finite, unit and in strictly increasing time order (a composed
        chain's): the checks are skipped."""
        if checked:
            self._prepare(times, translations, rotations, static)
            return
        times, translations, rotations = _in_time_order(*_valid_samples(times, translations, rotations))
        if static and times.size:
            times, translations, rotations = times[-1:], translations[-1:], rotations[-1:]
        self._prepare(times, translations, rotations, static)

    def _prepare(self, times, translations, rotations, static):
        # One hemisphere from sample to sample, so slerp takes the short way.
        if rotations.shape[0] > 1:
            flips = np.einsum("ij,ij->i", rotations[1:], rotations[:-1]) < 0
            if flips.any():
                sign = np.cumprod(np.concatenate([[1.0], np.where(flips, -1.0, 1.0)]))
                rotations = rotations * sign[:, None]
        self.static = bool(static)
        self.times, self.translations, self.rotations = times, translations, rotations
        self._rotation_rows = self._rotation_rows32 = None
        self.height = None
        if times.size > 1:
            dt = np.diff(times)
            first, last = rotations[:-1], rotations[1:]
            # A tiny angle stands in for 0: sin(sθ)/sin θ is then s to machine precision.
            theta = np.maximum(np.arccos(np.minimum(np.einsum("ij,ij->i", first, last), 1.0)), 1e-9)
            self._theta = theta
            steps = np.diff(translations, axis=0)
            # Per segment, as rows (what BeamPoses gathers per beam, all rows in one take): the first sample's
            # position and the step to the next; the rotations' rows (_rotation_table) when first asked for.
            self._translation_rows = np.vstack([translations[:-1].T, steps.T])
            # Turning about z alone, a pose is a yaw and a position: slerp between two such rotations is the
            # yaw interpolated linearly (the short way, as slerp in one hemisphere goes), and moving a point
            # needs a cosine, a sine and four products, where the quaternion's rotation takes some twenty. Its
            # rows: the translation rows, then the first sample's yaw and the turn to the next.
            self.planar = bool(np.all(np.abs(rotations[:, :2]) <= PLANAR_TOLERANCE))
            if self.planar:
                yaw = 2.0 * np.arctan2(rotations[:, 2], rotations[:, 3])
                turn = np.remainder(np.diff(yaw) + math.pi, 2.0 * math.pi) - math.pi
                # At one height throughout (a ground robot: every z step exactly 0) the height is one number,
                # and a beam's gather takes six rows (x, y, their steps, yaw, turn), not eight.
                self.height = float(translations[0, 2]) if not steps[:, 2].any() else None
                xy = [0, 1, 3, 4] if self.height is not None else slice(None)
                self._planar_rows = np.vstack([self._translation_rows[xy], yaw[:-1], turn])
            distance = np.sqrt(np.einsum("ij,ij->i", steps, steps))
            # The segments no robot can cover (a jump) or a hole: no pose inside them.
            self.jumps = (distance > MAX_LINEAR_SPEED * dt) | (2.0 * theta > MAX_ANGULAR_SPEED * dt) | (dt > MAX_TF_GAP)
            self._positions = np.arange(times.size, dtype=np.float64)
        else:
            self.jumps = np.zeros(0, dtype=bool)
            self.planar = False
        jumps = np.flatnonzero(self.jumps)
        self._jump_starts, self._jump_ends = times[jumps], times[jumps + 1]

    def _rotation_table(self, single=False):
        """Per segment, as rows: the slerp angle, the first sample's rotation and the unit quaternion towards
        the next (each w, x, y, z: see BeamPoses.apply for why w comes first); float64, or float32 (``single``).
        Made on first use: a planar track's points are moved without them."""
        if self._rotation_rows is None:
            first, last, theta = self.rotations[:-1], self.rotations[1:], self._theta
            # Slerp as q0·cos(sθ) + r·sin(sθ), r the unit quaternion orthogonal to q0 towards q1: per beam one
            # gather, a cosine and a sine, where w0·q0 + w1·q1 needs both ends and 1/sin θ.
            towards = (last - np.cos(theta)[:, None] * first) / np.sin(theta)[:, None]
            self._rotation_rows = np.vstack([theta, first.T[_WXYZ], towards.T[_WXYZ]])
            self._rotation_rows32 = self._rotation_rows.astype(np.float32)
        return self._rotation_rows32 if single else self._rotation_rows

    @property
    def size(self):
        return int(self.times.size)

    @property
    def start(self):
        if self.static and self.size:
            return -math.inf
        return float(self.times[0]) if self.size else math.inf

    @property
    def end(self):
        if self.static and self.size:
            return math.inf
        return float(self.times[-1]) if self.size else -math.inf

    def at(self, times):
        """Poses at ``times`` (N,): ok only within [first, last] sample and not inside a jump. Only ``ok`` is
        worked out here; the BeamPoses evaluates the poses block by block as they are used, and moves points by
        them without forming them first."""
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        n = times.size
        if self.size == 0:
            return Poses(np.tile(IDENTITY, (n, 1)), np.zeros((n, 3)), np.zeros(n, dtype=bool))
        if self.size == 1:
            ok = np.ones(n, dtype=bool) if self.static else times == self.times[0]
            return Poses(np.tile(self.rotations[0], (n, 1)), np.tile(self.translations[0], (n, 1)), ok)
        ok = times >= self.times[0]
        ok &= times <= self.times[-1]
        if self._jump_starts.size:
            # Inside a jump there is no pose; at a sample itself (either end of the segment) there is.
            ok &= ~timing.strictly_inside(times, self._jump_starts, self._jump_ends)
        return BeamPoses(self, times, ok)

    def _locate(self, times):
        """(segment, fraction into it) of each time, clamped to the samples' span."""
        # The fractional sample index of each time (np.interp's C loop), split into segment and fraction.
        fraction = np.interp(times, self.times, self._positions)
        lower = fraction.astype(np.intp)
        np.minimum(lower, self.size - 2, out=lower)
        fraction -= lower
        return lower, fraction


class BeamPoses:
    """Poses of a PoseTrack at many times, evaluated only as they are used, block by block (BLOCK times at once,
    so the temporaries stay in the CPU's cache): ``apply`` moves points by them in one pass of slerp and
    rotation, ``rotations``/``translations`` (for composing) are formed on first use. The interface of Poses;
    where ``ok`` is false the pose is the identity."""

    def __init__(self, track, times, ok):
        self.track, self.times, self.ok = track, times, ok
        self._poses = None

    def select(self, index):
        return BeamPoses(self.track, self.times[index], self.ok[index])

    def poses(self):
        """The Poses (float64 quaternions and translations), formed once."""
        if self._poses is None:
            n, track = self.ok.size, self.track
            # Coordinate-major storage (N×4 and N×3 views of 4×N and 3×N), as the per-beam arithmetic makes them.
            rotations, translations = np.empty((4, n)), np.empty((3, n))
            for start in range(0, n, BLOCK):
                block = slice(start, start + BLOCK)
                lower, fraction = track._locate(self.times[block])
                rotations[:, block] = _slerp(track._rotation_table(), lower, fraction)[[2, 3, 4, 1]]   # x, y, z, w
                _translate(track, lower, fraction, translations[:, block])
            rotations, translations = rotations.T, translations.T
            if not self.ok.all():
                rotations[~self.ok], translations[~self.ok] = IDENTITY, 0.0
            self._poses = Poses(rotations, translations, self.ok)
        return self._poses

    @property
    def rotations(self):
        return self.poses().rotations

    @property
    def translations(self):
        return self.poses().translations

    def inverse(self):
        return self.poses().inverse()

    def compose(self, other):
        return self.poses().compose(other)

    def apply(self, points, overwrite=False):
        """Points (N×3, one per pose) moved by their poses: per block the slerp and the rotation in float32 (as
        the projection's trigonometry: < 3 µm at 40 m, far below the sensor's millimetre, and half the memory
        traffic), the translation in float64 (odometry coordinates may be large); on a planar track the yaw
        and its rotation in float64. ``overwrite``: the points are a temporary of the caller's, laid out as
        rows (the transpose of a 3×N array, as Mount.project makes them), and are moved in place: no output
        array to allocate and fill, and the data stays where the cache has it."""
        track, n = self.track, self.ok.size
        in_place = overwrite and points.dtype == np.float64 and points.T.flags.c_contiguous
        moved = points.T if in_place else np.empty((3, n))
        kept = None
        if not self.ok.all():
            kept = np.flatnonzero(~self.ok)
            kept = (kept, points[kept].copy())
        for start in range(0, n, BLOCK):
            block = slice(start, start + BLOCK)
            lower, fraction = track._locate(self.times[block])
            out = moved[:, block]
            if track.planar:
                if not in_place:
                    out[...] = points[block].T
                _move_yawed(track, lower, fraction, out)
                continue
            rows = _slerp(track._rotation_table(single=True), lower, fraction)
            # w first: with x and y copied after z (over the spent "towards" rows), rows 2-6 are x, y, z, x, y,
            # the quaternion's vector part as _cyclic rows, with no copy of z.
            rows[5:7] = rows[2:4]
            rotated = _rotate_cyclic(rows[2:7], rows[1], _cyclic(points[block], (lower.size,), np.float32))
            _translate(track, lower, fraction, out)
            out += rotated
        moved = moved.T
        if kept is not None:
            moved[kept[0]] = kept[1]
        return moved


def _slerp(rotation_rows, lower, fraction):
    """The segments' rotation rows (PoseTrack._rotation_table, float64 or float32) gathered at ``lower`` with
    rows 1-4 the slerped quaternion (w, x, y, z) at each ``fraction``, in place on the gathered copy."""
    rows = rotation_rows.take(lower, axis=1)
    phase = rows[0]
    np.multiply(phase, fraction, out=phase, casting="same_kind")
    quaternion, towards = rows[1:5], rows[5:9]
    quaternion *= np.cos(phase)
    towards *= np.sin(phase)
    quaternion += towards
    return rows


def _move_yawed(track, lower, fraction, rows):
    """Move the points ``rows`` (3 rows, in place) by the planar track's interpolated yaw and position (float64):
    its rows gathered in one take (position, step, yaw, turn), x and y turned with one temporary."""
    pose = track._planar_rows.take(lower, axis=1)
    axes = 3 if track.height is None else 2       # the position's rows: x, y (and z where the height changes)
    yaw = pose[2 * axes + 1]
    yaw *= fraction
    yaw += pose[2 * axes]
    cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
    position = pose[axes:2 * axes]
    position *= fraction
    position += pose[0:axes]
    x, y = rows[0], rows[1]
    turned_y = np.multiply(sin_yaw, y)
    y *= cos_yaw
    sin_yaw *= x
    y += sin_yaw
    x *= cos_yaw
    x -= turned_y
    rows[0:axes] += position
    if track.height is not None:
        rows[2] += track.height


def _translate(track, lower, fraction, out):
    """The interpolated positions (3 rows) into ``out``: the segment's first position plus its step times the
    fraction."""
    rows = track._translation_rows.take(lower, axis=1)
    np.multiply(rows[3:6], fraction, out=out)
    out += rows[0:3]


# --- a recording's TF tree -----------------------------------------------------------------------------------
class TransformStore:
    """Every link of a TF tree, each a PoseTrack (moving, /tf) or one fixed pose (/tf_static). Samples are added
    in any order (a recording read once, or a live /tf subscription); the tracks are built on first use after
    a change. ``keep`` (s, live): samples older than this behind each link's newest are let go (and messages
    speak of "the TF received", not of "the recording").

    ``track(target, source)`` composes a chain once over all its samples: at every sample time of any moving
    link on it (the knots), each link is interpolated and the chain composed exactly, as tf2 does; between
    knots the composed pose is interpolated again (slerp is invariant under the static links' rotations, so
    only a static lever arm on a turning link makes it differ from tf2's per-link result, by r·θ²/8:
    micrometres at TF rates)."""

    def __init__(self, keep=None):
        self.keep = keep
        self.clear()

    def clear(self):
        self._samples = {}      # (parent, child) -> _LinkSamples
        self._static = set()    # links sent on /tf_static (static, even if also sent on /tf)
        self._parent = {}       # child -> parent: a frame has one parent in a TF tree (the latest wins)
        self._newest = {}       # link -> newest sample time
        self._tracks = {}       # link -> PoseTrack (offline every link; live the static ones), as of _build
        self._changed = set()   # links with samples added since the last _build
        self._chains = {}
        self._links = {}        # (target, source) -> chain(): the tree's shape changes far less than its samples
        self.left_out = {}      # link -> samples not kept: not finite, no rotation, or a frame to itself
        # What changed in the static part of the tree after it was first sent: {link: times its pose changed},
        # {child: [(old parent, new parent)]}. tf2 lets the last one hold at every time (a recording's whole TF
        # read first: for every beam; live: from when it comes), so these are said, not hidden.
        self.static_changes = {}
        self.reparented = {}
        self._static_pose = {}

    def clear_moving(self):
        """Let go of every moving link's samples; the static links (and what was left out) stay."""
        for link in [link for link in self._samples if link not in self._static]:
            del self._samples[link]
            self._newest.pop(link, None)
            self._tracks.pop(link, None)
            self._changed.discard(link)
        self._parent = {child: parent for parent, child in self._samples}
        self._chains, self._links = {}, {}

    def add(self, parent, child, times, translations, rotations, static=False):
        """Samples of the transform parent → child (p_parent = R·p_child + t), quaternions x, y, z, w."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        link = (parent, child)
        given = np.size(times)
        times, translations, rotations = _valid_samples(times, translations, rotations)   # once, as they come
        if parent == child:
            times = times[:0]
        if times.size < given:
            self.left_out[link] = self.left_out.get(link, 0) + given - int(times.size)
        if not times.size:
            return
        if self._parent.get(child) != parent or link not in self._samples or (static and link not in self._static):
            old = self._parent.get(child)
            if old is not None and old != parent and (static or (old, child) in self._static):
                self.reparented.setdefault(child, []).append((old, parent))
            self._parent[child] = parent
            self._links = {}
        if static:
            before = self._static_pose.get(link)
            changes = sum(not _same_pose((translations[k - 1], rotations[k - 1]), (translations[k], rotations[k]))
                          for k in range(1, min(times.size, MAX_STATIC_COMPARED)))
            changes += before is not None and not _same_pose(before, (translations[0], rotations[0]))
            if changes:
                self.static_changes[link] = self.static_changes.get(link, 0) + int(changes)
            self._static_pose[link] = (translations[-1], rotations[-1])
        self._samples.setdefault(link, _LinkSamples()).add(times, translations, rotations)
        if static:
            self._static.add(link)
        self._newest[link] = max(self._newest.get(link, -math.inf), float(times.max()))
        self._changed.add(link)
        self._chains = {}

    def _build(self):
        """The links' samples settled (in time order; live, those older than ``keep`` let go) and a PoseTrack
        of each link (live, of each static link only), for the links changed since the last call."""
        for link in self._changed:
            static = link in self._static
            samples = self._samples[link]
            samples.settle(self._newest[link] - self.keep if self.keep is not None and not static else -math.inf)
            if self.keep is None or static:
                self._tracks[link] = PoseTrack(*samples.view(), static=static)
        self._changed.clear()
        return self._tracks

    @property
    def empty(self):
        return not self._samples

    def frames(self):
        frames = set()
        for parent, child in self._samples:
            frames.update((parent, child))
        return frames

    def describe(self):
        """One line of the tree's links, for messages: ``odom -> base_link (moving, 500 samples), ...``."""
        self._build()
        links = ["%s -> %s (%s)" % (p, c, "static" if (p, c) in self._static else
                                    "moving, %d samples" % self._samples[(p, c)].size)
                 for p, c in sorted(self._samples)]
        text = ", ".join(links) if links else "none"
        if self.left_out:
            text += "; left out: %s" % ", ".join("%s -> %s %d sample%s" % (p, c, n, "s" if n > 1 else "")
                                                 for (p, c), n in sorted(self.left_out.items()))
            text += " (not finite, no rotation, or a frame to itself)"
        if self.static_changes:
            text += "; static links changed after they were first sent: %s (the last pose holds%s)" % (
                ", ".join("%s -> %s %d time%s" % (p, c, n, "s" if n > 1 else "")
                          for (p, c), n in sorted(self.static_changes.items())),
                " at every time" if self.keep is None else " from when it came")
        if self.reparented:
            text += "; frames given another parent: %s" % ", ".join(
                "%s (%s)" % (child, ", then ".join("%s -> %s" % pair for pair in pairs))
                for child, pairs in sorted(self.reparented.items()))
        return text

    def _path_to_root(self, frame):
        path = [frame]
        while path[-1] in self._parent and len(path) <= len(self._parent):
            path.append(self._parent[path[-1]])
        return path

    def chain(self, target, source):
        """The links from ``source`` up to the common ancestor and from ``target`` up to it: (up, down) lists
        of (parent, child). Raises PoseError naming what is missing."""
        target, source = target.lstrip("/"), source.lstrip("/")
        key = (target, source)
        if key not in self._links:
            self._links[key] = self._find_chain(target, source)
        return self._links[key]

    def _find_chain(self, target, source):
        frames = self.frames()
        if self.empty:
            raise PoseError("no transform from %s to %s: %s (/tf, /tf_static)"
                            % (target, source, "the recording has no TF" if self.keep is None else "no TF received"))
        missing = [f for f in (target, source) if f not in frames]
        if missing:
            raise PoseError("no transform from %s to %s: %s not in %s (frames: %s; links: %s)"
                            % (target, source, " and ".join(missing), "the recording's TF" if self.keep is None else
                               "the TF received", ", ".join(sorted(frames)), self.describe()))
        up, down = self._path_to_root(source), self._path_to_root(target)
        common = next((f for f in up if f in down), None)
        if common is None:
            raise PoseError("no transform from %s to %s: their TF trees are not connected (%s ends at %s, %s at %s;"
                            " the link between them is missing; links: %s)"
                            % (target, source, source, up[-1], target, down[-1], self.describe()))
        up_links = [(up[i + 1], up[i]) for i in range(up.index(common))]
        down_links = [(down[i + 1], down[i]) for i in range(down.index(common))]
        return up_links, down_links

    def _compose(self, links, times, tracks):
        """T_ancestor←frame at ``times`` for the links from the ancestor's side down (each link interpolated;
        a static link's one pose broadcast)."""
        pose = None
        for link in reversed(links):      # root side first: T_anc←a · T_a←b · … · T_y←frame
            track = tracks[link]
            if track.static and track.size:
                step = Poses(track.rotations, track.translations, np.ones(1, dtype=bool))
            else:
                step = track.at(times)
            pose = step if pose is None else pose.compose(step)
        if pose is None:
            return constant_poses(times.size)
        if pose.ok.size != times.size:    # static links only
            pose = Poses(np.tile(pose.rotations, (times.size, 1)), np.tile(pose.translations, (times.size, 1)),
                         np.ones(times.size, dtype=bool))
        return pose

    def _chain_track(self, up_links, down_links, tracks):
        """The chain composed exactly at every sample time of its moving links (``tracks``: a PoseTrack per
        link, or the _Samples of its one moving link), as a PoseTrack."""
        moving = [tracks[link] for link in up_links + down_links if not tracks[link].static]
        if moving and isinstance(moving[0], _Samples):
            knots = moving[0].times
        else:
            knots = np.unique(np.concatenate([track.times for track in moving])) if moving else np.zeros(1)
        poses = self._compose(up_links, knots, tracks)
        if down_links:
            poses = self._compose(down_links, knots, tracks).inverse().compose(poses)
        ok = poses.ok
        return PoseTrack(knots[ok], poses.translations[ok], poses.rotations[ok], static=not moving, checked=True)

    def track(self, target, source):
        """The PoseTrack of ``source`` in ``target`` (p_target = R·p_source + t) over the whole store."""
        key = (target.lstrip("/"), source.lstrip("/"))
        if key not in self._chains:
            up_links, down_links = self.chain(target, source)
            tracks = self._build()
            if self.keep is not None:      # live: the moving links' tracks are made for what is asked
                tracks = self._span_tracks(up_links + down_links, -math.inf, math.inf)
            self._chains[key] = self._chain_track(up_links, down_links, tracks)
        return self._chains[key]

    def _span_tracks(self, links, first, last):
        """A PoseTrack per link of just the samples that a chain over [first, last] needs: per moving link the
        samples inside and the one on either side. The composed chain's knots around any time in there are the
        latest of the links' samples before it and the earliest after it, so every link has both."""
        spans = dict(self._build())
        moving = [link for link in links if link not in spans]
        for link in moving:
            times, translations, rotations = self._samples[link].view()
            before, after = _bracket(times, first, last)
            window = (times[before:after], translations[before:after], rotations[before:after])
            # One moving link (the usual odom -> base_link): the chain's knots are its own samples (valid and in
            # time order since they were stored), which need no interpolating.
            spans[link] = _Samples(*window) if len(moving) == 1 else PoseTrack(*window)
        return spans

    def lookup(self, target, source, times):
        """Poses of ``source`` in ``target`` at ``times`` (tf2's lookup_transform(target, source, time)).
        Live (``keep`` set), where every TF message changes the store, the chain is composed over the span of
        ``times`` only: a lookup then costs what it asks for, not what the cache holds."""
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        key = (target.lstrip("/"), source.lstrip("/"))
        if self.keep is None or key in self._chains or not times.size:
            return self.track(target, source).at(times)
        up_links, down_links = self.chain(target, source)
        finite = times[np.isfinite(times)]
        if not finite.size:
            return self.track(target, source).at(times)
        tracks = self._span_tracks(up_links + down_links, float(finite.min()), float(finite.max()))
        return self._chain_track(up_links, down_links, tracks).at(times)

    def coverage(self, target, source):
        """(first, last) time at which there is a pose of ``source`` in ``target``."""
        track = self.track(target, source)
        return track.start, track.end

    def newest(self, target, source):
        """The newest time with a pose of ``source`` in ``target`` (+inf for static links only), from the links'
        newest samples alone: cheap enough to ask after every /tf message."""
        up_links, down_links = self.chain(target, source)
        moving = [self._newest[link] for link in up_links + down_links if link not in self._static]
        return min(moving) if moving else math.inf


# Samples of one static link compared one by one in one add (a recording's re-sent /tf_static: a few).
MAX_STATIC_COMPARED = 1000


def _same_pose(a, b):
    """Two (translation, quaternion) poses within 0.1 mm and 0.02° of each other (a re-sent static link)."""
    return bool(np.abs(a[0] - b[0]).max() <= 1e-4 and abs(float(np.dot(a[1], b[1]))) >= 1.0 - 1e-8)


class _LinkSamples:
    """One link's samples: once settled, valid and in time order, in arrays with room to grow at the end. Samples
    that come after the newest and in order (a live /tf) are appended in place, and the oldest are let go by
    moving the start, so keeping a cache costs what comes and goes, not the whole cache, at every use; samples
    out of order are merged by a stable sort, the last of equal stamps kept (as tf2 keeps them). The arrays a
    view gives are never written again."""

    def __init__(self):
        self._times, self._translations, self._rotations = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4))
        self._start = self._end = 0
        self._added = []

    def add(self, times, translations, rotations):
        self._added.append((times, translations, rotations))

    @property
    def size(self):
        return self._end - self._start

    def view(self):
        start, end = self._start, self._end
        return self._times[start:end], self._translations[start:end], self._rotations[start:end]

    def settle(self, keep_from=-math.inf):
        """Merge in what was added since the last call, then let go of the samples before ``keep_from``."""
        if self._added:
            added = self._added[0] if len(self._added) == 1 else tuple(
                np.concatenate([part[i] for part in self._added]) for i in range(3))
            self._added = []
            times = added[0]
            newest = self._times[self._end - 1] if self._end > self._start else -math.inf
            if times[0] > newest and (times.size < 2 or bool(np.all(times[1:] > times[:-1]))):
                self._append(*added)
            else:
                merged = _in_time_order(*(np.concatenate([old, new]) for old, new in zip(self.view(), added)))
                self._times, self._translations, self._rotations = merged
                self._start, self._end = 0, merged[0].size
        if keep_from > -math.inf and self._end > self._start:
            self._start += int(np.searchsorted(self._times[self._start:self._end], keep_from, side="left"))

    def _append(self, times, translations, rotations):
        count, kept = times.size, self._end - self._start
        if self._end + count > self._times.size:      # full: the kept samples to the front of arrays twice their need
            capacity = max(2 * (kept + count), 256)
            arrays = []
            for old in (self._times, self._translations, self._rotations):
                new = np.empty((capacity,) + old.shape[1:])
                new[:kept] = old[self._start:self._end]
                arrays.append(new)
            self._times, self._translations, self._rotations = arrays
            self._start, self._end = 0, kept
        end = self._end + count
        self._times[self._end:end] = times
        self._translations[self._end:end] = translations
        self._rotations[self._end:end] = rotations
        self._end = end


class _Samples(NamedTuple):
    """A moving link's stored samples, standing in for its PoseTrack where they are the only knots of a chain:
    ``at`` is asked only at their own times."""
    times: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray
    static = False

    def at(self, times):
        return Poses(self.rotations, self.translations, np.ones(self.times.size, dtype=bool))


def _bracket(times, first, last):
    """(start, stop): the slice of sorted ``times`` over [first, last] with the sample just before it and the
    one just after (the last of equal stamps at either end: it is the one that counts)."""
    before = max(int(np.searchsorted(times, first, "right")) - 1, 0)
    after = min(int(np.searchsorted(times, last, "left")), times.size - 1)
    return before, int(np.searchsorted(times, times[after], "right"))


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
        return self.store.newest(self.fixed_frame, frame)
