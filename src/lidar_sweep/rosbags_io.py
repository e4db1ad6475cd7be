"""Recordings and message types through the `rosbags` library (pip; pure Python, no ROS needed).

- Decoder: deserializes ROS 1 or ROS 2 (CDR) messages of any type from the recording's own message definitions
  (ROS 1 connection headers carry them; rosbag2 stores them in the mcap schema or the sqlite3 database), with
  the standard types as a fallback for rosbag2 files that carry none.
- Rosbag2Reader: a rosbag2 folder (metadata.yaml with .db3 or .mcap files) presented with BagReader's
  interface (connections, topics, chunk_messages), so SweepRecording reads either kind of recording.

Both rosbags 0.9.23 (the last release for Python 3.8, the robots' Ubuntu 20.04) and 0.10+ (Python 3.10 on) are
handled: their typestores differ in the type table's name and in how a connection carries its definition.
"""
import os
import re
from typing import NamedTuple

from lidar_sweep.bagread import BagError
from lidar_sweep.msgpath import full_type, plain_type

# Messages per pseudo-chunk of a rosbag2 recording: the unit of decoding and of the progress bar.
BLOCK_MESSAGES = 2000
_KINDS = {1: "base", 2: "name", 3: "array", 4: "sequence"}


class RosbagsError(BagError):
    """rosbags is missing, or it cannot read the recording; the message says why (a BagError, so the tools
    report it like any unreadable recording)."""


def _import():
    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise RosbagsError("reading this recording needs the rosbags library: pip install rosbags "
                           "(Python 3.8: rosbags==0.9.23)")


class Decoder:
    """Message types registered from a recording's definitions; ``decode(raw, type)`` gives a message
    object (fields as attributes, numeric arrays as NumPy arrays). ``ros2``: CDR data, else ROS 1."""

    def __init__(self, ros2, definitions=()):
        """``definitions``: (type name, definition text, format "msg"|"idl") of each connection."""
        _import()
        from rosbags import typesys
        self.ros2 = ros2
        types = {}
        for type_name, text, form in definitions:
            if not text:
                continue
            try:
                if form == "idl":
                    types.update(typesys.get_types_from_idl(text))
                else:
                    types.update(typesys.get_types_from_msg(text, full_type(type_name)))
            except Exception as error:     # rosbags raises several kinds for a definition it cannot parse
                raise RosbagsError("cannot parse the recording's definition of %s: %s" % (type_name, _one_line(error)))
        store = typesys.get_typestore(typesys.Stores.EMPTY)
        default = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE if ros2 else typesys.Stores.ROS1_NOETIC)
        merged = dict(_fielddefs(default))
        merged.update(types)
        try:
            store.register(merged)
        except Exception as error:      # a definition rosbags' code generator refuses
            raise RosbagsError("cannot use the recording's message definitions: %s" % _one_line(error))
        self._fielddefs = _fielddefs(store)
        self._decode = store.deserialize_cdr if ros2 else store.deserialize_ros1

    def knows(self, type_name):
        return full_type(type_name) in self._fielddefs

    def fields(self, type_name):
        """[(name, kind, detail)] of a type (see lidar_sweep.msgpath), None for an unknown type."""
        entry = self._fielddefs.get(full_type(type_name))
        if entry is None:
            return None
        out = []
        for name, (nodetype, detail) in entry[1]:
            out.append((name,) + self._node(nodetype, detail))
        return out

    def _node(self, nodetype, detail):
        kind = _KINDS.get(int(nodetype), "base")
        if kind == "base":
            return kind, detail[0] if isinstance(detail, tuple) else detail
        if kind == "name":
            return kind, detail
        element, _ = detail
        return kind, self._node(*element)

    def decode(self, raw, type_name):
        return self._decode(bytes(raw), full_type(type_name))


def _fielddefs(store):
    """A Typestore's type table: ``fielddefs`` from rosbags 0.10, ``FIELDDEFS`` in 0.9."""
    table = getattr(store, "fielddefs", None)
    return store.FIELDDEFS if table is None else table


def definition_of(msgdef):
    """(text, "msg"|"idl") of a rosbags connection's message definition: a MessageDefinition from rosbags 0.10,
    a plain string (nearly always .msg text) in 0.9."""
    if isinstance(msgdef, str):
        text = msgdef
        idl = text.lstrip().startswith("=" * 10) and "IDL:" in text[:200] or re.search(
            r"^\s*module\s+\w+\s*\{", text, re.M) is not None
        return text, "idl" if idl else "msg"
    text = getattr(msgdef, "data", "") or ""
    return text, "idl" if "IDL" in str(getattr(msgdef, "format", "")) else "msg"


def _one_line(error):
    """An error's text on one line (YAML's and sqlite's messages run over several)."""
    return " ".join(str(error).split())


def _rosbags_version():
    try:
        from importlib.metadata import version
        return tuple(int(part) for part in re.findall(r"\d+", version("rosbags"))[:2])
    except Exception:           # no metadata for it: take it for the oldest
        return (0, 0)


