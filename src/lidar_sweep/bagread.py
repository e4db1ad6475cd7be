"""A fast, ROS-free reader of rosbag v2 files for the topics this package converts.

Why not rosbag's Python API: iterating its messages costs tens of microseconds each even with raw=True,
more than everything else bag_to_cloud does with a scan. This reader walks a bag's chunks in file order,
decompresses each once, and decodes LaserScans and servo angles straight into NumPy arrays, one chunk at a
time, so memory stays bounded by a chunk. Tests check it against rosbag on the same files.

SweepRecording is the one reader of sweep recordings for the tools: a rosbag v2 file through BagReader, or a
rosbag2 folder through lidar_sweep.rosbags_io; LaserScans and angles of the known types through the fast
decoders here, any other type (a JointState, a custom message carrying the scan or the angle) through rosbags
from the recording's own message definitions (lidar_sweep.msgpath picks the field).

Format: http://wiki.ros.org/Bags/Format/2.0 (records of a length-prefixed header of name=value fields and a
length-prefixed data block; messages live in chunks, optionally bz2 or lz4 compressed; the index section at
the end lists connections and chunks).
"""
import bz2
import os
import struct
from typing import NamedTuple

import numpy as np

from lidar_sweep import clocks, msgpath, plausibility, timing
from lidar_sweep.plausibility import LENGTH_MISMATCH, NO_BEAMS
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


# Reasons a LaserScan cannot be used at all (the reader's own; the others are lidar_sweep.plausibility's).
MALFORMED = "malformed message"


class BagError(Exception):
    """A file that cannot be read as a bag of the expected topics; the message says why."""


class Connection(NamedTuple):
    id: int
    topic: str
    type: str
    md5sum: str
    definition: str = ""          # the message definition the recorder stored (ROS 1: in the connection)
    definition_format: str = "msg"


class ScanChunk(NamedTuple):
    """The LaserScans of one bag chunk: the decoded batch, the reasons for those that were dropped and the
    header frame_ids the scans named ({frame: scans}: one laser's scans name one)."""
    batch: ScanBatch
    receive_times: np.ndarray
    dropped: dict
    frames: dict


def _frame_text(frame):
    """A frame_id's bytes as text for a summary (not a frame name that must be valid: shown as sent)."""
    return str(frame, "utf-8", "replace")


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


def _decompress(compression, data):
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

    format = "ros1"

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
            if magic.startswith((b"\x89MCAP", b"SQLite format")):
                # What an interrupted `ros2 bag record` leaves: the storage file, no metadata.yaml.
                raise BagError("a rosbag2 storage file (%s) without the metadata.yaml of its folder beside it: give "
                               "the recording's folder (`ros2 bag reindex FOLDER` writes a missing metadata.yaml)"
                               % ("mcap" if magic.startswith(b"\x89MCAP") else "sqlite3"))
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
        self.chunk_counts = {}   # position -> {connection: messages in the chunk}, from its chunk info
        for header, data in _records(tail):
            fields = _fields(header)
            op = fields.get("op", b"\0")[0]
            if op == OP_CONNECTION:
                conn = _U32.unpack(fields["conn"])[0]
                info = _fields(data)
                self.connections[conn] = Connection(conn, str(fields["topic"], "utf-8"), str(info["type"], "utf-8"),
                                                    str(info["md5sum"], "utf-8"),
                                                    str(info.get("message_definition", b""), "utf-8", "replace"))
            elif op == OP_CHUNK_INFO:
                position = struct.unpack("<Q", fields["chunk_pos"])[0]
                start, end = (_TIME.unpack(fields[k]) for k in ("start_time", "end_time"))
                self.chunks.append((position, start[0] + 1e-9 * start[1], end[0] + 1e-9 * end[1]))
                if len(data) % 8 == 0:
                    pairs = np.frombuffer(data, dtype="<u4").reshape(-1, 2).tolist()
                    self.chunk_counts[position] = {conn: count for conn, count in pairs}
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

    def connections_on(self, topic):
        return [c for c in self.connections.values() if c.topic == topic]

    def decoder(self):
        """A rosbags_io.Decoder of this bag's message types, from the definitions its connections carry."""
        from lidar_sweep.rosbags_io import Decoder
        return Decoder(False, [(c.type, c.definition, "msg") for c in self.connections.values()])

    def chunk_messages(self, connection_ids):
        """For each chunk, in order of its first message's time (so a bag whose topics were written one
        after the other still comes out roughly in time order): ({connection id: [(receive time, data), …]}
        of the wanted connections, the number of chunks read so far)."""
        wanted = set(connection_ids)
        for done, (position, _, _) in enumerate(sorted(self.chunks, key=lambda c: (c[1], c[0])), 1):
            counts = self.chunk_counts.get(position)
            if counts is not None and not any(counts.get(conn) for conn in wanted):
                # The index says the chunk holds none of them: it is not read at all (a camera's chunks, say).
                yield {conn: [] for conn in wanted}, done
                continue
            try:
                raw = self._read_chunk(position)
                messages = None
                if counts is not None:
                    offsets = self._read_chunk_index(len(counts), wanted)
                    messages = _indexed_messages(raw, offsets, counts, wanted)
                if messages is None:
                    messages = _chunk_messages(raw, wanted)
            except (BagError, struct.error, KeyError, OSError, ValueError, EOFError) as error:
                raise BagError("%s: corrupt chunk at byte %d (%s)" % (self.path, position, error))
            yield messages, done

    def _read_chunk_index(self, records, wanted):
        """{connection: offsets of its message records in the chunk} of the wanted connections, from the index
        data records that follow the chunk just read (``records`` of them, one per connection in it); None
        where they are not there as the format puts them (the chunk is then parsed record by record)."""
        offsets = {}
        try:
            for _ in range(records):
                prefix = self._file.read(4)
                if len(prefix) < 4:
                    return None
                header = self._file.read(_U32.unpack(prefix)[0])
                length = self._file.read(4)
                if len(length) < 4:
                    return None
                data = self._file.read(_U32.unpack(length)[0])
                fields = _fields(header)
                if (fields.get("op", b"\0")[:1] != bytes([OP_INDEX]) or fields.get("ver") != _U32.pack(1)
                        or len(fields.get("conn", b"")) != 4 or len(data) % 12):
                    return None
                (conn,) = _U32.unpack(fields["conn"])
                if conn in wanted:
                    # Entries of (time secs, nsecs, offset), 12 bytes each: the offset is the third word.
                    offsets[conn] = np.frombuffer(data, dtype="<u4").reshape(-1, 3)[:, 2].astype(np.int64)
        except (BagError, struct.error, ValueError):
            return None       # not index records after all: the chunk itself still says what it holds
        return offsets

    def _read_chunk(self, position):
        """The decompressed records of the chunk at ``position`` (the file is left just after it, where its
        index data records are)."""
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
        raw = _decompress(fields["compression"], data)
        if len(raw) != _U32.unpack(fields["size"])[0]:
            raise BagError("chunk decompresses to %d bytes, not the %d its header says"
                           % (len(raw), _U32.unpack(fields["size"])[0]))
        return bytes(raw)


