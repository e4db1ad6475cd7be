"""The assembler on recordings with an analytic truth (an off-centre box room, so signs show in x, y and z)."""
import math

import numpy as np
import pytest

from lidar_sweep import config as configuration
from lidar_sweep.assembler import NO_ANGLE, SweepAssembler
from lidar_sweep.cloud import Cloud

from bagtools import BOX, write_wall_bag
from test_bagread import read_all


def assemble(batch, times, values, chunks=1, streaming=True, **overrides):
    config = configuration.validate(dict({"scan_stamp": "end"}, **overrides))
    assembler = SweepAssembler(config, streaming=streaming)
    passes = []
    scan_parts = np.array_split(np.arange(batch.size), chunks)
    angle_parts = np.array_split(np.arange(times.size), chunks)
    for scans, angles in zip(scan_parts, angle_parts):
        assembler.add_angles(times[angles], values[angles])
        mask = np.zeros(batch.size, dtype=bool)
        mask[scans] = True
        assembler.add_scans(batch.select(mask))
        passes += assembler.process()
    passes += assembler.process(final=True)
    return assembler, passes


@pytest.fixture(scope="module")
def wall(tmp_path_factory):
    path = tmp_path_factory.mktemp("wall") / "wall.bag"
    write_wall_bag(str(path), duration=20.0, lag=0.04, scene="box")
    return read_all(path)


def box_rms(cloud):
    return float(np.sqrt(np.mean(BOX.distance(cloud.points) ** 2)))


def test_points_lie_on_the_wall_with_the_true_lag(wall):
    _, passes = assemble(*wall, servo_lag=0.04)
    cloud = Cloud.concatenate(p.cloud for p in passes)
    assert cloud.size > 0.99 * wall[0].ranges.size     # a closed box: every beam with an angle makes a point
    # Only interpolation between 50 Hz samples of a triangle sweep (and float32) separates these from the walls.
    assert box_rms(cloud) < 1e-3
    np.testing.assert_allclose(cloud.points.min(axis=0), BOX.low, atol=0.01)
    np.testing.assert_allclose(cloud.points.max(axis=0), BOX.high, atol=0.01)


def test_a_wrong_lag_spreads_the_wall(wall):
    _, passes = assemble(*wall, servo_lag=0.0)
    cloud = Cloud.concatenate(p.cloud for p in passes)
    assert box_rms(cloud) > 5e-3


def test_passes_split_at_reversals(wall):
    assembler, passes = assemble(*wall, servo_lag=0.04)
    # ±60° at 30°/s: reversals every 4 s from t = 2 s.
    np.testing.assert_allclose(np.array(assembler.reversals) - 1700000000.0, [2, 6, 10, 14, 18], atol=0.05)
    assert [p.index for p in passes] == [0, 1, 2, 3, 4, 5]
    assert [p.complete for p in passes] == [False, True, True, True, True, False]
    for p in passes:
        if p.start is not None:
            assert p.cloud.times.min() - 0.04 >= p.start - 1e-9
        if p.end is not None:
            assert p.cloud.times.max() - 0.04 <= p.end + 1e-9
        assert abs(p.cloud.stamp - p.cloud.times.min()) < 1e-12


def test_incremental_feeding_gives_the_same_points(wall):
    _, whole = assemble(*wall, servo_lag=0.04)
    _, pieces = assemble(*wall, chunks=37, servo_lag=0.04)
    assert [p.index for p in whole] == [p.index for p in pieces]
    for a, b in zip(whole, pieces):
        order_a, order_b = np.argsort(a.cloud.times, kind="stable"), np.argsort(b.cloud.times, kind="stable")
        np.testing.assert_allclose(a.cloud.points[order_a], b.cloud.points[order_b], atol=1e-5)


def test_a_recording_in_any_chunk_order_gives_the_same_points(wall):
    batch, times, values = wall
    _, streamed = assemble(batch, times, values, chunks=23, servo_lag=0.04)
    # Not streaming, fed scans and angles in reverse chunk order (as a bag whose topics were written one
    # after the other may come): the same passes and points.
    config = configuration.validate({"scan_stamp": "end", "servo_lag": 0.04})
    assembler = SweepAssembler(config, streaming=False, block_beams=50000)
    for part in reversed(np.array_split(np.arange(times.size), 7)):
        assembler.add_angles(times[part], values[part])
        assert assembler.process() == []
    for part in reversed(np.array_split(np.arange(batch.size), 5)):
        mask = np.zeros(batch.size, dtype=bool)
        mask[part] = True
        assembler.add_scans(batch.select(mask))
    collected = assembler.process(final=True)
    assert [p.index for p in collected] == [p.index for p in streamed]
    for a, b in zip(streamed, collected):
        order_a, order_b = np.argsort(a.cloud.times, kind="stable"), np.argsort(b.cloud.times, kind="stable")
        np.testing.assert_allclose(a.cloud.points[order_a], b.cloud.points[order_b], atol=1e-5)


def test_angles_out_of_order_are_sorted(wall):
    batch, times, values = wall
    order = np.random.default_rng(0).permutation(times.size)
    _, shuffled = assemble(batch, times[order], values[order], servo_lag=0.04)
    _, ordered = assemble(batch, times, values, servo_lag=0.04)
    assert sum(p.cloud.size for p in shuffled) == sum(p.cloud.size for p in ordered)


