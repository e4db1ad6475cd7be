"""The fast bag reader against rosbag's own API, on bags the tests write and on the real recording."""
import numpy as np
import pytest
import rosbag

from lidar_sweep import bagread
from lidar_sweep.bagread import BagError, BagReader, decode_angles, decode_scans
from lidar_sweep.timing import ScanBatch

from bagtools import write_wall_bag


def read_all(path, topic_scans="/scan", topic_angles="/servo/angle", angle_type="lidar_sweep/ServoAngle"):
    batches, angle_times, angle_values = [], [], []
    with BagReader(str(path)) as reader:
        scans = [c.id for c in reader.connections_on(topic_scans)]
        angles = [c.id for c in reader.connections_on(topic_angles)]
        for messages, _ in reader.chunk_messages(scans + angles):
            for conn in scans:
                batches.append(decode_scans(messages[conn]).batch)
            for conn in angles:
                t, v, _ = decode_angles(messages[conn], angle_type)
                angle_times.append(t)
                angle_values.append(v)
    times = np.concatenate(angle_times) if angle_times else np.zeros(0)
    values = np.concatenate(angle_values) if angle_values else np.zeros(0)
    return ScanBatch.concatenate(batches), times, values


@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_reader_matches_rosbag(tmp_path, compression):
    path = tmp_path / "wall.bag"
    write_wall_bag(str(path), duration=8.0, compression=compression)
    batch, times, values = read_all(path)
    with rosbag.Bag(str(path)) as bag:
        scans = [m.message for m in bag.read_messages(topics=["/scan"])]
        angles = [m.message for m in bag.read_messages(topics=["/servo/angle"])]
    assert batch.size == len(scans) > 70
    np.testing.assert_array_equal(batch.counts, [len(s.ranges) for s in scans])
    np.testing.assert_array_equal(batch.ranges, np.concatenate([np.asarray(s.ranges, np.float32) for s in scans]))
    np.testing.assert_allclose(batch.stamp, [s.header.stamp.to_sec() for s in scans], rtol=0, atol=1e-9)
    np.testing.assert_allclose(batch.angle_increment, [s.angle_increment for s in scans], rtol=1e-7)
    np.testing.assert_allclose(batch.time_increment, [s.time_increment for s in scans], rtol=1e-7)
    np.testing.assert_allclose(times, [a.header.stamp.to_sec() for a in angles], rtol=0, atol=1e-9)
    np.testing.assert_allclose(values, [a.angle for a in angles], rtol=1e-7)