# A message record's header as the recorders write it: op, conn, time (rosbag's Python writer) or conn, op,
# time (rosbag record, C++: its fields in name order); one unpack reads either whole. The time and the data
# length are at the same bytes in both.
_MESSAGE_HEADER = struct.Struct("<I I3sB I5sI I5sII I")
_MESSAGE_HEADER_CONN_FIRST = struct.Struct("<I I5sI I3sB I5sII I")
_MESSAGE_HEADER_LENGTH = 38
_MESSAGE_PREFIX = (b"op=", 2, b"conn=", b"time=")
_MESSAGE_PREFIX_CONN_FIRST = (b"conn=", b"op=", 2, b"time=")


def _chunk_messages(raw, wanted):
    """{connection: [(receive time, data bytes), …]} of the message records in a decompressed chunk.

    The hot loop of reading a bag. A record laid out as rosbag writes message records is read with one
    unpack; any other record has its header fields parsed one by one.
    """
    messages = {conn: [] for conn in wanted}
    unpack_u32 = _U32.unpack_from
    unpack_message = _MESSAGE_HEADER.unpack_from
    unpack_conn_first = _MESSAGE_HEADER_CONN_FIRST.unpack_from
    offset, end = 0, len(raw)
    while offset < end:
        (header_length,) = unpack_u32(raw, offset)
        if header_length == _MESSAGE_HEADER_LENGTH and offset + 46 <= end:
            (_, _, op_name, op, _, conn_name, conn, _, time_name, secs, nsecs,
             data_length) = unpack_message(raw, offset)
            laid_out = (op_name, op, conn_name, time_name) == _MESSAGE_PREFIX
            if not laid_out:
                (_, _, conn_name, conn, _, op_name, op, _, time_name, secs, nsecs,
                 data_length) = unpack_conn_first(raw, offset)
                laid_out = (conn_name, op_name, op, time_name) == _MESSAGE_PREFIX_CONN_FIRST
            if laid_out:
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


def _message_templates(conn):
    """The first 34 bytes of a message record of connection ``conn`` in either layout (_MESSAGE_HEADER and
    _MESSAGE_HEADER_CONN_FIRST: header length, then the fields with their lengths, up to the time)."""
    return [np.frombuffer(struct.pack("<II3sBI5sII5s", _MESSAGE_HEADER_LENGTH, 4, b"op=", OP_MESSAGE, 9, b"conn=",
                                      conn, 13, b"time="), dtype=np.uint8),
            np.frombuffer(struct.pack("<II5sII3sBI5s", _MESSAGE_HEADER_LENGTH, 9, b"conn=", conn, 4, b"op=",
                                      OP_MESSAGE, 13, b"time="), dtype=np.uint8)]


def _indexed_messages(raw, offsets, counts, wanted):
    """_chunk_messages of the wanted connections, from the message records at the offsets the chunk's index
    gives (the others are not looked at), located and checked for all at once. None where the index and the
    records disagree (a count, a record not laid out as rosbag writes it, a record past the chunk): the chunk is
    then parsed record by record, which also finds any corruption."""
    if offsets is None:
        return None
    buffer = np.frombuffer(raw, dtype=np.uint8)
    messages = {}
    for conn in wanted:
        at = offsets.get(conn)
        if at is None:
            if counts.get(conn):
                return None
            messages[conn] = []
            continue
        if at.size != counts.get(conn, 0):
            return None
        if not at.size:
            messages[conn] = []
            continue
        at = np.sort(at)
        if at[-1] + 46 > buffer.size:
            return None
        heads = buffer[at[:, None] + np.arange(46)]            # each record's header and data length
        if not any(np.array_equal(heads[:, :34], np.broadcast_to(template, (at.size, 34)))
                   for template in _message_templates(conn)):
            return None
        secs, nsecs, lengths = np.ascontiguousarray(heads[:, 34:46]).view("<u4").T.astype(np.int64)
        starts = at + 46
        ends = starts + lengths
        # A record may not run past the chunk, nor into the next record of its connection.
        if ends[-1] > buffer.size or np.any(ends[:-1] > at[1:]):
            return None
        times = secs + 1e-9 * nsecs
        messages[conn] = [(t, raw[start:end]) for t, start, end in zip(times.tolist(), starts.tolist(), ends.tolist())]
    return messages


class SweepChunk(NamedTuple):
    """One bag chunk of a sweep recording, decoded: angle sample times and angles in radians, angle
    messages that did not decode, the scans (ScanChunk)."""
    angle_times: np.ndarray
    angles: np.ndarray
    skipped_angles: int
    scans: ScanChunk
    chunks_done: int


def open_reader(path):
    """BagReader for a rosbag v2 file, rosbags_io.Rosbag2Reader for a rosbag2 folder. Raises BagError."""
    from lidar_sweep import rosbags_io
    if rosbags_io.is_rosbag2(path):
        try:
            return rosbags_io.Rosbag2Reader(path)
        except rosbags_io.RosbagsError as error:
            raise BagError(str(error))
    if os.path.isdir(path):
        raise BagError("%s: a folder without metadata.yaml, so not a rosbag2 recording" % path)
    return BagReader(path)


class _Decoded(NamedTuple):
    """Angles of one chunk as decoded: sample times, raw values, receive times, whether each time is a
    header stamp, messages skipped."""
    times: np.ndarray
    values: np.ndarray
    receive: np.ndarray
    stamped: np.ndarray
    skipped: int


# --stamps auto compares the topics' clocks on the first chunks: up to this many, or until every stamped
# topic has this many messages.
CLOCK_CHECK_CHUNKS = 8
CLOCK_CHECK_MESSAGES = 20


