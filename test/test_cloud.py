"""Cloud layout: PointCloud2 round trip through sensor_msgs' own reader, PLY/PCD files written whole."""
import os
import subprocess

import numpy as np
import pytest
from sensor_msgs import point_cloud2

from lidar_sweep.cloud import POINT_DTYPE, Cloud
from lidar_sweep.cloud_io import CloudStream, OutputError, read_cloud, render_preview, write_cloud
from lidar_sweep.rosmsg import cloud_to_msg, msg_to_cloud


def sample_cloud(n=1000, seed=0):
    rng = np.random.default_rng(seed)
    return Cloud(rng.uniform(-5, 5, (n, 3)), rng.uniform(0, 255, n).astype(np.float32),
                 1700000000.25 + np.sort(rng.uniform(0, 6, n)), "sweep_base")


def test_pointcloud2_round_trip_through_read_points():
    cloud = sample_cloud()
    msg = cloud_to_msg(cloud)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "t"]
    assert msg.point_step == 20 and msg.width == cloud.size and msg.height == 1
    assert msg.header.frame_id == "sweep_base"
    assert abs(msg.header.stamp.to_sec() - cloud.times.min()) < 1e-6
    rows = np.array(list(point_cloud2.read_points(msg, field_names=("x", "y", "z", "intensity", "t"))))
    np.testing.assert_allclose(rows[:, :3], cloud.points, atol=1e-5)
    np.testing.assert_allclose(rows[:, 3], cloud.intensity)
    np.testing.assert_allclose(rows[:, 4], cloud.times - cloud.times.min(), atol=1e-6)
    back = msg_to_cloud(msg)
    np.testing.assert_allclose(back.times, cloud.times, atol=1e-6)


def test_structured_layout_is_float32_fields():
    assert POINT_DTYPE.names == ("x", "y", "z", "intensity", "t")
    assert POINT_DTYPE.itemsize == 20


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_files_round_trip(tmp_path, suffix):
    cloud = sample_cloud()
    path = str(tmp_path / ("cloud" + suffix))
    write_cloud(path, cloud)
    back = read_cloud(path, stamp=cloud.stamp)
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-5)
    np.testing.assert_allclose(back.intensity, cloud.intensity)
    np.testing.assert_allclose(back.times, cloud.times, atol=1e-6)
    assert os.listdir(str(tmp_path)) == ["cloud" + suffix]      # no temporary file left behind


def test_bad_output_paths_are_refused_before_writing(tmp_path):
    with pytest.raises(OutputError, match="must end in"):
        write_cloud(str(tmp_path / "cloud.xyz"), sample_cloud())
    with pytest.raises(OutputError, match="does not exist"):
        write_cloud(str(tmp_path / "nowhere" / "cloud.ply"), sample_cloud())
    assert os.listdir(str(tmp_path)) == []


def test_preview_is_rendered(tmp_path):
    path = str(tmp_path / "preview.png")
    render_preview(path, sample_cloud(5000), width=320, height=240)
    from PIL import Image
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape == (240, 320, 3)
    # Something was drawn on the white background, in the height colours.
    coloured = (np.abs(image.astype(int) - 255).sum(axis=2) > 60).mean()
    assert 0.01 < coloured < 0.9
    with pytest.raises(OutputError, match="empty"):
        render_preview(str(tmp_path / "empty.png"), Cloud(np.zeros((0, 3)), np.zeros(0, np.float32),
                                                          np.zeros(0)))


def pcl_tool(name):
    import shutil
    path = shutil.which(name)
    if path is None:
        pytest.skip("%s is absent (Debian's pcl-tools, in apt-packages.txt)" % name)
    return path


