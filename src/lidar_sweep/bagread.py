"""A fast, ROS-free reader of rosbag v2 files for the topics this package converts.

Why not rosbag's Python API: iterating its messages costs tens of microseconds each even with raw=True,
more than everything else bag_to_cloud does with a scan. This reader walks a bag's chunks in file order,
decompresses each once, and decodes LaserScans and servo angles straight into NumPy arrays, one chunk at a
time, so memory stays bounded by a chunk. Tests check it against rosbag on the same files.

Format: http://wiki.ros.org/Bags/Format/2.0 (records of a length-prefixed header of name=value fields and a
length-prefixed data block; messages live in chunks, optionally bz2 or lz4 compressed; the index section at
the end lists connections and chunks).
"""
import bz2
import os
import struct
from typing import NamedTuple

import numpy as np

from lidar_sweep.timing import ScanBatch, empty_batch

MAGIC = b"#ROSBAG V2.0\n"
OP_MESSAGE, OP_BAG_HEADER, OP_INDEX, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 0x02, 0x03, 0x04, 0x05, 0x06, 0x07

LASER_SCAN = ("sensor_msgs/LaserScan", "90c7ef2dc6895d81024acba2ac42f369")
# Angle message types this package reads, with their md5sums and whether they carry a header stamp.
ANGLE_TYPES = {
    "lidar_sweep/ServoAngle": ("585a45d22eb0f9ad2f26cc1bd254f5a4", True),
    "std_msgs/UInt16": ("1df79edf208b629fe6b81923a544552d", False),
    "std_msgs/Float32": ("73fcbf46b49191e672908e50842a83d4", False),
    "std_msgs/Float64": ("fdb28210bfa9d7c91146260178d9a584", False),
}
# /tf and /tf_static: tf2_msgs/TFMessage (and ROS 1's older tf/tfMessage, the same definition).
TF_TYPES = ("tf2_msgs/TFMessage", "tf/tfMessage")
TF_TOPICS = ("/tf", "/tf_static")
_UNSTAMPED_FORMAT = {"std_msgs/UInt16": "<H", "std_msgs/Float32": "<f", "std_msgs/Float64": "<d"}

_U32 = struct.Struct("<I")
_TIME = struct.Struct("<II")
_HEADER_START = struct.Struct("<4I")       # seq, stamp.secs, stamp.nsecs, len(frame_id)
_SCAN_FIELDS = struct.Struct("<7fI")       # angle_min … range_max, len(ranges)


# Reasons a LaserScan cannot be used at all.
NO_BEAMS = "no beams"
LENGTH_MISMATCH = "ranges and intensities of different lengths"
MALFORMED = "malformed message"


class BagError(Exception):
    """A file that cannot be read as a bag of the expected topics; the message says why."""


class Connection(NamedTuple):
    id: int
    topic: str
    type: str
    md5sum: str


class ScanChunk(NamedTuple):
    """The LaserScans of one bag chunk: the decoded batch and the reasons for those that were dropped."""
    batch: ScanBatch
    receive_times: np.ndarray
    dropped: dict


def _fields(header):
    """The name=value fields of a record header (bytes values)."""
    fields = {}
    offset, end = 0, len(header)
    while offset + 4 <= end:
        (length,) = _U32.unpack_from(header, offset)
        offset += 4
        if length > end - offset:
            raise BagError("corrupt record header")
        name, sep, value = bytes(header[offset:offset + length]).partition(b"=")
        if not sep:
            raise BagError("corrupt record header field")
        fields[str(name, "latin-1")] = value
        offset += length
    return fields


def _records(buffer, start=0, end=None):
    """(header fields, data memoryview) of each record in buffer[start:end]."""
    view = memoryview(buffer)
    end = len(buffer) if end is None else end
    offset = start
    while offset < end:
        if offset + 4 > end:
            raise BagError("truncated record at byte %d" % offset)
        (header_length,) = _U32.unpack_from(view, offset)
        offset += 4
        if header_length > end - offset - 4:
            raise BagError("truncated record at byte %d" % offset)
        header = view[offset:offset + header_length]
        offset += header_length
        (data_length,) = _U32.unpack_from(view, offset)
        offset += 4
        if data_length > end - offset:
            raise BagError("truncated record data at byte %d" % offset)
        yield header, view[offset:offset + data_length]
        offset += data_length