class SweepRecording:
    """A recording opened as a sweep recording: its scan and angle topics found and checked, the angle source
    and units settled (``angle_units`` None: by source, rad for ServoAngle/JointState/TF/fields, deg for the
    std_msgs numbers), and ``chunks()`` decoding it chunk by chunk. Raises BagError naming what is wrong.

    ``scan_field``: path of the LaserScan inside the scan topic's messages; ``angle_field``: path of the angle
    in the angle topic's messages; ``angle_joint``: the servo's joint in a sensor_msgs/JointState;
    ``angle_from_tf`` (PARENT, CHILD): the angle is CHILD's rotation about ``servo_axis`` in PARENT, from TF;
    ``stamps``: auto|header|receive (DESIGN.md, Timing); ``scan_stamp``, ``beam_order``: as the configuration
    keys, for finding each scan's latest beam when its stamps are mapped.
    """

    def __init__(self, path, scan_topic="/scan", angle_topic="/servo/angle", angle_units=None, scan_field=None,
                 angle_field=None, angle_joint=None, angle_from_tf=None, servo_axis=(0.0, 0.0, 1.0),
                 stamps="header", scan_stamp="start", beam_order="forward"):
        if stamps not in clocks.STAMPS_MODES:
            raise BagError("stamps must be one of %s, not %r" % ("|".join(clocks.STAMPS_MODES), stamps))
        self.path = path
        self.reader = open_reader(path)
        self.scan_topic, self.angle_topic = scan_topic, angle_topic
        self.angle_from_tf = tuple(angle_from_tf) if angle_from_tf else None
        self.servo_axis = servo_axis
        self.stamps = stamps
        # What a scan's stamp marks: the clock envelope compares receive times with each scan's latest beam
        # (a scan is sent once its last beam is measured), not with a stamp that may mark its start.
        self.scan_stamp, self.beam_order = scan_stamp, beam_order
        self._decoder = None
        try:
            self._check_scans(scan_field)
            if self.angle_from_tf:
                self._check_tf()
            else:
                self._check_angles(angle_field, angle_joint)
        except msgpath.PathError as error:
            self.reader.close()
            raise BagError("%s: %s" % (path, error))
        except BagError:
            self.reader.close()
            raise
        self.units = angle_units or self.default_units
        self._to_radians = np.pi / 180.0 if self.units == "deg" else 1.0
        self.clock_maps = {}           # role ("scan", "angle", ("tf", link)) -> clocks.ClockMap, when mapped
        self.clock_note = None         # one line for the summary: what was done with the stamps and why
        self.increments_filled = 0     # scans whose time_increment was 0
        self.increments_from = set()   # "scan_time" / "the measured scan period"
        self.unjointed = 0             # JointState messages without the servo's joint
        self.tf_angle_left_out = 0     # TF samples of the TF angle's chain left out (not finite, no rotation)
        self._recent_stamps = np.zeros(0)
        self._tf_samples = None        # --angle-from-tf: tf_angles.read_samples, read once

    # --- set-up -------------------------------------------------------------------------------------------
    def decoder(self):
        if self._decoder is None:
            from lidar_sweep.rosbags_io import RosbagsError
            try:
                self._decoder = self.reader.decoder()
            except RosbagsError as error:
                raise BagError("%s: %s" % (self.path, error))
        return self._decoder

    def _no_definitions_hint(self):
        if self.reader.format == "ros2":
            return ("; rosbag2 recordings made before ROS 2 Iron store no message definitions, so only the "
                    "standard message types can be read from them")
        return ""

    def listing(self):
        return ", ".join("%s (%s)" % item for item in sorted(self.reader.topics().items())) or "none"

    def _one_type(self, topic, connections):
        types = {c.type for c in connections}
        if len(types) > 1:
            raise BagError("%s: topic %s carries several types (%s)" % (self.path, topic, ", ".join(sorted(types))))
        return types.pop()

    def _check_scans(self, scan_field):
        scans = self.reader.connections_on(self.scan_topic)
        if not scans:
            raise BagError("%s: no topic %s in the bag (its topics: %s); name the scan topic with "
                           "--scan-topic" % (self.path, self.scan_topic, self.listing()))
        scan_type = self._one_type(self.scan_topic, scans)
        self.scan_ids = [c.id for c in scans]
        self.scan_type = scan_type
        if (self.reader.format == "ros1" and scan_field is None
                and all((c.type, c.md5sum) == LASER_SCAN for c in scans)):
            self._decode_scans = decode_scans
            return
        if (self.reader.format == "ros2" and scan_field is None and scan_type == LASER_SCAN[0]
                and self.decoder().fields(scan_type) == CDR_LASER_SCAN_FIELDS):
            decoder = self.decoder()

            def decode_cdr(messages):
                return decode_scans_cdr(messages, lambda raw: decoder.decode(raw, scan_type))
            self._decode_scans = decode_cdr
            return
        decoder = self.decoder()
        if not decoder.knows(scan_type):
            raise BagError("%s: the recording carries no definition of %s (topic %s)%s" % (
                self.path, scan_type, self.scan_topic, self._no_definitions_hint()))
        try:
            steps = msgpath.scan_source(decoder.fields, scan_type, scan_field)
        except msgpath.PathError as error:
            raise BagError("%s: topic %s %s" % (self.path, self.scan_topic, error))

        def decode(messages):
            return decode_scan_messages(messages, lambda raw: decoder.decode(raw, scan_type), steps)
        self._decode_scans = decode

    def _check_angles(self, angle_field, angle_joint):
        angles = self.reader.connections_on(self.angle_topic)
        if not angles:
            hint = ""
            if self.reader.connections_on("/tf"):
                hint = "; or, if the angle is only in TF, --angle-from-tf PARENT CHILD"
            raise BagError("%s: no topic %s in the bag (its topics: %s); name the angle topic with "
                           "--angle-topic%s" % (self.path, self.angle_topic, self.listing(), hint))
        angle_type = self._one_type(self.angle_topic, angles)
        self.angle_ids = [c.id for c in angles]
        self.angle_type = angle_type
        fast = ANGLE_TYPES.get(angle_type)
        if (self.reader.format == "ros1" and fast and angle_field is None and angle_joint is None
                and all(c.md5sum == fast[0] for c in angles)):
            self.angle_stamped = fast[1]
            self.default_units = "rad" if fast[1] else "deg"
            self.angle_label = angle_type

            def decode(messages):
                return _decode_fast_angles(messages, angle_type)
            self._decode_angles = decode
            return
        decoder = self.decoder()
        if not decoder.knows(angle_type):
            raise BagError("%s: the recording carries no definition of %s (topic %s)%s" % (
                self.path, angle_type, self.angle_topic, self._no_definitions_hint()))
        if (self.reader.format == "ros2" and angle_field is None and angle_joint is None
                and angle_type in CDR_ANGLE_FORMATS and decoder.fields(angle_type) == _cdr_angle_fields(angle_type)):
            # The recording's own definition must be the one the straight decoder reads (a ServoAngle of
            # someone else's with a float64 angle, or another field first, is read by its definition).
            stamped = angle_type == msgpath.SERVO_ANGLE
            self.angle_stamped, self.default_units = stamped, "rad" if stamped else "deg"
            self.angle_label = angle_type

            def decode_cdr(messages):
                return _decode_cdr_angles(messages, angle_type)
            self._decode_angles = decode_cdr
            return
        try:
            source = msgpath.angle_source(decoder.fields, angle_type, angle_joint, angle_field,
                                          joint_names=lambda: self._joint_names(angle_type))
        except msgpath.PathError as error:
            text = str(error)
            raise BagError("%s: angle topic %s%s%s" % (self.path, self.angle_topic,
                                                       " " if text.startswith("has type") else ": ", text))
        self.angle_stamped = source.stamped
        self.default_units = source.units
        self.angle_label = source.label

        def decode(messages):
            return self._decode_generic_angles(messages, lambda raw: decoder.decode(raw, angle_type), source)
        self._decode_angles = decode

    def _joint_names(self, angle_type):
        """Joint names in the first messages of the angle topic (for the error that asks for one)."""
        decoder, names = self.decoder(), set()
        for messages, done in self.reader.chunk_messages(self.angle_ids):
            for conn in self.angle_ids:
                for _, raw in messages[conn][:50]:
                    try:
                        names.update(decoder.decode(raw, angle_type).name)
                    except Exception:       # an undecodable message names no joint
                        continue
            if names or done >= 4:
                break
        return names

    def _check_tf(self):
        if not (self.reader.connections_on("/tf") or self.reader.connections_on("/tf_static")):
            raise BagError("%s: --angle-from-tf needs /tf in the recording (its topics: %s)" % (
                self.path, self.listing()))
        self.angle_ids = []
        self.angle_type = "TF"
        self.angle_stamped = True
        self.default_units = "rad"
        parent, child = self.angle_from_tf
        self.angle_label = "TF rotation of %s in %s" % (child, parent)

    # --- reading ------------------------------------------------------------------------------------------
    @property
    def size(self):
        return len(self.reader.chunks)

    def transforms(self):
        """A poses.TransformStore of the recording's /tf and /tf_static (either recording format)."""
        from lidar_sweep import tf_angles
        return tf_angles.read_store(self.reader, self.decoder)

    def _tf_link_samples(self):
        """tf_angles.read_samples of the recording (with receive times), read once."""
        if self._tf_samples is None:
            from lidar_sweep import tf_angles
            self._tf_samples = tf_angles.read_samples(self.reader, self.decoder)
        return self._tf_samples

    def _tf_stamp_samples(self):
        """{("tf", link): (stamps, receive times)} of the moving links that time the TF angle (the chain
        between its frames); empty when the frames have no chain (_tf_angles says why)."""
        from lidar_sweep import tf_angles
        samples = self._tf_link_samples()
        links = tf_angles.moving_links(samples, self.angle_from_tf) or []
        return {("tf", link): (samples[link + (False,)].times, samples[link + (False,)].receive)
                for link in links}

    def _tf_angles(self):
        """(times, angles) of the servo from TF: CHILD's rotation about the servo axis in PARENT, at the
        sample times of the moving transforms between them; each of those links' stamps mapped onto the
        receive clock first when settle_clocks built its map."""
        from lidar_sweep import tf_angles
        time_maps = {role[1]: clock_map for role, clock_map in self.clock_maps.items() if role[0] == "tf"}
        store = tf_angles.store_of(self._tf_link_samples(), time_maps)
        self.tf_angle_left_out = sum(store.left_out.values())
        try:
            return tf_angles.servo_angles_from_tf(store, self.angle_from_tf, self.servo_axis)
        except tf_angles.TfError as error:
            raise BagError("%s: %s" % (self.path, error))

    def _decoded(self, messages):
        """(angles _Decoded, ScanChunk) of one chunk's messages, nothing mapped yet."""
        parts = [self._decode_angles(messages[conn]) for conn in self.angle_ids]
        if parts:
            angles = _Decoded(*(np.concatenate([p[i] for p in parts]) for i in range(4)),
                              sum(p.skipped for p in parts))
        else:
            angles = _Decoded(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool), 0)
        scans = [self._decode_scans(messages[conn]) for conn in self.scan_ids]
        dropped, frames = {}, {}
        for chunk in scans:
            for reason, count in chunk.dropped.items():
                dropped[reason] = dropped.get(reason, 0) + count
            for frame, count in chunk.frames.items():
                frames[frame] = frames.get(frame, 0) + count
        merged = ScanChunk(ScanBatch.concatenate([c.batch for c in scans]),
                           np.concatenate([c.receive_times for c in scans]), dropped, frames)
        return angles, merged

    def _stamp_samples(self, chunk_limit=None):
        """{role: (stamps, receive times)} of the stamped messages, from the first ``chunk_limit`` chunks
        (all when None; under a limit, stops early once each role has enough)."""
        samples = {"scan": ([], []), "angle": ([], [])}
        ids = sorted(set(self.scan_ids + self.angle_ids))
        for messages, done in self.reader.chunk_messages(ids):
            angles, scans = self._decoded(messages)
            samples["scan"][0].append(timing.beam_time_span(scans.batch, self.scan_stamp, self.beam_order)[1])
            samples["scan"][1].append(scans.receive_times)
            samples["angle"][0].append(angles.times[angles.stamped])
            samples["angle"][1].append(angles.receive[angles.stamped])
            if chunk_limit is not None:
                counts = [sum(a.size for a in samples[role][0]) for role in self._stamped_roles()]
                if done >= chunk_limit or all(c >= CLOCK_CHECK_MESSAGES for c in counts):
                    break
        return {role: (np.concatenate(s), np.concatenate(r)) for role, (s, r) in samples.items()
                if role in self._stamped_roles()}

    def _stamped_roles(self):
        return ("scan", "angle") if self.angle_stamped and self.angle_ids else ("scan",)

    def settle_clocks(self):
        """Decide (and, for the receive clock, build) the stamp mapping; sets ``clock_note``. Reads the
        recording once more when stamps are to be mapped."""
        if self.stamps == "header":
            self.clock_note = "header stamps as recorded (--stamps header)"
            return
        samples = self._stamp_samples(CLOCK_CHECK_CHUNKS if self.stamps == "auto" else None)
        # The TF angle's moving links take part as the angle, each link its own stream (its whole /tf read
        # anyway for the angles); named "/tf PARENT -> CHILD".
        tf_samples = self._tf_stamp_samples() if self.angle_from_tf else {}
        samples.update(tf_samples)
        still = self._still_clocks(samples)
        if still:
            if self.stamps == "receive":
                raise BagError("%s: --stamps receive: the receive times do not advance (%s): they cannot time "
                               "anything; use --stamps header" % (self.path, still))
            self.clock_note = "header stamps as recorded: the receive times do not advance (%s)" % still
            return
        offsets = {self._role_name(role): clocks.clock_offset(*pair) for role, pair in samples.items()
                   if pair[0].size}
        use_receive, reason = clocks.choose_stamps(self.stamps, offsets)
        if not use_receive:
            self.clock_note = reason
            return
        if self.stamps == "auto":
            samples = self._stamp_samples()
            samples.update(tf_samples)
        for role, (stamps, receive) in samples.items():
            self.clock_maps[role] = clocks.lower_envelope(stamps, receive)
            late = clocks.misfits(self.clock_maps[role], stamps, receive)
            if late > clocks.MISFIT_SHARE * stamps.size:
                raise BagError("%s: the header stamps of %s cannot be mapped onto the receive clock: %d of its %d "
                               "messages would arrive more than %g s after their stamps; its clock jumps, or two "
                               "clocks stamp the topic (--stamps header keeps the stamps as recorded)" % (
                                   self.path, self._role_name(role), late, stamps.size, clocks.DIFFERENT_CLOCK))
        drifts = ", ".join(sorted("%s drift %+.1f ppm" % (self._role_name(role), 1e6 * m.drift)
                                  for role, m in self.clock_maps.items()))
        self.clock_note = "%s; %s" % (reason, drifts)

    def _still_clocks(self, samples):
        """What describes the stamped topics whose receive times stand still (clocks.still_clock), "" if none.
        Raises BagError where a topic's header stamps stand still: its messages cannot be timed at all."""
        still = []
        for role, (stamps, receive) in sorted(samples.items(), key=lambda item: str(item[0])):
            which = clocks.still_clock(stamps, receive)
            if which is None:
                continue
            span = "%d messages, stamps over %.3g s, received over %.3g s" % (
                stamps.size, float(np.nanmax(stamps) - np.nanmin(stamps)),
                float(np.nanmax(receive) - np.nanmin(receive)))
            if which == "stamps":
                raise BagError("%s: the header stamps of %s do not advance (%s): its messages cannot be timed"
                               % (self.path, self._role_name(role), span))
            if which == "receive":
                still.append("%s: %s" % (self._role_name(role), span))
        return "; ".join(still)

    def _role_name(self, role):
        """The topic (or, for the TF angle, the link) a clock role stands for, in the summary."""
        if role == "scan":
            return self.scan_topic
        if role == "angle":
            return self.angle_topic
        return "/tf %s -> %s (TF angle)" % role[1]

    def chunks(self, in_child_process=False):
        """SweepChunk of each chunk (see BagReader.chunk_messages for the order). ``in_child_process``: read and
        decode them in a child process on another core (reader_process) while the caller works on the ones
        before; done for a rosbag v2 file of more than one chunk (rosbags' readers, SQLite among them, are not
        to be used across a fork), else they are read here."""
        if self.clock_note is None:
            self.settle_clocks()
        if not (in_child_process and isinstance(self.reader, BagReader) and self.size > 1):
            yield from self._chunks()
            return
        from lidar_sweep import reader_process
        counts = yield from reader_process.iterate(self._chunks, self._reading_counts)
        self.unjointed, self.increments_filled, self.increments_from, self.tf_angle_left_out = counts

    def _reading_counts(self):
        """What a reading of the chunks counts, for the summary (handed back from the child process)."""
        return self.unjointed, self.increments_filled, self.increments_from, self.tf_angle_left_out

    def _chunks(self):
        self.unjointed = 0          # counted by this reading, not by the clock pass before it
        ids = sorted(set(self.scan_ids + self.angle_ids))
        tf_samples = self._tf_angles() if self.angle_from_tf else None
        for messages, done in self.reader.chunk_messages(ids):
            angles, scans = self._decoded(messages)
            times = angles.times
            if "angle" in self.clock_maps and angles.stamped.any():
                times = np.where(angles.stamped, self.clock_maps["angle"](times), times)
            if tf_samples is not None:
                times, values = tf_samples
                angles = angles._replace(values=values)
                tf_samples = None
            batch = scans.batch
            if "scan" in self.clock_maps and batch.size:
                batch = batch._replace(stamp=self.clock_maps["scan"](batch.stamp))
            batch = self._fill_time_increments(batch)
            yield SweepChunk(times, angles.values * self._to_radians, angles.skipped,
                             scans._replace(batch=batch), done)

    def _fill_time_increments(self, batch):
        """Scans with time_increment 0 (drivers that do not time their beams) get one from scan_time, else from
        the measured scan period, so each beam keeps its own time (DESIGN.md, Timing)."""
        if batch.size:
            self._recent_stamps = np.concatenate([self._recent_stamps, np.sort(batch.stamp)])[-64:]
        missing = batch.time_increment == 0
        if not missing.any():
            return batch
        period = 0.0
        if self._recent_stamps.size >= 2:
            steps = np.diff(np.sort(self._recent_stamps))
            steps = steps[steps > 0]
            period = float(np.median(steps)) if steps.size else 0.0
        duration = np.where(batch.scan_time > 0, batch.scan_time, period)
        per_beam = duration * np.minimum(np.abs(batch.angle_increment) / (2 * np.pi),
                                         1.0 / np.maximum(batch.counts - 1, 1))
        filled = missing & (per_beam > 0)
        self.increments_filled += int(filled.sum())
        if (filled & (batch.scan_time > 0)).any():
            self.increments_from.add("scan_time")
        if (filled & ~(batch.scan_time > 0)).any():
            self.increments_from.add("the measured scan period (%.4f s)" % period)
        return batch._replace(time_increment=np.where(filled, per_beam, batch.time_increment))

    def time_ordered(self, slack):
        return self.reader.time_ordered(slack)

    def close(self):
        self.reader.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def _decode_generic_angles(self, messages, decode, source):
        times, values, receive, stamped = [], [], [], []
        skipped = 0
        for received, raw in messages:
            try:
                message = decode(raw)
            except Exception:          # rosbags raises several kinds on malformed data
                skipped += 1
                continue
            value = source.value(message)
            if value is None:
                self.unjointed += 1
                continue
            stamp = source.stamp(message)
            times.append(received if stamp is None else stamp)
            stamped.append(stamp is not None)
            values.append(value)
            receive.append(received)
        return _Decoded(np.array(times, dtype=np.float64), np.array(values, dtype=np.float64),
                        np.array(receive, dtype=np.float64), np.array(stamped, dtype=bool), skipped)


