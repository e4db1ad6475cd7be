"""LD19 packet parser: CRC, hand-built packets, garbage, flipped bits, truncation, reads split anywhere."""
import struct

import numpy as np
import pytest

from lidar_sweep import ld19


def hand_packet(speed, start, points, end, timestamp):
    """A packet built with struct, independently of ld19.encode_packets."""
    body = struct.pack("<BBHH", 0x54, 0x2C, speed, start)
    for distance, intensity in points:
        body += struct.pack("<HB", distance, intensity)
    body += struct.pack("<HH", end, timestamp)
    return body + bytes([ld19.crc8(body)])


def some_packets(count, seed=0):
    """count consecutive, valid packets with varied contents (as bytes), and their fields."""
    rng = np.random.RandomState(seed)
    starts = (np.arange(count) * 960 + 35000) % 36000
    dist = rng.randint(0, 12000, (count, 12))
    inten = rng.randint(0, 256, (count, 12))
    ts = (np.arange(count) * 3 + 29990) % 30000
    data = ld19.encode_packets(3600, starts, dist, inten, (starts + 880) % 36000, ts)
    return data, starts, dist, inten, ts


def decoded(batches):
    """Concatenate decoded batches into comparable arrays."""
    batches = [b for b in batches if b.size]
    if not batches:
        return np.zeros(0), np.zeros((0, 12)), np.zeros((0, 12)), np.zeros(0)
    return (np.concatenate([b.start_angle for b in batches]), np.concatenate([b.distance for b in batches]),
            np.concatenate([b.intensity for b in batches]), np.concatenate([b.timestamp for b in batches]))


def test_crc_check_value_and_table():
    assert ld19.crc8(b"123456789") == 0xC3
    # The manufacturer's table begins so.
    assert ld19.CRC_TABLE[:4].tolist() == [0x00, 0x4D, 0x9A, 0xD7]
    rows = np.random.RandomState(1).randint(0, 256, (50, 46)).astype(np.uint8)
    assert ld19.crc8_rows(rows).tolist() == [ld19.crc8(r.tobytes()) for r in rows]


def test_hand_built_packet_decodes_with_wrapping_angles():
    points = [(100 * i + 1, 20 * i + 3) for i in range(12)]
    packet = hand_packet(3612, 35500, points, 400, 29999)  # 355.00 deg to 4.00 deg: across the wrap
    assert ld19.encode_packets(3612, [35500], [[p[0] for p in points]], [[p[1] for p in points]], [400],
                               [29999]) == packet
    parser = ld19.Ld19Parser()
    batch = parser.feed(packet, 10.0)
    assert batch.size == 1 and parser.crc_errors == 0 and parser.skipped_bytes == 0
    assert batch.speed[0] == 3612 and batch.timestamp[0] == 29999
    assert batch.start_angle[0] == pytest.approx(355.0) and batch.end_angle[0] == pytest.approx(4.0)
    assert batch.distance[0].tolist() == [p[0] for p in points]
    assert batch.intensity[0].tolist() == [p[1] for p in points]
    expected = np.mod(355.0 + np.arange(12) * 9.0 / 11.0, 360.0)
    np.testing.assert_allclose(batch.point_angles()[0], expected, atol=1e-9)
    assert batch.point_angles()[0][-1] == pytest.approx(4.0)
    assert batch.arrival[0] == pytest.approx(10.0)  # the packet ends the read


def test_arrival_bound_counts_line_time_of_later_bytes():
    data = some_packets(3)[0]
    batch = ld19.Ld19Parser().feed(data, 5.0)
    np.testing.assert_allclose(5.0 - batch.arrival, [2 * 47 * ld19.BYTE_TIME, 47 * ld19.BYTE_TIME, 0.0])


def test_header_bytes_inside_data_are_not_errors():
    points = [(0x2C54, 0x54)] + [(0x542C, 0x2C)] * 11  # 0x54 0x2C all through the payload
    packet = hand_packet(3600, 100, points, 980, 7)
    parser = ld19.Ld19Parser()
    batch = parser.feed(packet * 3)
    assert batch.size == 3 and parser.crc_errors == 0 and parser.skipped_bytes == 0


