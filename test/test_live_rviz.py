"""RViz with the shipped config/lidar_sweep.rviz under Xvfb draws the sweep cloud, coloured by height, where the
cloud projects through the config's own camera: checked on a screenshot, pixel by pixel.

The cloud is a flat patch facing the camera (so its projection is a known rectangle), published on sweep/cloud
by a real rospy node (this file run as a script)."""
import math
import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from test_live_support import PY, REPO, Processes, published, wait_for

CONFIG = REPO / "config" / "lidar_sweep.rviz"
BACKGROUND = np.array([48, 48, 48])


def camera(config_path):
    """Position, forward, right, up unit vectors and vertical field of view of the config's orbit view."""
    view = yaml.safe_load(config_path.read_text())["Visualization Manager"]["Views"]["Current"]
    assert view["Class"] == "rviz/Orbit"
    focal = np.array([view["Focal Point"][k] for k in ("X", "Y", "Z")], dtype=float)
    d, yaw, pitch = float(view["Distance"]), float(view["Yaw"]), float(view["Pitch"])
    position = focal + d * np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
    forward = (focal - position) / d
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return focal, position, forward, right, up, float(view.get("Field of View", math.pi / 4))


def patch_points():
    """A 1.4 × 1.0 m patch through the focal point, facing the camera, right of and above the centre (so a
    mirrored or flipped drawing fails)."""
    focal, _, _, right, up, _ = camera(CONFIG)
    a, b = np.meshgrid(np.arange(0.1, 1.5, 0.008), np.arange(0.1, 1.1, 0.008))
    return focal + a.reshape(-1, 1) * right + b.reshape(-1, 1) * up


def project(points, width, height):
    focal, position, forward, right, up, fovy = camera(CONFIG)
    rel = np.asarray(points) - position
    depth = rel @ forward
    scale = 1.0 / math.tan(fovy / 2)
    x = (rel @ right) / depth * scale / (width / height)
    y = (rel @ up) / depth * scale
    return (x + 1) / 2 * width, (1 - y) / 2 * height


def publisher():
    """Run as a script: publish the patch on sweep/cloud (and sweep_base in TF) twice a second."""
    import rospy
    import tf2_ros
    from geometry_msgs.msg import TransformStamped
    from sensor_msgs.msg import PointCloud2

    from lidar_sweep.cloud import Cloud
    from lidar_sweep.rosmsg import cloud_to_msg

    rospy.init_node("patch_publisher")
    pub = rospy.Publisher("sweep/cloud", PointCloud2, queue_size=1, latch=True)
    static = tf2_ros.StaticTransformBroadcaster()
    t = TransformStamped()
    t.header.stamp = rospy.Time.now()
    t.header.frame_id, t.child_frame_id = "base_link", "sweep_base"
    t.transform.rotation.w = 1.0
    static.sendTransform(t)
    points = patch_points()
    while not rospy.is_shutdown():
        now = rospy.get_time()
        pub.publish(cloud_to_msg(Cloud(points, np.zeros(len(points), np.float32), np.full(len(points), now))))
        time.sleep(0.5)


def render_window(display):
    """(x, y, width, height) candidates of RViz's native child windows (the 3D view is one of them)."""
    out = subprocess.run(["xwininfo", "-root", "-tree", "-display", display], stdout=subprocess.PIPE,
                         universal_newlines=True, timeout=20).stdout
    found = []
    for line in out.splitlines():
        m = re.search(r'"rviz": \("rviz" "rviz"\)\s+(\d+)x(\d+)\+-?\d+\+-?\d+\s+\+(-?\d+)\+(-?\d+)', line)
        if m:
            w, h, x, y = (int(v) for v in m.groups())
            if w > 200 and h > 200:
                found.append((x, y, w, h))
    return found