def _decode_fast_angles(messages, type_name):
    times, values, receive, skipped = _decode_angles(messages, type_name)
    stamped = np.full(times.size, ANGLE_TYPES[type_name][1])
    unset = stamped & (times == 0.0)
    if unset.any():
        # A stamp of zero was never set: the receive time stands in, as the rosbag2 decoders take it.
        times, stamped = np.where(unset, receive, times), stamped & ~unset
    return _Decoded(times, values, receive, stamped, skipped)


# CDR (ROS 2) payloads of the angle types decoded straight: the value's format, after the 4-byte
# encapsulation header; ServoAngle's follows its header (stamp, frame_id), 4-byte aligned.
CDR_ANGLE_FORMATS = {"std_msgs/Int8": "<b", "std_msgs/UInt8": "<B", "std_msgs/Int16": "<h", "std_msgs/UInt16": "<H",
                     "std_msgs/Int32": "<i", "std_msgs/UInt32": "<I", "std_msgs/Int64": "<q",
                     "std_msgs/UInt64": "<Q", "std_msgs/Float32": "<f", "std_msgs/Float64": "<d",
                     msgpath.SERVO_ANGLE: "<f"}
_CDR_BASE_TYPES = {"<b": "int8", "<B": "uint8", "<h": "int16", "<H": "uint16", "<i": "int32", "<I": "uint32",
                   "<q": "int64", "<Q": "uint64", "<f": "float32", "<d": "float64"}
