"""Cloud files (PLY, PCD) and preview pictures through Open3D, each written whole or not at all.

Open3D is imported here only, and only when called: the live nodes never load it.
"""
import contextlib
import math
import os
import sys
import tempfile

import numpy as np

from lidar_sweep.cloud import Cloud

CLOUD_SUFFIXES = (".ply", ".pcd")
CEILING_CUT = 0.1   # fraction of the height range a preview leaves out at the top


class OutputError(Exception):
    """An output that cannot be written; the message names the file and the reason."""


def _open3d():
    try:
        import open3d
    except ImportError as error:  # pragma: no cover - depends on the machine
        raise OutputError("writing PLY/PCD files and previews needs Open3D (pip install open3d): %s" % error)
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


def check_output_path(path, suffixes):
    """Refuse early (before any work) an output whose suffix is unknown or whose folder does not exist."""
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in suffixes:
        raise OutputError("%s: the file name must end in %s" % (path, " or ".join(suffixes)))
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise OutputError("%s: folder %s does not exist" % (path, folder))
    if not os.access(folder, os.W_OK):
        raise OutputError("%s: folder %s is not writable" % (path, folder))
    return suffix


class AtomicPath:
    """A temporary name beside ``path`` with the same suffix; ``commit()`` renames it into place, leaving the
    context without committing removes it. So a reader never sees a half-written file."""

    def __init__(self, path):
        self.path = path
        suffix = os.path.splitext(path)[1]
        fd, self.temp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".part" + suffix,
                                         dir=os.path.dirname(os.path.abspath(path)))
        os.close(fd)

    def commit(self):
        os.replace(self.temp, self.path)
        self.temp = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.temp is not None and os.path.exists(self.temp):
            os.unlink(self.temp)
        return False


def write_cloud(path, cloud):
    """Write ``cloud`` to a binary PLY or PCD file (chosen by suffix) with float32 fields x, y, z,
    intensity, t. Raises OutputError."""
    check_output_path(path, CLOUD_SUFFIXES)
    o3d = _open3d()
    tensor_cloud = o3d.t.geometry.PointCloud()
    tensor_cloud.point.positions = o3d.core.Tensor(np.ascontiguousarray(cloud.points, dtype=np.float32))
    tensor_cloud.point.intensity = o3d.core.Tensor(np.asarray(cloud.intensity, dtype=np.float32).reshape(-1, 1))
    tensor_cloud.point.t = o3d.core.Tensor((cloud.times - cloud.stamp).astype(np.float32).reshape(-1, 1))
    with AtomicPath(path) as out:
        if not o3d.t.io.write_point_cloud(out.temp, tensor_cloud, write_ascii=False):
            raise OutputError("%s: Open3D could not write the cloud" % path)
        out.commit()


def read_cloud(path, stamp=0.0):
    """Read a PLY/PCD written by write_cloud back into a Cloud (times = stamp + t)."""
    o3d = _open3d()
    tensor_cloud = o3d.t.io.read_point_cloud(path)
    fields = tensor_cloud.point
    if "positions" not in fields:
        raise OutputError("%s: no points could be read" % path)
    points = fields["positions"].numpy().astype(np.float64)
    count = len(points)
    intensity = fields["intensity"].numpy().reshape(-1) if "intensity" in fields else np.zeros(count, np.float32)
    t = fields["t"].numpy().reshape(-1).astype(np.float64) if "t" in fields else np.zeros(count)
    return Cloud(points, intensity.astype(np.float32), stamp + t)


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


def render_preview(path, cloud, width=1280, height=960, max_points=400000):
    """Render ``cloud`` coloured by height to a PNG, headless (Open3D's offscreen renderer), seen from above
    and behind the rig, looking at the cloud's centre, without the top CEILING_CUT of its height range.
    Raises OutputError."""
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
    with AtomicPath(path) as out:
        if not o3d.io.write_image(out.temp, image):
            raise OutputError("%s: Open3D could not write the picture" % path)
        out.commit()