def test_beams_without_angles_are_dropped_not_extrapolated(wall):
    batch, times, values = wall
    keep = times < times[0] + 10.0
    assembler, passes = assemble(batch, times[keep], values[keep], servo_lag=0.04)
    cloud = Cloud.concatenate(p.cloud for p in passes)
    assert cloud.times.max() - 0.04 <= times[keep][-1] + 1e-9
    assert assembler.scans[NO_ANGLE] > 80
    assert assembler.beams["no servo angle"] > 0
    assert box_rms(cloud) < 1e-3


def test_a_gap_in_the_angles_drops_the_beams_inside_it(wall):
    batch, times, values = wall
    gap = (times > times[0] + 7.0) & (times < times[0] + 8.0)
    _, passes = assemble(batch, times[~gap], values[~gap], servo_lag=0.04, max_angle_gap=0.1)
    cloud = Cloud.concatenate(p.cloud for p in passes)
    lagged = cloud.times - 0.04 - times[0]
    assert not np.any((lagged > 7.0 + 0.02) & (lagged < 8.0 - 0.02))


def test_ranges_outside_limits_make_no_point(wall):
    _, passes = assemble(*wall, servo_lag=0.04, range_max=2.5)
    cloud = Cloud.concatenate(p.cloud for p in passes)
    assert np.linalg.norm(cloud.points, axis=1).max() <= 2.5 + 1e-6


def test_bearing_windows_and_voxels(wall):
    _, passes = assemble(*wall, servo_lag=0.04, keep_bearings=[[-20, 20]])
    cloud = Cloud.concatenate(p.cloud for p in passes)
    # Beam bearing −20…20° on the perpendicular mount is elevation: z/r = sin a.
    elevation = np.degrees(np.arcsin(cloud.points[:, 2] / np.linalg.norm(cloud.points, axis=1)))
    assert np.abs(elevation).max() <= 20.0 + 1e-3
    _, everything = assemble(*wall, servo_lag=0.04)
    _, voxelled = assemble(*wall, servo_lag=0.04, voxel_size=0.1)
    full, reduced = sum(p.cloud.size for p in everything), sum(p.cloud.size for p in voxelled)
    assert reduced < 0.9 * full
    for p in voxelled:     # centroids of 0.1 m voxels of a plane: never two within one voxel of each other
        keys = np.floor(p.cloud.points / 0.1).astype(int)
        assert len(np.unique(keys, axis=0)) >= 0.95 * p.cloud.size


def test_time_jump_reset_starts_over(wall):
    batch, times, values = wall
    config = configuration.validate({"scan_stamp": "end", "servo_lag": 0.04})
    assembler = SweepAssembler(config)
    assembler.add_angles(times, values)
    assembler.add_scans(batch)
    first = assembler.process(final=True)
    assembler.reset()
    assert assembler.reversals == [] and assembler.pending_scans == 0
    assembler.add_angles(times, values)
    assembler.add_scans(batch)
    again = assembler.process(final=True)
    assert [p.cloud.size for p in first] == [p.cloud.size for p in again]
    assert math.isclose(assembler.angle_at(times[10] + 0.04), values[10])


def listed_backwards(batch):
    """The same beams listed last-first, with negative angle and time increments and the stamp at beam 0 (as
    ld19_driver lists a clockwise sensor's beams counter-clockwise), for scan_stamp start."""
    from lidar_sweep.timing import ScanBatch, first_beam_times
    starts = np.cumsum(batch.counts) - batch.counts
    order = np.concatenate([np.arange(s + c - 1, s - 1, -1) for s, c in zip(starts, batch.counts)])
    span = (batch.counts - 1)
    return ScanBatch(first_beam_times(batch, "end") + span * batch.time_increment, batch.counts,
                     batch.angle_min + span * batch.angle_increment, -batch.angle_increment,
                     -batch.time_increment, batch.scan_time, batch.ranges[order], batch.intensities[order])


def test_beams_listed_in_reverse_time_order_give_the_same_points(wall):
    batch, times, values = wall
    reversed_batch = listed_backwards(batch)
    _, forward = assemble(batch, times, values, servo_lag=0.04)
    _, backward = assemble(reversed_batch, times, values, servo_lag=0.04, scan_stamp="start")
    assert [p.index for p in forward] == [p.index for p in backward]
    for a, b in zip(forward, backward):
        order_a, order_b = np.lexsort(a.cloud.points.T), np.lexsort(b.cloud.points.T)
        np.testing.assert_allclose(a.cloud.points[order_a], b.cloud.points[order_b], atol=1e-5)


@pytest.mark.parametrize("listing", ["forward", "backwards"])
def test_every_point_lies_in_the_pass_between_its_reversals(wall, listing):
    # The pass of a beam is looked up per scan, beam by beam only where a reversal cuts through the scan:
    # the scans a reversal cuts must split exactly there, whichever way their beams are listed.
    from lidar_sweep.timing import beam_time_span
    batch, times, values = wall
    lag = 0.04
    if listing == "backwards":
        batch, stamp = listed_backwards(batch), "start"
    else:
        stamp = "end"
    assembler, passes = assemble(batch, times, values, chunks=6, servo_lag=lag, scan_stamp=stamp)
    reversals = np.array(assembler.reversals)
    first, last = beam_time_span(batch, stamp)
    cut = [r for r in reversals if np.any((first - lag < r) & (r < last - lag))]
    assert len(cut) >= 3          # reversals inside scans, so the beam-by-beam lookup is exercised
    edges = np.concatenate([[-np.inf], reversals, [np.inf]])
    for sweep_pass in passes:
        lagged = sweep_pass.cloud.times - lag
        assert np.all(lagged >= edges[sweep_pass.index]) and np.all(lagged < edges[sweep_pass.index + 1])
    assert sum(p.cloud.size for p in passes) == assembler.beams["used"]