def test_garbage_between_packets_is_skipped_and_counted():
    data, starts, dist, _, _ = some_packets(6)
    rng = np.random.RandomState(2)
    junk = [bytes(rng.randint(0, 256, 30).astype(np.uint8)), b"\x54\x2c" + bytes(60), b"\x54", b"\x2c\x54\x54"]
    stream = b""
    for k in range(6):
        stream += junk[k % len(junk)] + data[47 * k:47 * (k + 1)]
    stream += b"\x54\x2c\x01"  # a truncated tail that will never complete
    parser = ld19.Ld19Parser()
    got = decoded([parser.feed(stream)])
    np.testing.assert_allclose(got[0], starts / 100.0)
    np.testing.assert_array_equal(got[1], dist)
    # The fake header with 60 zero bytes after it is complete and fails the CRC; the tail is kept, not skipped.
    assert parser.crc_errors >= 1
    assert parser.skipped_bytes == len(stream) - 6 * 47 - 3
    assert parser.packets == 6


def test_flipped_bits_reject_only_the_damaged_packets():
    data, starts, _, _, _ = some_packets(20, seed=3)
    damaged = bytearray(data)
    hit = [2, 7, 8, 15]
    rng = np.random.RandomState(4)
    for k in hit:
        byte = 47 * k + rng.randint(2, 47)  # anywhere after the header, the CRC byte included
        damaged[byte] ^= 1 << rng.randint(0, 8)
    parser = ld19.Ld19Parser()
    got = decoded([parser.feed(bytes(damaged))])
    keep = [k for k in range(20) if k not in hit]
    np.testing.assert_allclose(got[0], starts[keep] / 100.0)
    assert parser.crc_errors == len(hit)
    assert parser.skipped_bytes == 47 * len(hit)


def test_truncated_packet_is_dropped_and_the_next_one_found():
    data, starts, _, _, _ = some_packets(4, seed=5)
    for cut in (1, 2, 3, 20, 46):
        stream = data[:47] + data[47:47 + cut] + data[94:]  # packet 1 cut short after `cut` bytes
        parser = ld19.Ld19Parser()
        got = decoded([parser.feed(stream)])
        np.testing.assert_allclose(got[0], starts[[0, 2, 3]] / 100.0)
        assert parser.skipped_bytes == cut


def test_reads_split_at_every_offset_give_the_same_packets():
    data = some_packets(4, seed=6)[0]
    stream = b"\x00\x54" + data[:100] + b"\x54\x2c\x99" + data[100:]  # a broken packet and garbage inside
    whole = decoded([ld19.Ld19Parser().feed(stream)])
    assert len(whole[0]) == 3
    for cut in range(len(stream) + 1):
        parser = ld19.Ld19Parser()
        got = decoded([parser.feed(stream[:cut]), parser.feed(stream[cut:])])
        for a, b in zip(got, whole):
            np.testing.assert_array_equal(a, b)
    parser = ld19.Ld19Parser()
    got = decoded([parser.feed(stream[i:i + 1]) for i in range(len(stream))])
    for a, b in zip(got, whole):
        np.testing.assert_array_equal(a, b)
    assert parser.bytes_in == len(stream)


def test_random_chunking_of_a_long_stream():
    data, starts, _, _, _ = some_packets(300, seed=7)
    rng = np.random.RandomState(8)
    cuts = np.sort(rng.randint(0, len(data), 120))
    parser = ld19.Ld19Parser()
    got = decoded([parser.feed(c) for c in np.split(np.frombuffer(data, np.uint8), cuts)])
    np.testing.assert_allclose(got[0], starts / 100.0)
    assert parser.crc_errors == 0 and parser.skipped_bytes == 0


def test_random_bytes_yield_no_packets():
    noise = np.random.RandomState(9).randint(0, 256, 400000).astype(np.uint8).tobytes()
    parser = ld19.Ld19Parser()
    count = sum(parser.feed(noise[i:i + 4096]).size for i in range(0, len(noise), 4096))
    assert count == 0 and parser.packets == 0
    assert parser.skipped_bytes >= len(noise) - 47
    # A valid packet after the noise is still found.
    good = some_packets(1)[0]
    assert parser.feed(good).size == 1