_HEADER_FIELD = ("header", "name", "std_msgs/msg/Header")
# sensor_msgs/LaserScan as the straight CDR decoder reads it (RosbagsDecoder.fields' form).
CDR_LASER_SCAN_FIELDS = [_HEADER_FIELD] + [(name, "base", "float32") for name in (
    "angle_min", "angle_max", "angle_increment", "time_increment", "scan_time", "range_min", "range_max")] + [
    ("ranges", "sequence", ("base", "float32")), ("intensities", "sequence", ("base", "float32"))]


def _cdr_angle_fields(type_name):
    """The fields (RosbagsDecoder.fields' form) an angle type must have for _decode_cdr_angles to read it."""
    value = (_CDR_BASE_TYPES[CDR_ANGLE_FORMATS[type_name]])
    if type_name == msgpath.SERVO_ANGLE:
        return [_HEADER_FIELD, ("angle", "base", value)]
    return [("data", "base", value)]


_CDR_LITTLE = (b"\x00\x01", b"\x00\x03")        # CDR_LE, PL_CDR_LE
_CDR_STAMP = struct.Struct("<iII")              # sec, nanosec, len(frame_id) (with its NUL)


def _cdr_header(data):
    """(stamp seconds, offset after the header's frame_id, 4-aligned in the payload) of a little-endian CDR
    message that starts with a std_msgs/Header; raises ValueError for big-endian data."""
    if bytes(data[:2]) not in _CDR_LITTLE:
        raise ValueError("not little-endian CDR")
    secs, nsecs, length = _CDR_STAMP.unpack_from(data, 4)
    end = 12 + length                      # payload offset after the string
    return secs + 1e-9 * nsecs, 4 + ((end + 3) & ~3)