def _check_metadata(path, metadata):
    """RosbagsError, in one line, where metadata.yaml is not YAML or lacks the shape rosbags' reader takes for
    granted (it raised TypeErrors, or took a file name given as text for a list of one-letter names)."""
    import yaml
    try:
        with open(metadata, "rb") as stream:
            document = yaml.safe_load(stream)
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as error:
        raise RosbagsError("%s: cannot read the rosbag2 recording's metadata.yaml: %s" % (path, _one_line(error)))
    info = document.get("rosbag2_bagfile_information") if isinstance(document, dict) else None
    if not isinstance(info, dict):
        raise RosbagsError("%s: metadata.yaml has no rosbag2_bagfile_information mapping: not a rosbag2 "
                           "recording's" % path)

    def refuse(what):
        raise RosbagsError("%s: metadata.yaml: %s" % (path, what))
    files = info.get("relative_file_paths")
    if files is not None and not (isinstance(files, list) and all(isinstance(f, str) for f in files)):
        refuse("relative_file_paths must be a list of file names, not %r" % (files,))
    for entry in info.get("topics_with_message_count") or []:
        topic = entry.get("topic_metadata") if isinstance(entry, dict) else None
        name = topic.get("name") if isinstance(topic, dict) else None
        count = entry.get("message_count") if isinstance(entry, dict) else None
        if not isinstance(name, str):
            refuse("a topic without a name (topics_with_message_count: %r)" % (entry,))
        if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 0):
            refuse("topic %s: message_count must be a whole number, not %r" % (name, count))


class Connection(NamedTuple):
    id: int
    topic: str
    type: str
    md5sum: str
    definition: str = ""
    definition_format: str = "msg"


def is_rosbag2(path):
    """True for a rosbag2 recording: its folder, its metadata.yaml or one of its .db3/.mcap files."""
    return bool(rosbag2_folder(path))


def rosbag2_folder(path):
    if os.path.isdir(path):
        return path if os.path.isfile(os.path.join(path, "metadata.yaml")) else None
    if os.path.basename(path) == "metadata.yaml" or path.endswith((".db3", ".mcap")):
        folder = os.path.dirname(os.path.abspath(path))
        return folder if os.path.isfile(os.path.join(folder, "metadata.yaml")) else None
    return None


class Rosbag2Reader:
    """A rosbag2 recording with BagReader's interface. Raises RosbagsError naming the problem."""

    format = "ros2"

    def __init__(self, path):
        _import()
        from pathlib import Path

        from rosbags.rosbag2 import Reader
        folder = rosbag2_folder(path)
        if folder is None:
            raise RosbagsError("%s: not a rosbag2 recording (no metadata.yaml beside it)" % path)
        self.path = path
        _check_metadata(path, os.path.join(folder, "metadata.yaml"))
        try:
            self._reader = Reader(Path(folder))
            self._reader.open()
        except Exception as error:      # rosbags' reader errors, sqlite3/mcap errors, missing files
            hint = ""
            if "version" in str(error) and "not supported" in str(error) and _rosbags_version() < (0, 10):
                hint = (" (rosbags 0.9, the last release for Python 3.8, reads rosbag2 metadata up to version 8; "
                        "recordings of ROS 2 Jazzy and later need rosbags >= 0.10 on Python >= 3.10)")
            raise RosbagsError("%s: cannot read the rosbag2 recording: %s%s" % (path, _one_line(error), hint))
        self.connections = {}
        self._native = {}
        for conn in self._reader.connections:
            text, form = definition_of(getattr(conn, "msgdef", None))
            self.connections[conn.id] = Connection(conn.id, conn.topic, plain_type(conn.msgtype),
                                                   getattr(conn, "digest", "") or "", text, form)
            self._native[conn.id] = conn
        count = int(getattr(self._reader, "message_count", 0) or 0)
        self.size = max(1, -(-count // BLOCK_MESSAGES))
        self.chunks = [None] * self.size      # for progress: one pseudo-chunk per block

    def close(self):
        self._reader.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def topics(self):
        return {c.topic: c.type for c in self.connections.values()}

    def connections_on(self, topic):
        return [c for c in self.connections.values() if c.topic == topic]

    def time_ordered(self, slack):
        return True      # rosbags yields rosbag2 messages in receive-time order

    def decoder(self):
        return Decoder(True, [(c.type, c.definition, c.definition_format) for c in self.connections.values()])

    def chunk_messages(self, connection_ids):
        """({connection id: [(receive time, CDR bytes), …]}, blocks done) per block of messages."""
        wanted = [self._native[i] for i in set(connection_ids)]
        messages = {conn.id: [] for conn in wanted}
        counts = {conn.id: 0 for conn in wanted}
        held, done = 0, 0
        try:
            for conn, stamp, raw in self._reader.messages(connections=wanted):
                if not isinstance(raw, (bytes, bytearray, memoryview)):
                    raw = b""            # text where the bytes belong (a damaged database): undecodable, counted
                messages[conn.id].append((stamp * 1e-9, raw))
                counts[conn.id] += 1
                held += 1
                if held >= BLOCK_MESSAGES:
                    done += 1
                    yield messages, done
                    messages = {c.id: [] for c in wanted}
                    held = 0
        except Exception as error:      # a corrupt database or mcap file
            raise RosbagsError("%s: cannot read a message: %s" % (self.path, _one_line(error)))
        # A damaged mcap file can end the reading early without an error: the metadata's counts tell.
        short = ["%s: %d of %d" % (conn.topic, counts[conn.id], conn.msgcount) for conn in wanted
                 if getattr(conn, "msgcount", 0) and counts[conn.id] < conn.msgcount]
        if short:
            raise RosbagsError("%s: the recording is damaged: fewer messages could be read than its metadata "
                               "lists (%s; or metadata.yaml and its storage files disagree on the topics)"
                               % (self.path, ", ".join(short)))
        yield messages, done + 1
