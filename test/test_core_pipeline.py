"""The ROS-free core end to end, without ROS (listed in core_tests.txt, so it also runs under Python 3.8 with
NumPy 1.17): the simulator's revolutions in, the assembler's passes out, on the scene's surfaces."""
import numpy as np
import pytest

from lidar_sweep import config as configuration
from lidar_sweep.assembler import SweepAssembler
from lidar_sweep.cloud import Cloud
from lidar_sweep.geometry import mount_from_config
from lidar_sweep.scene import load_scene, surface_error
from lidar_sweep.sim import Ld19Model, RigSimulator, ServoModel
from lidar_sweep.timing import ScanBatch

LAG = 0.05


@pytest.fixture(scope="module")
def recording():
    """14 s of the room scene, perpendicular mount, 1 cm range noise: (scene, ScanBatch, angle stamps, angles)."""
    scene = load_scene("room")
    mount = mount_from_config(configuration.validate({}))
    simulator = RigSimulator(scene, mount, Ld19Model(range_noise=0.01), ServoModel(lag=LAG), seed=2)
    revolutions = list(simulator.revolutions(14.0))
    batch = ScanBatch(
        np.array([r.t_end for r in revolutions]), np.array([r.ranges.size for r in revolutions]),
        np.zeros(len(revolutions)), np.array([r.angle_increment for r in revolutions]),
        np.array([r.time_increment for r in revolutions]), np.array([r.scan_time for r in revolutions]),
        np.concatenate([r.ranges for r in revolutions]).astype(np.float32),
        np.concatenate([r.intensities for r in revolutions]).astype(np.float32))
    times, angles = simulator.angle_samples(14.0)
    return scene, batch, times, angles


def assemble(recording, parts, **overrides):
    _, batch, times, angles = recording
    assembler = SweepAssembler(configuration.validate(dict({"scan_stamp": "end", "servo_lag": LAG}, **overrides)))
    passes = []
    for scans, samples in zip(np.array_split(np.arange(batch.size), parts),
                              np.array_split(np.arange(times.size), parts)):
        assembler.add_angles(times[samples], angles[samples])
        mask = np.zeros(batch.size, dtype=bool)
        mask[scans] = True
        assembler.add_scans(batch.select(mask))
        passes += assembler.process()
    return assembler, passes + assembler.process(final=True)


def test_simulated_sweeps_land_on_the_scene(recording):
    scene, batch, _, _ = recording
    assembler, passes = assemble(recording, parts=5)
    # -90..90 deg at 30 deg/s from -90: reversals at 6 and 12 s, so passes 0 (rising), 1 (falling), 2 (rising).
    assert [p.index for p in passes] == [0, 1, 2]
    assert assembler.scans["used"] == batch.size
    cloud = Cloud.concatenate(p.cloud for p in passes)
    assert cloud.size > 0.9 * batch.ranges.size
    error = surface_error(scene, cloud.points)
    assert error["rms"] < 0.02 and error["p95"] < 0.04      # the range noise (1 cm) and interpolation alone


def test_voxels_keep_the_surfaces_and_one_point_per_voxel(recording):
    scene, _, _, _ = recording
    _, passes = assemble(recording, parts=3, voxel_size=0.1)
    for p in passes:
        cells = np.floor(p.cloud.points / 0.1).astype(np.int64)
        assert np.unique(cells, axis=0).shape[0] == p.cloud.size       # a centroid lies in its own voxel
    cloud = Cloud.concatenate(p.cloud for p in passes)
    assert surface_error(scene, cloud.points)["rms"] < 0.05