def decode_scans_cdr(messages, decode_slow):
    """decode_scans for ROS 2 (CDR) LaserScans: straight into NumPy; a big-endian message goes through
    ``decode_slow`` (rosbags)."""
    rows = _ScanRows()
    for received, data in messages:
        try:
            stamp, offset = _cdr_header(data)
            (frame_length,) = _U32.unpack_from(data, 12)
            frame = bytes(data[16:15 + frame_length])          # without its NUL
            fields = _SCAN_FIELDS.unpack_from(data, offset)
            count = fields[7]
            offset += _SCAN_FIELDS.size
            ranges = np.frombuffer(data, "<f4", count, offset)
            offset += 4 * count
            (intensity_count,) = _U32.unpack_from(data, offset)
            intensities = np.frombuffer(data, "<f4", intensity_count, offset + 4)
        except ValueError as error:
            if "endian" not in str(error):
                rows.drop(MALFORMED)
                continue
            chunk = decode_scan_messages([(received, data)], decode_slow, ())
            rows.merge(chunk)
            continue
        except struct.error:
            rows.drop(MALFORMED)
            continue
        rows.add(received, stamp if stamp else received, (fields[0], fields[2], fields[3], fields[4]), ranges,
                 intensities, frame)
    return rows.chunk()


def _decode_cdr_angles(messages, type_name):
    value_format = struct.Struct(CDR_ANGLE_FORMATS[type_name])
    stamped = type_name == msgpath.SERVO_ANGLE
    times, values, receive, from_stamp = [], [], [], []
    skipped = 0
    for received, data in messages:
        try:
            if stamped:
                stamp, offset = _cdr_header(data)
            else:
                if bytes(data[:2]) not in _CDR_LITTLE:
                    raise ValueError("not little-endian CDR")
                stamp, offset = None, 4
            (value,) = value_format.unpack_from(data, offset)
        except (struct.error, ValueError):
            skipped += 1
            continue
        times.append(stamp if stamp else received)      # a zero stamp: never set, so the receive time
        from_stamp.append(bool(stamp))
        values.append(value)
        receive.append(received)
    return _Decoded(np.array(times, dtype=np.float64), np.array(values, dtype=np.float64),
                    np.array(receive, dtype=np.float64), np.array(from_stamp, dtype=bool), skipped)


def decode_scan_messages(messages, decode, steps):
    """Decode (receive time, raw bytes) pairs of any type carrying a LaserScan at ``steps`` into a ScanChunk,
    with the same drop reasons as decode_scans. A scan stamped zero takes its receive time."""
    rows = _ScanRows()
    for received, raw in messages:
        try:
            scan = msgpath.resolve(decode(raw), steps)
            stamp = msgpath.header_stamp(scan)
            ranges = np.asarray(scan.ranges, dtype=np.float32)
            intensities = np.asarray(scan.intensities, dtype=np.float32)
            fields = (float(scan.angle_min), float(scan.angle_increment), float(scan.time_increment),
                      float(scan.scan_time))
            frame = str(getattr(getattr(scan, "header", None), "frame_id", "")).encode("utf-8")
        except Exception:          # rosbags raises several kinds on malformed data; a missing field
            rows.drop(MALFORMED)
            continue
        rows.add(received, received if stamp is None else stamp, fields, ranges, intensities, frame)
    return rows.chunk()