def _decompress(compression, data, size):
    if compression == b"none":
        return data
    if compression == b"bz2":
        return bz2.decompress(data)
    if compression == b"lz4":
        try:
            import roslz4
        except ImportError:
            raise BagError("the bag is lz4-compressed and roslz4 is not installed (Debian: python3-roslz4)")
        return roslz4.decompress(bytes(data))
    raise BagError("unknown chunk compression %r" % str(compression, "latin-1"))


class BagReader:
    """Open a rosbag v2 file and read the index. Raises BagError with a clear reason (not a bag, truncated,
    unindexed, corrupt)."""

    def __init__(self, path):
        self.path = path
        try:
            self._file = open(path, "rb")
        except OSError as error:
            raise BagError("%s: cannot open: %s" % (path, error.strerror or error))
        try:
            self._read_index()
        except BagError as error:
            self._file.close()
            raise BagError("%s: %s" % (path, error))
        except (struct.error, ValueError, OSError) as error:
            self._file.close()
            raise BagError("%s: corrupt bag (%s)" % (path, error))

    def close(self):
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def _read_index(self):
        size = os.fstat(self._file.fileno()).st_size
        self.size = size
        magic = self._file.read(len(MAGIC))
        if magic != MAGIC:
            if magic.startswith(b"#ROSBAG V"):
                raise BagError("unsupported bag version %r (only rosbag v2.0 is read)" % str(magic.strip(), "latin-1"))
            raise BagError("not a rosbag file (it does not start with %r)" % str(MAGIC.strip(), "latin-1"))
        head = self._file.read(4096 + 8)
        header, _ = next(_records(head, 0, len(head)), (None, None))
        if header is None:
            raise BagError("truncated bag header")
        fields = _fields(header)
        if fields.get("op") != bytes([OP_BAG_HEADER]):
            raise BagError("corrupt bag header")
        index_pos = struct.unpack("<Q", fields["index_pos"])[0]
        if index_pos == 0:
            raise BagError("the bag is unindexed (its recording did not close cleanly); "
                           "repair it with 'rosbag reindex'")
        if index_pos > size:
            raise BagError("the bag is truncated (%d bytes; its index should start at byte %d); "
                           "repair what is left with 'rosbag reindex'" % (size, index_pos))
        self._file.seek(index_pos)
        tail = self._file.read()
        self.connections = {}
        self.chunks = []    # (position, start time, end time)
        for header, data in _records(tail):
            fields = _fields(header)
            op = fields.get("op", b"\0")[0]
            if op == OP_CONNECTION:
                conn = _U32.unpack(fields["conn"])[0]
                info = _fields(data)
                self.connections[conn] = Connection(conn, str(fields["topic"], "utf-8"), str(info["type"], "utf-8"),
                                                    str(info["md5sum"], "utf-8"))
            elif op == OP_CHUNK_INFO:
                position = struct.unpack("<Q", fields["chunk_pos"])[0]
                start, end = (_TIME.unpack(fields[k]) for k in ("start_time", "end_time"))
                self.chunks.append((position, start[0] + 1e-9 * start[1], end[0] + 1e-9 * end[1]))
        if any(c[0] >= index_pos for c in self.chunks):
            raise BagError("corrupt index (a chunk lies past the index)")

    def time_ordered(self, slack):
        """True when, in file order, no chunk starts more than ``slack`` seconds before an earlier chunk
        ended: a recording made by one recorder. Then it can be processed as a stream."""
        latest_end = -float("inf")
        for _, start, end in sorted(self.chunks):
            if start < latest_end - slack:
                return False
            latest_end = max(latest_end, end)
        return True

    def topics(self):
        """{topic: type} of every connection."""
        return {c.topic: c.type for c in self.connections.values()}

    def time_span(self):
        """(start, end) receive time of the bag's messages, (0, 0) when it has none."""
        if not self.chunks:
            return 0.0, 0.0
        return min(c[1] for c in self.chunks), max(c[2] for c in self.chunks)

    def connections_on(self, topic):
        return [c for c in self.connections.values() if c.topic == topic]

    def chunk_messages(self, connection_ids):
        """For each chunk, in order of its first message's time (so a bag whose topics were written one
        after the other still comes out roughly in time order): ({connection id: [(receive time, data), …]}
        of the wanted connections, the number of chunks read so far)."""
        wanted = set(connection_ids)
        for done, (position, _, _) in enumerate(sorted(self.chunks, key=lambda c: (c[1], c[0])), 1):
            try:
                raw = self._read_chunk(position)
                messages = _chunk_messages(raw, wanted)
            except (BagError, struct.error, KeyError, OSError, ValueError, EOFError) as error:
                raise BagError("%s: corrupt chunk at byte %d (%s)" % (self.path, position, error))
            yield messages, done

    def _read_chunk(self, position):
        """The decompressed records of the chunk at ``position``."""
        self._file.seek(position)
        prefix = self._file.read(4)
        if len(prefix) < 4:
            raise BagError("chunk past the end of the file")
        (header_length,) = _U32.unpack(prefix)
        fields = _fields(self._file.read(header_length))
        if fields.get("op", b"\0")[0] != OP_CHUNK:
            raise BagError("no chunk record where the index puts one")
        (data_length,) = _U32.unpack(self._file.read(4))
        data = self._file.read(data_length)
        if len(data) < data_length:
            raise BagError("chunk cut short")
        raw = _decompress(fields["compression"], data, _U32.unpack(fields["size"])[0])
        if len(raw) != _U32.unpack(fields["size"])[0]:
            raise BagError("chunk decompresses to %d bytes, not the %d its header says"
                           % (len(raw), _U32.unpack(fields["size"])[0]))
        return bytes(raw)


