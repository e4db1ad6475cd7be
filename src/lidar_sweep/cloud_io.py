"""Output files, each written whole or not at all: cloud files (PLY, PCD) by NumPy, preview pictures by Open3D.

Every output is written under a temporary name beside it (``.NAME.XXXX.part.ext``, made with the umask's
mode), flushed to disk, checked (its size; for a cloud file its header read back and the point count against
the length) and only then renamed into place. A write error (a full disk, an I/O error, a read-only folder)
is an OutputError naming the real output, and the temporary file is removed; so are all pending ones when the
program is interrupted (interrupt_on_signals turns SIGTERM into the same unwinding as Ctrl-C).

The cloud writers are one header and one write of the structured point array (lidar_sweep.cloud's file
layout): the file is written at the disk's speed, and writing needs no Open3D. Open3D is imported here only,
and only when a preview is rendered or a file read back: the live nodes never load it.
"""
import contextlib
import errno
import math
import os
import re
import signal
import sys

import numpy as np

from lidar_sweep.cloud import FIELDS, POINT_DTYPE, Cloud

CLOUD_SUFFIXES = (".ply", ".pcd")
CEILING_CUT = 0.1   # fraction of the height range a preview leaves out at the top
HEADER_LIMIT = 4096  # bytes: more than any header these writers make; a read-back looks no further
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class OutputError(Exception):
    """An output that cannot be written; the message names the file and the reason."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is so that it unwinds and cleans up as it does on Ctrl-C."""
    exit_status = 128 + signal.SIGTERM    # a KeyboardInterrupt's is 128 + SIGINT = 130


# Temporary files made and not yet committed or removed: what an interrupted program must clean up.
_PENDING = set()


def _open3d():
    try:
        import open3d
    except ImportError as error:  # pragma: no cover - depends on the machine
        # Ctrl-C while Open3D's native module initialises comes out as ImportError("initialization failed")
        # with the KeyboardInterrupt as its context: that is an interrupt, not a missing Open3D.
        cause = error
        while cause is not None:
            if isinstance(cause, KeyboardInterrupt):
                raise cause
            cause = cause.__cause__ or cause.__context__
        raise OutputError("rendering previews and reading cloud files back needs Open3D (pip install open3d): %s"
                          % error)
    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d


@contextlib.contextmanager
def _quiet_native_output():
    """Silence what the renderer's native code prints on stdout/stderr (engine banners) while it runs."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        os.dup2(null.fileno(), 2)
    try:
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)


def check_replaceable(path):
    """Refuse (OutputError) an output name that holds something other than a file: a folder, or a device, a
    pipe or a socket (an output is renamed into place, which would put a file where /dev/null was)."""
    if os.path.isdir(path):
        raise OutputError("%s: is a folder, not a file" % path)
    if os.path.exists(path) and not os.path.isfile(path):
        raise OutputError("%s: is not a regular file (a device, a pipe or a socket): not replaced" % path)


def check_output_path(path, suffixes):
    """Refuse early (before any work) an output whose suffix is unknown, that is a folder or another thing than
    a file (check_replaceable), or whose folder does not exist or is not writable. Returns the suffix."""
    if not path:
        raise OutputError("the output's file name is empty")
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in suffixes:
        raise OutputError("%s: the file name must end in %s" % (path, " or ".join(suffixes)))
    check_replaceable(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise OutputError("%s: folder %s does not exist" % (path, folder))
    if not os.access(folder, os.W_OK):
        raise OutputError("%s: folder %s is not writable" % (path, folder))
    return suffix


def same_file(a, b):
    """True when the paths name one file: after symbolic links and '..', or (both existing) one inode."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_distinct(inputs, outputs):
    """Refuse (OutputError) an output that is one of the inputs or another output. ``inputs`` and
    ``outputs`` are (what, path) pairs, ``what`` as the message should say it (e.g. "--bag-out")."""
    for index, (what, path) in enumerate(outputs):
        for other_what, other in inputs:
            if same_file(path, other):
                raise OutputError("%s: %s would overwrite the input %s" % (path, what, other_what))
        for other_what, other in outputs[:index]:
            if same_file(path, other):
                raise OutputError("%s: %s is also the %s output" % (path, what, other_what))