class _ScanRows:
    """Scans collected one by one into a ScanChunk, dropping the unusable ones by reason."""

    def __init__(self):
        self.dropped, self.frames = {}, {}
        self.stamps, self.counts, self.rows, self.ranges, self.intensities, self.receive = [], [], [], [], [], []

    def drop(self, reason):
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def add(self, received, stamp, fields, ranges, intensities, frame):
        """``fields``: angle_min, angle_increment, time_increment, scan_time; ``frame``: header.frame_id (bytes)."""
        count = ranges.size
        if count == 0:
            return self.drop(NO_BEAMS)
        if intensities.size not in (0, count):
            return self.drop(LENGTH_MISMATCH)
        if frame is not None:           # None: counted by merge
            self.frames[frame] = self.frames.get(frame, 0) + 1
        self.stamps.append(stamp)
        self.counts.append(count)
        self.rows.append(fields)
        self.ranges.append(ranges)
        self.intensities.append(intensities if intensities.size else np.zeros(count, dtype="<f4"))
        self.receive.append(received)

    def merge(self, chunk):
        """Add the scans of a ScanChunk decoded elsewhere."""
        for reason, count in chunk.dropped.items():
            self.dropped[reason] = self.dropped.get(reason, 0) + count
        for frame, count in chunk.frames.items():
            frame = frame.encode("utf-8")
            self.frames[frame] = self.frames.get(frame, 0) + count
        batch = chunk.batch
        ends = np.cumsum(batch.counts)
        for k in range(batch.size):
            beams = slice(ends[k] - batch.counts[k], ends[k])
            self.add(chunk.receive_times[k], batch.stamp[k], (batch.angle_min[k], batch.angle_increment[k],
                     batch.time_increment[k], batch.scan_time[k]), batch.ranges[beams], batch.intensities[beams],
                     None)

    def chunk(self):
        frames = {_frame_text(frame): count for frame, count in self.frames.items()}
        if not self.stamps:
            return ScanChunk(empty_batch(), np.zeros(0), self.dropped, frames)
        table = np.array(self.rows, dtype=np.float64)
        batch = ScanBatch(np.array(self.stamps), np.array(self.counts, dtype=np.int64), table[:, 0], table[:, 1],
                          table[:, 2], table[:, 3], np.concatenate(self.ranges).astype(np.float32, copy=False),
                          np.concatenate(self.intensities).astype(np.float32, copy=False))
        # The same plausibility checks as decode_scans (lidar_sweep.plausibility).
        ok, implausible = plausibility.check_scans(batch)
        for reason, count in implausible.items():
            self.dropped[reason] = self.dropped.get(reason, 0) + count
        return ScanChunk(batch if ok.all() else batch.select(ok), np.array(self.receive)[ok], self.dropped, frames)


def decode_scans(messages):
    """Decode (receive time, LaserScan bytes) pairs into a ScanChunk. Scans with no beams, with ranges and
    intensities of different lengths, or that do not decode are dropped and counted by reason."""
    dropped, frames = {}, {}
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
        frame = bytes(data[16:16 + frame_length])
        frames[frame] = frames.get(frame, 0) + 1
        # A stamp of zero was never set: the receive time stands in (as the rosbag2 decoders take it).
        stamps.append(secs + 1e-9 * nsecs if secs or nsecs else received)
        counts.append(count)
        rows.append((fields[0], fields[2], fields[3], fields[4]))
        ranges.append(scan_ranges)
        intensities.append(scan_intensities if intensity_count else np.zeros(count, dtype="<f4"))
        receive.append(received)
    frames = {_frame_text(frame): count for frame, count in frames.items()}
    if not stamps:
        return ScanChunk(empty_batch(), np.zeros(0), dropped, frames)
    table = np.array(rows, dtype=np.float64)
    batch = ScanBatch(np.array(stamps), np.array(counts, dtype=np.int64), table[:, 0], table[:, 1],
                      table[:, 2], table[:, 3], np.concatenate(ranges), np.concatenate(intensities))
    # Implausible header fields (lidar_sweep.plausibility, the live node's checks too): dropped by reason.
    ok, implausible = plausibility.check_scans(batch)
    for reason, count in implausible.items():
        dropped[reason] = dropped.get(reason, 0) + count
    return ScanChunk(batch if ok.all() else batch.select(ok), np.array(receive)[ok], dropped, frames)


_TRANSFORM = struct.Struct("<7d")      # translation x, y, z; rotation x, y, z, w


# Messages of one transform each, of one length and with the same frames (one publisher's odometry), are
# decoded as rows of one array from this many on: per message, the loop costs more than the poses made of them.
UNIFORM_TRANSFORMS = 8


def decode_transforms(messages, receive_times=False):
    """{(parent, child): (times, translations N×3, quaternions N×4)} of (receive time, TFMessage bytes)
    pairs, stamped by each transform's header, each link's samples in the order of the messages; with
    ``receive_times``, each value also carries the receive time of each sample's message (for mapping TF
    stamps onto the receive clock). Raises BagError on a message that does not decode."""
    messages = list(messages)
    lengths = [len(data) for _, data in messages]
    if len(set(lengths)) == 1:      # one publisher's messages (the usual batch): no grouping loop
        by_length = {lengths[0]: range(len(messages))}
    else:
        by_length = {}
        for ordinal, length in enumerate(lengths):
            by_length.setdefault(length, []).append(ordinal)
    # link -> ([ordinal, time, values (7), receive time] lists of the one-by-one decoded, [arrays of the rows])
    samples = {}
    for ordinals in by_length.values():
        if len(ordinals) < UNIFORM_TRANSFORMS:
            _decode_each(messages, ordinals, samples)
            continue
        if _decode_uniform(messages, ordinals, samples):
            continue
        # Messages of one length but not one layout: by the bytes that are not the seq, the stamp or the
        # values (one publisher's), each layout as rows where there are enough of it.
        by_layout = {}
        for ordinal in ordinals:
            data = messages[ordinal][1]
            by_layout.setdefault((bytes(data[:4]), bytes(data[16:len(data) - _TRANSFORM.size])), []).append(ordinal)
        for layout in by_layout.values():
            if len(layout) < UNIFORM_TRANSFORMS or not _decode_uniform(messages, layout, samples):
                _decode_each(messages, layout, samples)
    out = {}
    for link, (each, rows) in samples.items():
        parts = rows + ([(each[0], np.array(each[1], dtype=np.float64),
                          np.array(each[2], dtype=np.float64).reshape(-1, 7), each[3])] if each[0] else [])
        if len(parts) == 1 and (rows or len(by_length) == 1):
            # One run of rows, or the messages of one length decoded one by one in order: nothing to join.
            ordinals, times, values, receive = parts[0]
        else:
            ordinals, times, values = (np.concatenate([np.asarray(part[k]) for part in parts]) for k in range(3))
            receive = [r for part in parts for r in part[3]]
            if not np.all(ordinals[1:] >= ordinals[:-1]):
                order = np.argsort(ordinals, kind="stable")
                times, values, receive = times[order], values[order], np.asarray(receive)[order]
        out[link] = (times, values[:, :3], values[:, 3:])
        if receive_times:
            out[link] += (np.array(receive, dtype=np.float64),)
    return out