# A message record's header as rosbag writes it: op, conn, time in this order; one unpack reads it all.
_MESSAGE_HEADER = struct.Struct("<I I3sB I5sI I5sII I")
_MESSAGE_HEADER_LENGTH = 38
_MESSAGE_PREFIX = (b"op=", 2, b"conn=", b"time=")


def _chunk_messages(raw, wanted):
    """{connection: [(receive time, data bytes), …]} of the message records in a decompressed chunk.

    The hot loop of reading a bag. A record laid out as rosbag writes message records is read with one
    unpack; any other record has its header fields parsed one by one.
    """
    messages = {conn: [] for conn in wanted}
    unpack_u32 = _U32.unpack_from
    unpack_message = _MESSAGE_HEADER.unpack_from
    offset, end = 0, len(raw)
    while offset < end:
        (header_length,) = unpack_u32(raw, offset)
        if header_length == _MESSAGE_HEADER_LENGTH and offset + 46 <= end:
            (_, _, op_name, op, _, conn_name, conn, _, time_name, secs, nsecs,
             data_length) = unpack_message(raw, offset)
            if (op_name, op, conn_name, time_name) == _MESSAGE_PREFIX:
                data_start = offset + 46
                data_end = data_start + data_length
                if data_end > end:
                    raise BagError("record overruns its chunk")
                if conn in wanted:
                    messages[conn].append((secs + 1e-9 * nsecs, raw[data_start:data_end]))
                offset = data_end
                continue
        header_end = offset + 4 + header_length
        (data_length,) = unpack_u32(raw, header_end)
        data_start = header_end + 4
        data_end = data_start + data_length
        if data_end > end:
            raise BagError("record overruns its chunk")
        fields = _fields(raw[offset + 4:header_end])
        if fields.get("op", b"\0")[0] == OP_MESSAGE:
            (conn,) = _U32.unpack(fields["conn"])
            if conn in wanted:
                if "time" not in fields:
                    raise BagError("message record without a time")
                secs, nsecs = _TIME.unpack(fields["time"])
                messages[conn].append((secs + 1e-9 * nsecs, raw[data_start:data_end]))
        offset = data_end
    return messages


class SweepChunk(NamedTuple):
    """One bag chunk of a sweep recording, decoded: angle sample times and angles in radians, angle
    messages that did not decode, the scans (ScanChunk)."""
    angle_times: np.ndarray
    angles: np.ndarray
    skipped_angles: int
    scans: ScanChunk
    chunks_done: int