def test_unstamped_angles_take_the_receive_time(tmp_path):
    path = tmp_path / "student.bag"
    write_wall_bag(str(path), duration=4.0, angle_type="uint16")
    _, times, values = read_all(path, angle_type="std_msgs/UInt16")
    with rosbag.Bag(str(path)) as bag:
        expected = [(m.timestamp.to_sec(), m.message.data) for m in bag.read_messages(topics=["/servo/angle"])]
    np.testing.assert_allclose(times, [e[0] for e in expected], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(values, [e[1] for e in expected])


def test_real_recording_matches_rosbag(real_bag):
    batch, _, _ = read_all(real_bag)
    with rosbag.Bag(str(real_bag)) as bag:
        scans = [m.message for m in bag.read_messages(topics=["/scan"])]
    assert batch.size == len(scans) == 597
    assert len(set(batch.counts.tolist())) > 5       # the beam count changes
    np.testing.assert_array_equal(batch.ranges, np.concatenate([np.asarray(s.ranges, np.float32) for s in scans]))
    np.testing.assert_array_equal(batch.intensities,
                                  np.concatenate([np.asarray(s.intensities, np.float32) for s in scans]))


def messages_both_ways(path, topics, monkeypatch):
    """Each chunk's messages of ``topics`` read through the chunks' index and record by record (the index left
    out), and how many chunks the indexed reading parsed record by record and how many it read at all."""
    parsed, read = [0], [0]
    parse, read_chunk = bagread._chunk_messages, BagReader._read_chunk

    def counting_parse(*args):
        parsed[0] += 1
        return parse(*args)

    def counting_read(self, position):
        read[0] += 1
        return read_chunk(self, position)

    monkeypatch.setattr(bagread, "_chunk_messages", counting_parse)
    monkeypatch.setattr(BagReader, "_read_chunk", counting_read)
    with BagReader(str(path)) as reader:
        ids = [c.id for c in reader.connections.values() if c.topic in topics]
        indexed = [messages for messages, _ in reader.chunk_messages(ids)]
        counts = parsed[0], read[0], len(reader.chunks)
        reader.chunk_counts = {}
        by_record = [messages for messages, _ in reader.chunk_messages(ids)]
    return indexed, by_record, counts


@pytest.mark.parametrize("compression", ["none", "bz2"])
def test_indexed_reading_gives_the_records_messages_and_skips_chunks_without_them(tmp_path, monkeypatch,
                                                                                  compression):
    """The chunks' index data locate the wanted messages (rosbag's Python writer: op, conn, time): the same as
    parsing every record; a chunk of other topics only (a camera's) is not read at all."""
    import rospy
    from std_msgs.msg import String

    def camera(bag):
        for k in range(60):      # about 2 MB of another topic in a row, between the sweep's messages
            bag.write("/camera", String("x" * 40000), rospy.Time.from_sec(1e9 + 0.01 * k))
    path = tmp_path / "wall.bag"
    write_wall_bag(str(path), duration=8.0, compression=compression, extra=camera)
    indexed, by_record, (parsed, read, chunks) = messages_both_ways(path, ("/scan", "/servo/angle"), monkeypatch)
    assert indexed == by_record
    assert sum(len(m) for chunk in indexed for m in chunk.values()) > 400
    assert parsed == 0
    assert read < chunks


def test_indexed_reading_of_a_rosbag_record_recording(real_bag, monkeypatch):
    """The real recording was made by rosbag record (C++), whose message records put conn before op: both
    ways read it alike, and the index is used for every chunk."""
    indexed, by_record, (parsed, read, chunks) = messages_both_ways(real_bag, ("/scan", "/tf"), monkeypatch)
    assert indexed == by_record
    assert sum(len(chunk[c]) for chunk in indexed for c in chunk) > 597
    assert parsed == 0 and read == chunks


@pytest.mark.parametrize("damage", ["offset", "header"])
def test_an_index_that_disagrees_with_the_records_is_not_trusted(tmp_path, monkeypatch, damage):
    """Index entries pointing at the wrong bytes, or index data records that are not what the format puts after
    a chunk: the chunk is parsed record by record and gives its messages as they are."""
    path = tmp_path / "wall.bag"
    write_wall_bag(str(path), duration=4.0)
    data = bytearray(path.read_bytes())
    with BagReader(str(path)) as reader:
        scan = reader.connections_on("/scan")[0].id
        position = reader.chunks[0][0]
        reader._read_chunk(position)
        index_at = reader._file.tell()
    # The first index data record after the chunk: shift its first entry's offset by one byte, or make its
    # header's first field length absurd.
    header_length = int.from_bytes(data[index_at:index_at + 4], "little")
    first_entry = index_at + 4 + header_length + 4
    if damage == "offset":
        offset = int.from_bytes(data[first_entry + 8:first_entry + 12], "little")
        data[first_entry + 8:first_entry + 12] = (offset + 1).to_bytes(4, "little")
    else:
        data[index_at + 4:index_at + 8] = (10 ** 6).to_bytes(4, "little")
    bad = tmp_path / "shifted.bag"
    bad.write_bytes(bytes(data))
    indexed, by_record, (parsed, _, _) = messages_both_ways(bad, ("/scan", "/servo/angle"), monkeypatch)
    assert indexed == by_record and parsed == 1
    expected, _, _ = messages_both_ways(path, ("/scan", "/servo/angle"), monkeypatch)
    assert indexed == expected and len(indexed[0][scan]) > 10


def test_not_a_bag(tmp_path):
    path = tmp_path / "notes.bag"
    path.write_text("hello, I am not a bag\n")
    with pytest.raises(BagError, match="not a rosbag file"):
        BagReader(str(path))


def test_missing_file(tmp_path):
    with pytest.raises(BagError, match="cannot open"):
        BagReader(str(tmp_path / "absent.bag"))


def test_truncated_bag(tmp_path):
    path = tmp_path / "wall.bag"
    write_wall_bag(str(path), duration=4.0)
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(BagError, match="truncated"):
        BagReader(str(cut))


def test_unindexed_bag(tmp_path):
    path = tmp_path / "open.bag"
    bag = rosbag.Bag(str(path), "w")
    from std_msgs.msg import UInt16
    bag.write("/servo/angle", UInt16(3))
    bag.flush()
    # Copy the file as it is while the recorder still has it open: no index yet.
    copy = tmp_path / "copy.bag"
    copy.write_bytes(path.read_bytes())
    bag.close()
    with pytest.raises(BagError, match="unindexed|truncated"):
        BagReader(str(copy))


def test_corrupt_chunk_is_reported(tmp_path):
    path = tmp_path / "wall.bag"
    write_wall_bag(str(path), duration=4.0, compression="bz2")
    data = bytearray(path.read_bytes())
    with BagReader(str(path)) as reader:
        position = reader.chunks[0][0]
    for i in range(position + 200, position + 400):
        data[i] ^= 0x5A
    bad = tmp_path / "bad.bag"
    bad.write_bytes(bytes(data))
    with BagReader(str(bad)) as reader:
        with pytest.raises(BagError, match="corrupt chunk"):
            for _ in reader.chunk_messages(list(reader.connections)):
                pass


def test_decode_scans_drops_bad_scans_with_reasons():
    from io import BytesIO

    from sensor_msgs.msg import LaserScan

    def encoded(ranges, intensities):
        scan = LaserScan(ranges=ranges, intensities=intensities, angle_increment=0.1, time_increment=0.001)
        buffer = BytesIO()
        scan.serialize(buffer)
        return (0.0, buffer.getvalue())

    chunk = decode_scans([encoded([], []), encoded([1.0, 2.0], [5.0]), encoded([1.0, 2.0], []),
                          encoded([1.0], [3.0]), (0.0, b"\x01\x02")])
    assert chunk.batch.size == 2
    np.testing.assert_array_equal(chunk.batch.intensities, [0.0, 0.0, 3.0])
    assert chunk.dropped == {"no beams": 1, "ranges and intensities of different lengths": 1,
                             "malformed message": 1}


def test_transforms_decoded_as_rows_are_those_decoded_one_by_one(monkeypatch):
    """decode_transforms takes runs of one-transform messages of one length and the same frames as rows of one
    array: on a mix (two odometry publishers interleaved, a frame name of the same length, messages of two
    transforms, repeated stamps) it gives what genpy reads, and what the message-by-message decoder gives,
    in the messages' order."""
    import io

    import rospy
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage

    from lidar_sweep import bagread

    rng = np.random.default_rng(7)

    def transform(parent, child, stamp):
        msg = TransformStamped()
        msg.header.frame_id, msg.child_frame_id = parent, child
        msg.header.stamp = rospy.Time.from_sec(stamp)
        msg.header.seq = int(rng.integers(0, 1000))
        t, r = msg.transform.translation, msg.transform.rotation
        t.x, t.y, t.z, r.x, r.y, r.z, r.w = (float(v) for v in rng.normal(size=7))
        return msg

    messages = []
    for k in range(60):
        stamp = 100.0 + 0.02 * (k // 2)          # every stamp twice: the later sample must stay later
        links = [("odom", "base_link")] if k % 3 else [("odom", "base_lonk")]      # same length, other child
        if k % 7 == 0:
            links.append(("base_link", "wheel"))  # two transforms in one message
        if k % 5 == 0:
            links = [("map", "odom")]
        buffer = io.BytesIO()
        TFMessage([transform(p, c, stamp) for p, c in links]).serialize(buffer)
        messages.append((200.0 + k, buffer.getvalue()))
    uniform = []
    decode_uniform = bagread._decode_uniform
    monkeypatch.setattr(bagread, "_decode_uniform", lambda *args: uniform.append(decode_uniform(*args)) or uniform[-1])
    rows = bagread.decode_transforms(messages, receive_times=True)
    # odom -> base_link and odom -> base_lonk (one length: tried together, then each), map -> odom
    assert uniform.count(True) == 3 and uniform.count(False) == 1, uniform
    monkeypatch.setattr(bagread, "UNIFORM_TRANSFORMS", 10 ** 9)
    one_by_one = bagread.decode_transforms(messages, receive_times=True)
    expected = {}
    for received, data in messages:
        for tf in TFMessage().deserialize(data).transforms:
            t, r = tf.transform.translation, tf.transform.rotation
            expected.setdefault((tf.header.frame_id, tf.child_frame_id), []).append(
                (tf.header.stamp.to_sec(), t.x, t.y, t.z, r.x, r.y, r.z, r.w, received))
    assert sorted(rows) == sorted(one_by_one) == sorted(expected)
    for link, samples in expected.items():
        samples = np.array(samples)
        for decoded in (rows[link], one_by_one[link]):
            times, translations, rotations, receive = decoded
            np.testing.assert_allclose(times, samples[:, 0], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(np.hstack([translations, rotations]), samples[:, 1:8])
            np.testing.assert_array_equal(receive, samples[:, 8])
        for a, b in zip(rows[link], one_by_one[link]):
            np.testing.assert_array_equal(a, b)