def _entry(samples, link):
    """A link's samples so far: (lists of the one-by-one decoded's ordinals, times, values and receive times,
    a list of the same four, as arrays but the receive times, one per run of rows)."""
    return samples.setdefault(link, (([], [], [], []), []))


def _decode_each(messages, ordinals, samples):
    """decode_transforms' general case: every transform of every message, one by one."""
    for ordinal in ordinals:
        received, data = messages[ordinal]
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
                each = _entry(samples, (parent.lstrip("/"), child.lstrip("/")))[0]
                each[0].append(ordinal)
                each[1].append(secs + 1e-9 * nsecs)
                each[2].append(values)
                each[3].append(received)
        except (struct.error, UnicodeDecodeError) as error:
            raise BagError("a TF message does not decode (%s)" % error)


def _decode_uniform(messages, ordinals, samples):
    """Messages of one layout that each hold one transform between the same two frames, as rows of one
    array: True when they are (and their samples are in ``samples``), False to decode them one by one."""
    first = messages[ordinals[0]][1]
    try:
        (count,) = _U32.unpack_from(first, 0)
        _, _, _, length = _HEADER_START.unpack_from(first, 4)
        (child_length,) = _U32.unpack_from(first, 20 + length)
        parent = str(first[20:20 + length], "utf-8")
        child = str(first[24 + length:24 + length + child_length], "utf-8")
    except (struct.error, UnicodeDecodeError):
        return False
    size = len(first)
    values_at = size - _TRANSFORM.size
    if count != 1 or 24 + length + child_length + _TRANSFORM.size != size:
        return False
    rows = np.frombuffer(b"".join([messages[o][1] for o in ordinals]), dtype=np.uint8).reshape(-1, size)
    # Everything but the seq, the stamp and the seven values must be the first message's bytes (two slices
    # compared: fancy indexing of the columns cost more than the rest of a live batch's decoding).
    if not ((rows[:, :4] == rows[0, :4]).all() and (rows[:, 16:values_at] == rows[0, 16:values_at]).all()):
        return False
    record = np.dtype({"names": ["secs", "nsecs", "values"], "formats": ["<u4", "<u4", ("<f8", (7,))],
                       "offsets": [8, 12, values_at], "itemsize": size})
    fields = rows.reshape(-1).view(record)
    _entry(samples, (parent.lstrip("/"), child.lstrip("/")))[1].append(
        (np.asarray(ordinals, dtype=np.int64), fields["secs"] + 1e-9 * fields["nsecs"],
         np.ascontiguousarray(fields["values"]), [messages[o][0] for o in ordinals]))
    return True


def transform_chunks(reader, topics=TF_TOPICS, receive_times=False):
    """(static, decode_transforms of one connection's messages in one chunk) for the TF topics of the open
    BagReader ``reader``, chunk by chunk (static: the connection is /tf_static). Raises BagError."""
    path = reader.path
    connections = [c for c in reader.connections.values() if c.topic in topics]
    for conn in connections:
        if conn.type not in TF_TYPES:
            raise BagError("%s: topic %s has type %s, not tf2_msgs/TFMessage" % (path, conn.topic, conn.type))
    if not connections:
        return
    static = {c.id for c in connections if c.topic == "/tf_static"}
    for messages, _ in reader.chunk_messages([c.id for c in connections]):
        for conn, pairs in messages.items():
            if not pairs:
                continue
            try:
                links = decode_transforms(pairs, receive_times)
            except BagError as error:
                raise BagError("%s: %s" % (path, error))
            yield conn in static, links


def decode_angles(messages, type_name):
    """Decode (receive time, bytes) pairs of an angle type into (times, raw values) float64 arrays: the
    header stamp for ServoAngle, the receive time for the unstamped std_msgs types. Undecodable ones are
    skipped; returns (times, values, skipped)."""
    times, values, _, skipped = _decode_angles(messages, type_name)
    return times, values, skipped


def _decode_angles(messages, type_name):
    """decode_angles, with the receive time of each sample: (times, values, receive times, skipped)."""
    times, values, receive = [], [], []
    skipped = 0
    stamped = ANGLE_TYPES[type_name][1]
    if stamped and messages and len({len(data) for _, data in messages}) == 1:
        # One frame_id throughout (the usual case): all messages decode as one NumPy record array.
        size = len(messages[0][1])
        frame_length = size - 20
        if frame_length >= 0:
            fields = [("seq", "<u4"), ("secs", "<u4"), ("nsecs", "<u4"), ("length", "<u4")]
            fields += [("frame", "V%d" % frame_length)] if frame_length else []
            rows = np.frombuffer(b"".join(data for _, data in messages), dtype=np.dtype(
                fields + [("angle", "<f4")]))
            if np.all(rows["length"] == frame_length):    # else the messages are read one by one below
                return (rows["secs"] + 1e-9 * rows["nsecs"].astype(np.float64), rows["angle"].astype(np.float64),
                        np.array([t for t, _ in messages], dtype=np.float64), 0)
    if stamped:
        for received, data in messages:
            try:
                _, secs, nsecs, frame_length = _HEADER_START.unpack_from(data, 0)
                values.append(struct.unpack_from("<f", data, 16 + frame_length)[0])
            except struct.error:
                skipped += 1
                continue
            times.append(secs + 1e-9 * nsecs)
            receive.append(received)
    else:
        value_format = struct.Struct(_UNSTAMPED_FORMAT[type_name])
        for received, data in messages:
            try:
                values.append(value_format.unpack_from(data, 0)[0])
            except struct.error:
                skipped += 1
                continue
            times.append(received)
            receive.append(received)
    return (np.array(times, dtype=np.float64), np.array(values, dtype=np.float64),
            np.array(receive, dtype=np.float64), skipped)