def screenshot(display, path):
    subprocess.run(["import", "-display", display, "-window", "root", str(path)], check=True, timeout=30,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out = subprocess.run(["convert", str(path), "-depth", "8", "rgb:-"], stdout=subprocess.PIPE, timeout=30,
                         check=True).stdout
    size = subprocess.run(["identify", "-format", "%w %h", str(path)], stdout=subprocess.PIPE, timeout=30,
                          universal_newlines=True, check=True).stdout.split()
    width, height = int(size[0]), int(size[1])
    return np.frombuffer(out, dtype=np.uint8).reshape(height, width, 3).astype(int)


def evaluate(image, windows):
    """The check on one screenshot: (ok, details). The 3D view is the candidate showing the most background."""
    best = None
    for x, y, w, h in windows:
        view = image[y:y + h, x:x + w]
        share = np.mean(np.all(np.abs(view - BACKGROUND) <= 3, axis=2))
        if best is None or share > best[0]:
            best = (share, (x, y, w, h))
    if best is None:
        return False, "no RViz view window"
    x, y, w, h = best[1]
    view = image[y:y + h, x:x + w]
    u, v = project(patch_points(), w, h)
    left, right_edge, top, bottom = u.min(), u.max(), v.min(), v.max()
    coloured = (view.max(axis=2) - view.min(axis=2)) > 80       # saturated: the rainbow, not grey grid/background
    inset = 6
    inside = coloured[int(top) + inset:int(bottom) - inset, int(left) + inset:int(right_edge) - inset]
    margin = 12
    outside = np.ones_like(coloured)
    outside[max(int(top) - margin, 0):int(bottom) + margin, max(int(left) - margin, 0):int(right_edge) + margin] = False
    rows = view[int(top) + inset:int(bottom) - inset, int(left) + inset:int(right_edge) - inset]
    band = max(rows.shape[0] // 5, 1)
    top_colour, bottom_colour = rows[:band].reshape(-1, 3).mean(axis=0), rows[-band:].reshape(-1, 3).mean(axis=0)
    details = {"view": best[1], "rectangle": (round(left), round(top), round(right_edge), round(bottom)),
               "inside coloured": float(inside.mean()) if inside.size else 0.0,
               "outside coloured": float(coloured[outside].mean()),
               "top colour": top_colour.round().tolist(), "bottom colour": bottom_colour.round().tolist()}
    # RViz's rainbow runs red (lowest) - yellow - green - cyan - blue - magenta (highest): the patch's top is
    # the highest, blue to magenta; its bottom the lowest, red to orange.
    ok = (inside.size > 0 and details["inside coloured"] > 0.9 and details["outside coloured"] < 0.01
          and top_colour[2] > top_colour[1] + 80 and bottom_colour[0] > bottom_colour[2] + 80)
    return ok, details


@pytest.mark.skipif(shutil.which("Xvfb") is None or shutil.which("rviz") is None, reason="needs Xvfb and rviz")
def test_rviz_draws_the_cloud_coloured_by_height(roscore, tmp_path):
    procs = Processes(tmp_path)
    try:
        xvfb = procs.start("xvfb", ["Xvfb", "-displayfd", "1", "-screen", "0", "1280x900x24", "+extension",
                                    "GLX", "+render", "-noreset", "-nolisten", "tcp"])
        number = wait_for(lambda: procs.log(xvfb).strip().splitlines()[:1], 30, "Xvfb's display number",
                          procs=procs)[0]
        display = ":" + number.strip()
        procs.start("patch", [PY, __file__, "--publish"])
        wait_for(published("/sweep/cloud", "/patch_publisher"), 30, "the patch publisher", procs=procs)
        env = {"DISPLAY": display, "LIBGL_ALWAYS_SOFTWARE": "1", "HOME": str(tmp_path)}
        procs.start("rviz", ["rviz", "-d", CONFIG, "__name:=rviz_test"], env=env)
        shot = tmp_path / "rviz.png"
        result = {}
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            time.sleep(2.0)
            windows = render_window(display)
            if not windows:
                continue
            ok, result = evaluate(screenshot(display, shot), windows)
            if ok:
                break
        out_dir = os.environ.get("LIDAR_SWEEP_TEST_OUT")
        if out_dir and shot.exists():
            shutil.copy(str(shot), os.path.join(out_dir, "rviz_screenshot.png"))
        assert result and evaluate(screenshot(display, shot), render_window(display))[0], (
            "RViz did not draw the cloud where it projects: %s (screenshot %s)\n%s" % (result, shot, procs.describe()))
    finally:
        procs.close()


if __name__ == "__main__" and "--publish" in sys.argv:
    publisher()