def numbered_files(stem_path, suffix):
    """{index: path} of the existing files STEM_NNN.suffix (3 or more digits), as per-sweep output names them."""
    folder = os.path.dirname(os.path.abspath(stem_path))
    pattern = re.compile(re.escape(os.path.basename(stem_path)) + r"_(\d{3,})" + re.escape(suffix) + "$")
    found = {}
    for name in os.listdir(folder):
        match = pattern.match(name)
        if match and os.path.isfile(os.path.join(folder, name)):
            found[int(match.group(1))] = os.path.join(os.path.dirname(stem_path), name)
    return found


@contextlib.contextmanager
def _naming(path):
    """OSError (ENOSPC, EIO, EROFS, ...) raised while writing ``path``'s temporary file -> OutputError that
    names ``path`` itself."""
    try:
        yield
    except OSError as error:
        reason = error.strerror or str(error)
        raise OutputError("%s: cannot write: %s" % (path, reason)) from error


class AtomicPath:
    """A temporary file beside ``path`` with the same suffix, made with the umask's mode. ``commit()`` checks
    and renames it into place; leaving the context (or ``discard()``) without committing removes it. So a
    reader never sees a half-written file, and a failure leaves nothing behind."""

    def __init__(self, path):
        self.path = path
        self.replaced = False      # set by commit: an existing file of that name was replaced
        folder = os.path.dirname(os.path.abspath(path))
        suffix = os.path.splitext(path)[1]
        with _naming(path):
            while True:
                temp = os.path.join(folder, ".%s.%s.part%s" % (os.path.basename(path), os.urandom(4).hex(), suffix))
                _PENDING.add(temp)    # before it exists: an interrupt just after the open still removes it
                try:
                    # 0o666 and the umask, as any program's new file (mkstemp's would be 0600 whatever the umask)
                    os.close(os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
                    break
                except FileExistsError:
                    _PENDING.discard(temp)
                except BaseException:
                    _PENDING.discard(temp)
                    raise
        self.temp = temp

    def write_bytes(self, *parts):
        """Write ``parts`` (bytes-like: headers, NumPy arrays) to the temporary file, one write each, flushed
        to disk (a full disk or an I/O error may only show there). Returns the number of bytes written."""
        with _naming(self.path):
            with open(self.temp, "wb") as stream:
                for part in parts:
                    stream.write(np.ascontiguousarray(part).view(np.uint8) if isinstance(part, np.ndarray) else part)
                stream.flush()
                os.fsync(stream.fileno())
                return stream.tell()

    def check_size(self, expected=None):
        """The temporary file exists and is ``expected`` bytes long (or, without ``expected``, not empty)."""
        with _naming(self.path):
            size = os.stat(self.temp).st_size
        wrong = size == 0 if expected is None else size != expected
        if wrong:
            raise OutputError("%s: cannot write: the file came out %d bytes long%s" % (
                self.path, size, ", not %d" % expected if expected is not None else ""))
        return size

    def commit(self):
        check_replaceable(self.path)       # again: it may have come since the output was first checked
        with _naming(self.path):
            self.replaced = os.path.lexists(self.path)
            os.replace(self.temp, self.path)
        _PENDING.discard(self.temp)
        self.temp = None
        return self

    def discard(self):
        if self.temp is not None:
            _remove(self.temp)
            self.temp = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.discard()
        return False


def _remove(temp):
    try:
        os.unlink(temp)
    except FileNotFoundError:
        pass
    except OSError:       # pragma: no cover - a folder made read-only meanwhile; nothing more can be done
        return
    _PENDING.discard(temp)


def remove_pending():
    """Remove every temporary file not yet committed (after an interrupt)."""
    for temp in list(_PENDING):
        _remove(temp)


@contextlib.contextmanager
def interrupt_on_signals():
    """While inside: SIGTERM raises Terminated (a KeyboardInterrupt) where the program is, so that SIGINT and
    SIGTERM unwind alike through every clean-up; a second signal during the clean-up is ignored. On the way
    out of an interrupt, every pending temporary file is removed. Outside the main thread: nothing."""
    def handler(signum, frame):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
    saved = {}
    try:
        for number in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(number) is not signal.SIG_IGN:   # what the caller ignores stays ignored
                saved[number] = signal.signal(number, handler)
    except ValueError:     # not the main thread
        pass
    try:
        yield
    except KeyboardInterrupt:
        remove_pending()
        raise
    finally:
        for number, previous in saved.items():
            signal.signal(number, previous)


# ---------------------------------------------------------------------------------------------- cloud files

def cloud_header(suffix, count, cloud=None, stamp=None, frame_id=None):
    """The header of a binary little-endian PLY or PCD file of ``count`` points of POINT_DTYPE; its comment
    names the stamp and frame of ``cloud`` (or those given)."""
    note = ""
    if cloud is not None:
        stamp, frame_id = cloud.stamp, cloud.frame_id
    if stamp is not None:
        frame = "".join(c if " " < c <= "~" else "_" for c in frame_id or "-")   # one ASCII word
        note = "stamp %.9f frame_id %s; t: seconds after the stamp" % (stamp, frame)
    if suffix == ".ply":
        lines = ["ply", "format binary_little_endian 1.0", "comment lidar_sweep %s" % note if note else None,
                 "element vertex %d" % count] + ["property float %s" % name for name in FIELDS] + ["end_header"]
    else:
        lines = ["# .PCD v0.7 - Point Cloud Data file format", "# lidar_sweep %s" % note if note else None,
                 "VERSION 0.7", "FIELDS " + " ".join(FIELDS), "SIZE" + " 4" * len(FIELDS),
                 "TYPE" + " F" * len(FIELDS), "COUNT" + " 1" * len(FIELDS), "WIDTH %d" % count, "HEIGHT 1",
                 "VIEWPOINT 0 0 0 1 0 0 0", "POINTS %d" % count, "DATA binary"]
    return ("\n".join(line for line in lines if line is not None) + "\n").encode("ascii")


def read_cloud_header(path):
    """(header length in bytes, point count, field names) of a binary PLY/PCD file of float32 fields, read from
    its header alone. Raises OutputError when it is not one."""
    suffix = os.path.splitext(path)[1].lower()
    with open(path, "rb") as stream:
        head = stream.read(HEADER_LIMIT)
    end = b"end_header\n" if suffix == ".ply" else b"DATA binary\n"
    at = head.find(end)
    if at < 0 or (at and head[at - 1:at] != b"\n"):
        raise OutputError("%s: no %s header" % (path, suffix[1:].upper()))
    length = at + len(end)
    lines = [line.split() for line in head[:at].decode("ascii", "replace").splitlines()]
    try:
        return (length,) + _header_fields(path, suffix, lines)
    except (ValueError, IndexError, KeyError):
        raise OutputError("%s: unreadable %s header" % (path, suffix[1:].upper()))


def _header_fields(path, suffix, lines):
    """(point count, field names) from a header's lines, split into words."""
    if suffix == ".ply":
        if not lines or lines[0] != ["ply"] or ["format", "binary_little_endian", "1.0"] not in lines:
            raise OutputError("%s: not a binary little-endian PLY file" % path)
        counts = [int(line[2]) for line in lines if line[:2] == ["element", "vertex"]]
        fields = tuple(line[2] for line in lines if line[:2] == ["property", "float"])
        odd = [line for line in lines if line and line[0] == "property" and line[1] != "float"]
    else:
        table = {line[0]: line[1:] for line in lines if line and not line[0].startswith("#")}
        counts = [int(table["POINTS"][0])] if "POINTS" in table else []
        fields = tuple(table.get("FIELDS", ()))
        odd = [kind for kind in table.get("TYPE", ()) if kind != "F"] + [
            size for size in table.get("SIZE", ()) if size != "4"] + [
            n for n in table.get("COUNT", ()) if n != "1"]
    if len(counts) != 1 or odd:
        raise OutputError("%s: unexpected header (point count or field types)" % path)
    return counts[0], fields


def _check_cloud_file(out, count):
    """The cheap read-back: the header as written, and its point count against the file's length."""
    size = out.check_size()
    with _naming(out.path):
        length, written, fields = read_cloud_header(out.temp)
    expected = length + written * POINT_DTYPE.itemsize
    if written != count or fields != FIELDS or size != expected:
        raise OutputError("%s: cannot write: the file read back holds %d bytes for %d points (%s), not %d points "
                          "of %s" % (out.path, size, written, " ".join(fields), count, " ".join(FIELDS)))


def stage_cloud(path, cloud):
    """Write ``cloud`` to a temporary file beside ``path`` as a binary little-endian PLY or PCD (by suffix)
    with float32 fields x, y, z, intensity, t (DESIGN.md, Clouds), check it and return the AtomicPath, for
    the caller to commit (or discard). Raises OutputError naming ``path``."""
    suffix = check_output_path(path, CLOUD_SUFFIXES)
    records = cloud.structured()
    out = AtomicPath(path)
    try:
        out.write_bytes(cloud_header(suffix, records.size, cloud), records)
        _check_cloud_file(out, records.size)
    except BaseException:
        out.discard()
        raise
    return out


class CloudStream:
    """A merged cloud written as its parts come, so memory stays that of one part however long the recording.

    The points go straight into the file (its temporary name) in its own layout (POINT_DTYPE), after room for
    the header, t counted from the first part's earliest point; ``stage()`` writes the header into that room,
    checks the file like stage_cloud and returns the AtomicPath to commit. Nothing is copied as long as the
    header's length does not change (it grows by a digit when the point count does: the points written are
    then moved up) and no later part has an earlier point (bag_to_cloud's passes come in time order). For a
    part that does, each point's float64 time is spooled beside the file, and ``stage()`` writes t again
    from those against the true stamp: the file is the same whatever the order. The spool is a pending
    temporary file too: removed on every way out."""

    BLOCK = 1 << 18              # points rewritten at a time when the stamp moved (7 MiB of buffers)
    MOVE = 1 << 24               # bytes moved at a time when the header grows

    def __init__(self, path):
        self.path = path
        self.suffix = check_output_path(path, CLOUD_SUFFIXES)
        self.count = 0
        self.stamp = math.inf
        self.frame_id = None
        self._first_stamp = None     # t in the file counts from this
        self._body = 0               # where the points start: the room left for the header
        self._out = AtomicPath(path)
        self._times = AtomicPath(path + ".times")
        with _naming(self.path):
            self._file = open(self._out.temp, "w+b")
            self._time_stream = open(self._times.temp, "wb")

    def _header(self, count):
        return cloud_header(self.suffix, count, stamp=self.stamp if count else 0.0,
                            frame_id=self.frame_id or "sweep_base")

    def add(self, cloud):
        if not cloud.size:
            return
        earliest = float(cloud.times.min())
        if self._first_stamp is None:
            self._first_stamp = earliest
        records = np.empty(cloud.size, dtype=POINT_DTYPE)
        columns = records.view(np.float32).reshape(-1, len(FIELDS))
        for axis in range(3):      # column by column: faster than one strided copy of the N×3 block
            columns[:, axis] = cloud.points[:, axis]
        columns[:, 3] = cloud.intensity
        columns[:, 4] = cloud.times - self._first_stamp
        self.stamp = min(self.stamp, earliest)
        self.frame_id = self.frame_id or cloud.frame_id
        with _naming(self.path):
            self._move_body(len(self._header(self.count + cloud.size)))
            _write_at(self._file, records, self._body + self.count * POINT_DTYPE.itemsize)
            self._time_stream.write(np.ascontiguousarray(cloud.times, dtype="<f8").view(np.uint8))
        self.count += cloud.size

    def _move_body(self, start):
        """Move the points written so far to begin at ``start`` (the header's length changed)."""
        if start == self._body:
            return
        length = self.count * POINT_DTYPE.itemsize
        # Blocks from the end when moving up, from the start when moving down: no byte is overwritten unread.
        offsets = range(0, length, self.MOVE)
        for offset in (reversed(offsets) if start > self._body else offsets):
            block = _read_at(self._file, min(self.MOVE, length - offset), self._body + offset)
            _write_at(self._file, block, start + offset)
        self._body = start

    def stage(self):
        """The finished file, checked, as an AtomicPath for the caller to commit."""
        out = self._out
        try:
            with _naming(self.path):
                self._time_stream.close()
                header = self._header(self.count)
                self._move_body(len(header))
                if self.count and self.stamp != self._first_stamp:
                    self._restamp()
                _write_at(self._file, header, 0)
                self._file.flush()
                os.fsync(self._file.fileno())
                self._file.close()
            _check_cloud_file(out, self.count)
        except BaseException:
            self.discard()
            raise
        self._times.discard()
        return out

    def _restamp(self):
        """t of every point counted again from the stamp, from the spooled times (a part came out of order)."""
        with open(self._times.temp, "rb") as times:
            for first in range(0, self.count, self.BLOCK):
                size = min(self.BLOCK, self.count - first)
                offset = self._body + first * POINT_DTYPE.itemsize
                data = _read_at(self._file, size * POINT_DTYPE.itemsize, offset)
                block_times = np.fromfile(times, dtype="<f8", count=size)
                if len(data) != size * POINT_DTYPE.itemsize or block_times.size != size:
                    raise OSError(errno.EIO, "the points written came back short")
                records = np.frombuffer(data, dtype=POINT_DTYPE).copy()
                records["t"] = block_times - self.stamp
                _write_at(self._file, records, offset)

    def discard(self):
        for opened in (self._file, self._time_stream):
            if not opened.closed:
                opened.close()
        self._out.discard()
        self._times.discard()


def _write_at(stream, data, offset):
    """Write ``data`` (bytes, a NumPy array) into the open file ``stream`` at ``offset``."""
    if stream.tell() != offset:
        stream.seek(offset)
    stream.write(np.ascontiguousarray(data).view(np.uint8) if isinstance(data, np.ndarray) else data)


def _read_at(stream, size, offset):
    stream.seek(offset)
    data = stream.read(size)
    if len(data) != size:
        raise OSError(errno.EIO, "the points written came back short")
    return data


def write_cloud(path, cloud):
    """Write ``cloud`` to ``path`` whole or not at all (see stage_cloud). Returns the committed AtomicPath
    (``.replaced``: whether an existing file was replaced)."""
    return stage_cloud(path, cloud).commit()


def stage_text(path, text):
    """Write ``text`` (UTF-8) to a temporary file beside ``path``, check its size, return the AtomicPath."""
    data = text.encode("utf-8")
    out = AtomicPath(path)
    try:
        out.write_bytes(data)
        out.check_size(len(data))
    except BaseException:
        out.discard()
        raise
    return out


def check_png(out):
    """A PNG written by another library: not empty, PNG signature first, IEND chunk last."""
    out.check_size()
    with _naming(out.path):
        with open(out.temp, "rb") as stream:
            head = stream.read(len(PNG_SIGNATURE))
            stream.seek(-12, os.SEEK_END)
            tail = stream.read()
    if head != PNG_SIGNATURE or tail[4:8] != b"IEND":
        raise OutputError("%s: cannot write: the picture came out incomplete" % out.path)


def read_cloud(path, stamp=0.0):
    """Read a PLY/PCD file back into a Cloud (times = stamp + t) through Open3D, the reference reader."""
    o3d = _open3d()
    tensor_cloud = o3d.t.io.read_point_cloud(path)
    fields = tensor_cloud.point
    if "positions" not in fields:
        if os.path.isfile(path) and read_cloud_header(path)[1] == 0:
            return Cloud(np.zeros((0, 3)), np.zeros(0, np.float32), np.zeros(0))
        raise OutputError("%s: no points could be read" % path)
    points = fields["positions"].numpy().astype(np.float64)
    count = len(points)
    intensity = fields["intensity"].numpy().reshape(-1) if "intensity" in fields else np.zeros(count, np.float32)
    t = fields["t"].numpy().reshape(-1).astype(np.float64) if "t" in fields else np.zeros(count)
    return Cloud(points, intensity.astype(np.float32), stamp + t)


# ------------------------------------------------------------------------------------------------ previews

def height_colours(z):
    """RGB in [0, 1] for heights: a blue–green–yellow–red ramp over the 2nd to 98th percentile."""
    z = np.asarray(z, dtype=np.float64)
    if z.size == 0:
        return np.zeros((0, 3))
    low, high = np.percentile(z, [2, 98])
    u = np.clip((z - low) / max(high - low, 1e-9), 0.0, 1.0)
    stops = np.array([[0.15, 0.25, 0.85], [0.1, 0.75, 0.75], [0.3, 0.85, 0.2], [0.95, 0.85, 0.1],
                      [0.9, 0.15, 0.1]])
    position = u * (len(stops) - 1)
    index = np.minimum(position.astype(int), len(stops) - 2)
    weight = (position - index)[:, None]
    return stops[index] * (1 - weight) + stops[index + 1] * weight


def stage_preview(path, cloud, width=1280, height=960, max_points=400000):
    """Render ``cloud`` coloured by height to a PNG beside ``path``, headless (Open3D's offscreen renderer),
    seen from above and behind the rig, looking at the cloud's centre, without the top CEILING_CUT of its
    height range; check it and return the AtomicPath to commit. Raises OutputError."""
    check_output_path(path, (".png",))
    if cloud.size == 0:
        raise OutputError("%s: the cloud is empty, there is nothing to draw" % path)
    o3d = _open3d()
    points = cloud.points
    # A "dollhouse" view from above: the top of the height range is left out, so that a room's ceiling
    # does not hide what is in it.
    z_low, z_high = np.percentile(points[:, 2], [1, 99.5])
    points = points[points[:, 2] <= z_high - CEILING_CUT * (z_high - z_low)]
    if len(points) > max_points:   # a preview needs no more; keeps rendering time bounded
        points = points[np.linspace(0, len(points) - 1, max_points).astype(np.int64)]
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    legacy.colors = o3d.utility.Vector3dVector(height_colours(points[:, 2]))
    try:
        with _quiet_native_output():
            renderer = o3d.visualization.rendering.OffscreenRenderer(width, height)
    except Exception as error:  # Open3D raises plain RuntimeErrors when no EGL/Vulkan device is usable
        raise OutputError("%s: no offscreen renderer is available here: %s" % (path, error))
    material = o3d.visualization.rendering.MaterialRecord()
    material.shader = "defaultUnlit"
    material.point_size = 2.0
    renderer.scene.set_background([1.0, 1.0, 1.0, 1.0])
    renderer.scene.view.set_post_processing(False)
    renderer.scene.add_geometry("cloud", legacy, material)
    low, high = np.percentile(points, [1, 99], axis=0)
    centre = 0.5 * (low + high)
    extent = float(np.linalg.norm(high - low))
    yaw, elevation = math.radians(-150.0), math.radians(40.0)
    eye = centre + 1.0 * extent * np.array([math.cos(elevation) * math.cos(yaw),
                                            math.cos(elevation) * math.sin(yaw), math.sin(elevation)])
    renderer.setup_camera(50.0, centre, eye, [0.0, 0.0, 1.0])
    with _quiet_native_output():
        image = renderer.render_to_image()
    out = AtomicPath(path)
    try:
        # Open3D's writer may report success after a failed write: the check below is what decides.
        if not o3d.io.write_image(out.temp, image):
            raise OutputError("%s: cannot write: Open3D could not write the picture" % path)
        with _naming(path):
            with open(out.temp, "rb+") as stream:
                os.fsync(stream.fileno())
        check_png(out)
    except BaseException:
        out.discard()
        raise
    return out


def render_preview(path, cloud, width=1280, height=960, max_points=400000):
    """Render and write the preview picture of ``cloud`` to ``path`` (see stage_preview)."""
    return stage_preview(path, cloud, width, height, max_points).commit()