class SweepRecording:
    """A bag opened as a sweep recording: its scan and angle topics found and checked (type and definition),
    the angle units settled (``angle_units`` None: rad for ServoAngle, deg for the unstamped types), and
    ``chunks()`` decoding it chunk by chunk. Raises BagError naming what is wrong."""

    def __init__(self, path, scan_topic="/scan", angle_topic="/servo/angle", angle_units=None):
        self.reader = BagReader(path)
        try:
            self._check_topics(path, scan_topic, angle_topic)
        except BagError:
            self.reader.close()
            raise
        self.units = angle_units or ("rad" if ANGLE_TYPES[self.angle_type][1] else "deg")
        self._to_radians = np.pi / 180.0 if self.units == "deg" else 1.0

    def _check_topics(self, path, scan_topic, angle_topic):
        reader = self.reader
        listing = ", ".join("%s (%s)" % item for item in sorted(reader.topics().items())) or "none"
        scans = reader.connections_on(scan_topic)
        if not scans:
            raise BagError("%s: no topic %s in the bag (its topics: %s); name the scan topic with "
                           "--scan-topic" % (path, scan_topic, listing))
        for conn in scans:
            if (conn.type, conn.md5sum) != LASER_SCAN:
                raise BagError("%s: topic %s has type %s, not sensor_msgs/LaserScan" % (path, scan_topic,
                                                                                      conn.type))
        angles = reader.connections_on(angle_topic)
        if not angles:
            raise BagError("%s: no topic %s in the bag (its topics: %s); name the angle topic with "
                           "--angle-topic" % (path, angle_topic, listing))
        types = {c.type for c in angles}
        if len(types) > 1:
            raise BagError("%s: topic %s carries several types (%s)" % (path, angle_topic,
                                                                       ", ".join(sorted(types))))
        angle_type = types.pop()
        if angle_type not in ANGLE_TYPES:
            raise BagError("%s: angle topic %s has type %s; expected one of %s" % (
                path, angle_topic, angle_type, ", ".join(sorted(ANGLE_TYPES))))
        for conn in angles:
            if conn.md5sum != ANGLE_TYPES[angle_type][0]:
                raise BagError("%s: topic %s has a %s of another definition (md5 %s)"
                               % (path, angle_topic, angle_type, conn.md5sum))
        self.scan_ids = [c.id for c in scans]
        self.angle_ids = [c.id for c in angles]
        self.angle_type = angle_type

    @property
    def size(self):
        return len(self.reader.chunks)

    def chunks(self):
        """SweepChunk of each chunk (see BagReader.chunk_messages for the order)."""
        for messages, done in self.reader.chunk_messages(self.scan_ids + self.angle_ids):
            times, angles, skipped = [], [], 0
            for conn in self.angle_ids:
                t, values, bad = decode_angles(messages[conn], self.angle_type)
                times.append(t)
                angles.append(values * self._to_radians)
                skipped += bad
            scans = [decode_scans(messages[conn]) for conn in self.scan_ids]
            dropped = {}
            for chunk in scans:
                for reason, count in chunk.dropped.items():
                    dropped[reason] = dropped.get(reason, 0) + count
            merged = ScanChunk(ScanBatch.concatenate([c.batch for c in scans]),
                               np.concatenate([c.receive_times for c in scans]), dropped)
            yield SweepChunk(np.concatenate(times), np.concatenate(angles), skipped, merged, done)

    def time_ordered(self, slack):
        return self.reader.time_ordered(slack)

    def close(self):
        self.reader.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def decode_scans(messages):
    """Decode (receive time, LaserScan bytes) pairs into a ScanChunk. Scans with no beams, with ranges and
    intensities of different lengths, or that do not decode are dropped and counted by reason."""
    dropped = {}
    stamps, counts, rows, ranges, intensities, receive = [], [], [], [], [], []
    for received, data in messages:
        try:
            _, secs, nsecs, frame_length = _HEADER_START.unpack_from(data, 0)
            offset = 16 + frame_length
            fields = _SCAN_FIELDS.unpack_from(data, offset)
            count = fields[7]
            offset += _SCAN_FIELDS.size
            scan_ranges = np.frombuffer(data, "<f4", count, offset)
            offset += 4 * count
            (intensity_count,) = _U32.unpack_from(data, offset)
            scan_intensities = np.frombuffer(data, "<f4", intensity_count, offset + 4)
        except (struct.error, ValueError):
            dropped[MALFORMED] = dropped.get(MALFORMED, 0) + 1
            continue
        if count == 0:
            dropped[NO_BEAMS] = dropped.get(NO_BEAMS, 0) + 1
            continue
        if intensity_count not in (0, count):
            dropped[LENGTH_MISMATCH] = dropped.get(LENGTH_MISMATCH, 0) + 1
            continue
        stamps.append(secs + 1e-9 * nsecs)
        counts.append(count)
        rows.append((fields[0], fields[2], fields[3], fields[4]))
        ranges.append(scan_ranges)
        intensities.append(scan_intensities if intensity_count else np.zeros(count, dtype="<f4"))
        receive.append(received)
    if not stamps:
        return ScanChunk(empty_batch(), np.zeros(0), dropped)
    table = np.array(rows, dtype=np.float64)
    batch = ScanBatch(np.array(stamps), np.array(counts, dtype=np.int64), table[:, 0], table[:, 1],
                      table[:, 2], table[:, 3], np.concatenate(ranges), np.concatenate(intensities))
    return ScanChunk(batch, np.array(receive), dropped)


