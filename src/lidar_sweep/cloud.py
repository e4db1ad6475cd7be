"""The point cloud as the package carries it (DESIGN.md, Clouds): float32 fields x, y, z, intensity, t, where
t is seconds after the cloud's stamp, the time of its first point. ROS-free: lidar_sweep.rosmsg turns a Cloud
into a PointCloud2 and cloud_io writes files.
"""
from typing import NamedTuple

import numpy as np

FIELDS = ("x", "y", "z", "intensity", "t")
POINT_DTYPE = np.dtype([(name, "<f4") for name in FIELDS])


class Cloud(NamedTuple):
    """``points`` N×3 (m, sweep base frame), ``intensity`` (N,), ``times`` (N,) absolute seconds."""
    points: np.ndarray
    intensity: np.ndarray
    times: np.ndarray
    frame_id: str = "sweep_base"

    @property
    def size(self):
        return int(len(self.points))

    @property
    def stamp(self):
        """Time of the first point (0.0 for an empty cloud)."""
        return float(self.times.min()) if self.size else 0.0

    def structured(self):
        """The points as one record array of POINT_DTYPE: the PointCloud2 and file layout."""
        out = np.empty(self.size, dtype=POINT_DTYPE)
        out["x"], out["y"], out["z"] = self.points[:, 0], self.points[:, 1], self.points[:, 2]
        out["intensity"] = self.intensity
        out["t"] = self.times - self.stamp
        return out

    @classmethod
    def concatenate(cls, clouds, frame_id=None):
        clouds = list(clouds)
        if not clouds:
            return empty_cloud(frame_id or "sweep_base")
        return cls(np.concatenate([c.points for c in clouds]), np.concatenate([c.intensity for c in clouds]),
                   np.concatenate([c.times for c in clouds]), frame_id or clouds[0].frame_id)


def empty_cloud(frame_id="sweep_base"):
    return Cloud(np.zeros((0, 3)), np.zeros(0, dtype=np.float32), np.zeros(0), frame_id)