def test_file_layout_is_the_design_s(tmp_path):
    # DESIGN.md, Clouds: float32 x, y, z, intensity, t (seconds after the stamp), little-endian, in that order.
    cloud = sample_cloud(7)
    for suffix in (".ply", ".pcd"):
        path = tmp_path / ("c" + suffix)
        write_cloud(str(path), cloud)
        data = path.read_bytes()
        end = data.index(b"end_header\n" if suffix == ".ply" else b"DATA binary\n")
        header = data[:end].decode("ascii")
        body = np.frombuffer(data[end:].split(b"\n", 1)[1], dtype=POINT_DTYPE)
        assert ("property float x\nproperty float y\nproperty float z\nproperty float intensity\n"
                "property float t\n" in header) if suffix == ".ply" else ("FIELDS x y z intensity t\n" in header)
        assert ("format binary_little_endian 1.0" in header) if suffix == ".ply" else ("TYPE F F F F F" in header)
        assert "stamp %.9f frame_id sweep_base" % cloud.stamp in header
        np.testing.assert_array_equal(body, cloud.structured())


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_empty_cloud_is_a_valid_file(tmp_path, suffix):
    from lidar_sweep.cloud import empty_cloud
    path = str(tmp_path / ("empty" + suffix))
    write_cloud(path, empty_cloud())
    assert read_cloud(path).size == 0
    # PCL opens it too and finds no point.
    tool = pcl_tool("pcl_ply2pcd" if suffix == ".ply" else "pcl_pcd2ply")
    result = subprocess.run([tool, path, str(tmp_path / ("pcl" + (".pcd" if suffix == ".ply" else ".ply")))],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True, timeout=60)
    assert result.returncode == 0 and ": 0 points]" in result.stdout, result.stdout


@pytest.mark.parametrize("suffix, tool, other", [(".ply", "pcl_ply2pcd", ".pcd"), (".pcd", "pcl_pcd2ply", ".ply")])
def test_pcl_reads_every_field(tmp_path, suffix, tool, other):
    # A second reader: PCL converts our file to the other format; Open3D reads PCL's file back.
    cloud = sample_cloud(5000, seed=3)
    ours = str(tmp_path / ("ours" + suffix))
    write_cloud(ours, cloud)
    theirs = str(tmp_path / ("pcl" + other))
    result = subprocess.run([pcl_tool(tool), ours, theirs], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            universal_newlines=True, timeout=60)
    assert result.returncode == 0, result.stdout
    assert "%d points]" % cloud.size in result.stdout and "Available dimensions: x y z intensity t" in result.stdout
    back = read_cloud(theirs, stamp=cloud.stamp)
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-5)
    np.testing.assert_allclose(back.intensity, cloud.intensity)
    np.testing.assert_allclose(back.times, cloud.times, atol=1e-6)


def streamed(path, parts):
    """The file CloudStream writes of ``parts`` (Clouds, added in this order), committed at ``path``."""
    stream = CloudStream(str(path))
    for part in parts:
        stream.add(part)
    stream.stage().commit()
    return path.read_bytes()


# Part sizes whose running count crosses 10, 100, 1000 and 10000: the header grows a digit each time, and the
# points already written must move up.
STREAM_PARTS = (1, 8, 1, 95, 900, 3, 9000, 0, 2500)


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("order", ["time order", "shuffled"])
def test_streamed_file_is_the_whole_cloud_s(tmp_path, monkeypatch, suffix, order):
    monkeypatch.setattr(CloudStream, "MOVE", 4096)      # the points are moved in several blocks
    monkeypatch.setattr(CloudStream, "BLOCK", 1000)     # and restamped in several
    cloud = sample_cloud(sum(STREAM_PARTS), seed=3)
    bounds = np.cumsum((0,) + STREAM_PARTS)
    parts = [Cloud(cloud.points[a:b], cloud.intensity[a:b], cloud.times[a:b], cloud.frame_id)
             for a, b in zip(bounds[:-1], bounds[1:])]
    if order == "shuffled":
        # Later parts hold earlier points: the stamp moves after points were written against the first one.
        parts = [parts[i] for i in (5, 2, 8, 0, 3, 7, 1, 6, 4)]
    whole = tmp_path / ("whole" + suffix)
    write_cloud(str(whole), Cloud.concatenate(parts))
    assert streamed(tmp_path / ("streamed" + suffix), parts) == whole.read_bytes()
    assert sorted(os.listdir(str(tmp_path))) == ["streamed" + suffix, "whole" + suffix]   # no spool left


def test_streamed_empty_cloud_is_the_empty_file(tmp_path):
    whole = tmp_path / "whole.ply"
    write_cloud(str(whole), Cloud(np.zeros((0, 3)), np.zeros(0, np.float32), np.zeros(0)))
    assert streamed(tmp_path / "streamed.ply", []) == whole.read_bytes()