_TRANSFORM = struct.Struct("<7d")      # translation x, y, z; rotation x, y, z, w


def decode_transforms(messages):
    """{(parent, child): (times, translations N×3, quaternions N×4)} of (receive time, TFMessage bytes)
    pairs, stamped by each transform's header. Raises BagError on a message that does not decode."""
    samples = {}
    for _, data in messages:
        try:
            (count,) = _U32.unpack_from(data, 0)
            offset = 4
            for _ in range(count):
                _, secs, nsecs, length = _HEADER_START.unpack_from(data, offset)
                offset += 16
                parent = str(data[offset:offset + length], "utf-8")
                offset += length
                (length,) = _U32.unpack_from(data, offset)
                child = str(data[offset + 4:offset + 4 + length], "utf-8")
                offset += 4 + length
                values = _TRANSFORM.unpack_from(data, offset)
                offset += _TRANSFORM.size
                entry = samples.setdefault((parent.lstrip("/"), child.lstrip("/")), ([], []))
                entry[0].append(secs + 1e-9 * nsecs)
                entry[1].append(values)
        except (struct.error, UnicodeDecodeError) as error:
            raise BagError("a TF message does not decode (%s)" % error)
    out = {}
    for link, (times, values) in samples.items():
        values = np.array(values, dtype=np.float64).reshape(-1, 7)
        out[link] = (np.array(times), values[:, :3], values[:, 3:])
    return out


def read_transforms(path, topics=TF_TOPICS):
    """A poses.TransformStore of every transform on ``topics`` of the bag at ``path`` (/tf moving, /tf_static
    static). A recording without them gives an empty store. Raises BagError."""
    from lidar_sweep.poses import TransformStore
    store = TransformStore()
    with BagReader(path) as reader:
        connections = [c for c in reader.connections.values() if c.topic in topics]
        for conn in connections:
            if conn.type not in TF_TYPES:
                raise BagError("%s: topic %s has type %s, not tf2_msgs/TFMessage" % (path, conn.topic, conn.type))
        if not connections:
            return store
        static = {c.id for c in connections if c.topic == "/tf_static"}
        for messages, _ in reader.chunk_messages([c.id for c in connections]):
            for conn, pairs in messages.items():
                if not pairs:
                    continue
                try:
                    links = decode_transforms(pairs)
                except BagError as error:
                    raise BagError("%s: %s" % (path, error))
                for (parent, child), (times, translations, rotations) in links.items():
                    store.add(parent, child, times, translations, rotations, static=conn in static)
    return store


def decode_angles(messages, type_name):
    """Decode (receive time, bytes) pairs of an angle type into (times, raw values) float64 arrays: the
    header stamp for ServoAngle, the receive time for the unstamped std_msgs types. Undecodable ones are
    skipped; returns (times, values, skipped)."""
    times, values = [], []
    skipped = 0
    stamped = ANGLE_TYPES[type_name][1]
    if stamped and messages and len({len(data) for _, data in messages}) == 1:
        # One frame_id throughout (the usual case): all messages decode as one NumPy record array.
        size = len(messages[0][1])
        frame_length = size - 20
        if frame_length >= 0 and all(_U32.unpack_from(data, 12)[0] == frame_length for _, data in messages):
            fields = [("seq", "<u4"), ("secs", "<u4"), ("nsecs", "<u4"), ("length", "<u4")]
            fields += [("frame", "V%d" % frame_length)] if frame_length else []
            rows = np.frombuffer(b"".join(data for _, data in messages), dtype=np.dtype(
                fields + [("angle", "<f4")]))
            return (rows["secs"] + 1e-9 * rows["nsecs"].astype(np.float64), rows["angle"].astype(np.float64),
                    0)
    if stamped:
        for _, data in messages:
            try:
                _, secs, nsecs, frame_length = _HEADER_START.unpack_from(data, 0)
                values.append(struct.unpack_from("<f", data, 16 + frame_length)[0])
            except struct.error:
                skipped += 1
                continue
            times.append(secs + 1e-9 * nsecs)
    else:
        value_format = struct.Struct(_UNSTAMPED_FORMAT[type_name])
        for received, data in messages:
            try:
                values.append(value_format.unpack_from(data, 0)[0])
            except struct.error:
                skipped += 1
                continue
            times.append(received)
    return np.array(times, dtype=np.float64), np.array(values, dtype=np.float64), skipped
