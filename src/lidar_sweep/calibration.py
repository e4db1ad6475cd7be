"""Calibration of a swept 2D LiDAR from an ordinary recording: servo lag, servo zero and the laser's mounting
offset and tilt. ROS-free; the calibrate_sweep tool reads the bag and prints what this finds.

The signal
----------
A wrong lag δ turns every forward pass by +ω·δ about the servo axis and every backward pass by −ω·δ, so the
two disagree about the same walls. A wrong mounting offset or beam-plane tilt bends what should be flat: the
scan planes no longer contain the axis as assumed, so walls twist, the floor becomes a shallow cone and the
two ends of a 180° sweep (which see the same plane) disagree. Two residual blocks measure this:

- consistency: each sampled forward-pass point against the local plane of the backward-pass cloud around it
  (neighbours from SciPy's cKDTree, plane by PCA of the neighbourhood), and each backward one against the
  forward cloud; a point-to-plane residual, as hector_calibration does for the half-scans of a spinning lidar;
- planes: the large planes of the cloud (walls, floor, ceiling, table tops), found with Open3D's RANSAC
  plane segmentation; each member point's distance to the plane refitted (PCA) to all its members.

Both are re-evaluated by re-projecting the recording's beams with candidate parameters through the one
implementation of the beam pipeline (lidar_sweep.beams: timing, servo angles, geometry, poses), vectorised.
scipy.optimize.least_squares minimises them; correspondences and plane memberships are held fixed during a
solve and renewed between solves (ICP-style), with outliers trimmed at three robust sigmas.

Uncertainty: the formal covariance σ²·(JᵀJ)⁻¹ at the solution, J the finite-difference Jacobian of the
trimmed residuals and σ² = Σr²/(m − n). Neighbouring residuals share points, so it is optimistic; the
reported one-sigma values are multiplied by INFLATION (√ of the neighbourhood size, see below).

What the recording cannot tell
------------------------------
- A rotation of the whole cloud about the servo axis: the servo zero φ0, and equally a mounting yaw about the
  axis (R(u, θ)·R(u, ε) = R(u, θ + ε)). Self-consistency never sees it. It is kept as given unless an
  external reference is asked for: ``sweep-centre`` (the middle of the reported sweep is the base frame's
  zero, which is what DESIGN.md calls 0) or ``level-floor`` (the floor is horizontal in the sweep base frame;
  this only constrains φ0 when the servo axis is horizontal, the parallel mount).
- A translation along the servo axis (the laser's offset along it): it moves the whole cloud. Kept as given.
- The rest (lag, the offset's two components across the axis, the beam-plane tilt and the in-plane bearing
  offset) is estimated when the recording constrains it: a parameter whose uncertainty is above the
  thresholds below (OBSERVABLE_SIGMA), or that runs to its search bound (SEARCH_BOUND from the start), is
  reported as not observable and kept at its starting value. The mount needs large planes; a "plane" that is
  curved (a band of a sphere) or hollow (a ring of scan lines) is not used, so a featureless scene leaves
  the mount as given, with a warning.
"""
import math
from typing import NamedTuple, Optional

import numpy as np

from lidar_sweep import beams as beam_pipeline
from lidar_sweep.geometry import Mount, mount_from_config, rotation_about_axis, rotation_from_matrix
from lidar_sweep.sweeps import find_reversals

# Free parameters, their display units and the step (in those units) of the finite-difference Jacobian.
PARAMETERS = ("lag", "offset_radial", "offset_normal", "plane_tilt", "bearing_offset")
UNITS = {"lag": ("ms", 1e-3), "offset_radial": ("mm", 1e-3), "offset_normal": ("mm", 1e-3),
         "plane_tilt": ("deg", math.radians(1.0)), "bearing_offset": ("deg", math.radians(1.0))}
# Internal scaling: the solver works in ms, mm and hundredths of a degree, so every unknown is of order one.
SCALE = {"lag": 1e-3, "offset_radial": 1e-3, "offset_normal": 1e-3, "plane_tilt": math.radians(0.01),
         "bearing_offset": math.radians(0.01)}
DESCRIPTION = {
    "lag": "servo lag",
    "offset_radial": "laser offset across the axis, in the scan plane",  # + along the laser's x axis
    "offset_normal": "laser offset across the axis, along the scan plane's normal",  # + along laser z
    "plane_tilt": "beam-plane tilt against the servo axis",
    "bearing_offset": "bearing offset (rotation of the scan within its plane)",
}
# A parameter whose (inflated) one-sigma is above this is not observable from the recording.
OBSERVABLE_SIGMA = {"lag": 2e-3, "offset_radial": 3e-3, "offset_normal": 3e-3, "plane_tilt": math.radians(0.2),
                    "bearing_offset": math.radians(0.2)}
INFLATION = 3.0
MOUNT_PARAMETERS = PARAMETERS[1:]
# How far from the starting configuration the mount parameters are searched (the lag: within --lag-range).
# A calibration corrects a rig measured roughly; a parameter that runs to this bound is not constrained by
# the recording (a scene symmetric about the axis, say) and is reported as not observable.
SEARCH_BOUND = {"offset_radial": 0.1, "offset_normal": 0.1, "plane_tilt": math.radians(5.0),
                "bearing_offset": math.radians(5.0)}


class CalibrationError(ValueError):
    """The recording cannot be calibrated at all (no beam with an angle, say); the message says why."""


# --------------------------------------------------------------------------------------------------------
# The recording, read once
# --------------------------------------------------------------------------------------------------------
class Recording:
    """The candidate beams of a recording (lidar_sweep.beams: range, bearing, time) and its servo angle
    samples, ready to be re-projected with any parameters. ``poses``: the rig's pose hook for a recording of
    a moving robot (see assembler.SweepAssembler); the poses depend on the beam times only, not on the
    parameters calibrated, so they are looked up once and beams without one are left out."""

    def __init__(self, batch, angle_times, angle_values, config, poses=None):
        config = dict(config)
        self.config = config
        beams, _ = beam_pipeline.candidate_beams(batch, config)
        self.poses = None
        if poses is not None and config.get("fixed_frame"):
            rig_poses = poses.poses(config["frame_id"], beams.times)
            beams = beams.select(rig_poses.ok)
            self.poses = rig_poses.select(rig_poses.ok)
        self.beams = beams
        self.ranges, self.bearings, self.times, self.scan = beams.ranges, beams.bearings, beams.times, beams.scan
        self.scan_count = batch.size
        angle_times = np.asarray(angle_times, dtype=np.float64)
        angle_values = np.asarray(angle_values, dtype=np.float64)
        finite = np.isfinite(angle_times) & np.isfinite(angle_values)
        order = np.argsort(angle_times[finite], kind="stable")
        self.angle_times = angle_times[finite][order]
        self.angle_values = angle_values[finite][order]
        if self.angle_times.size > 1:
            keep = np.concatenate([[True], np.diff(self.angle_times) > 0])
            self.angle_times, self.angle_values = self.angle_times[keep], self.angle_values[keep]
        self.reversals = find_reversals(self.angle_times, self.angle_values,
                                        math.radians(config["reversal_hysteresis"]))
        if self.angle_times.size > 2:
            self.angle_rates = np.gradient(self.angle_values, self.angle_times)
        else:
            self.angle_rates = np.zeros(self.angle_times.size)

    @property
    def size(self):
        return int(self.ranges.size)

    def angles(self, index, lag):
        """(servo angles, ok) of the beams ``index`` with ``lag``."""
        return beam_pipeline.servo_angles(self.angle_times, self.angle_values, self.times[index], lag,
                                          self.config["max_angle_gap"])

    def rates(self, index, lag):
        """Reported angular speed (rad/s) at each beam's lagged time."""
        if not self.angle_times.size:
            return np.zeros(np.size(index))
        return np.interp(self.times[index] - lag, self.angle_times, self.angle_rates)

    def sweep_span(self):
        """(low, high) of the reported servo angles (rad)."""
        return float(self.angle_values.min()), float(self.angle_values.max())


# --------------------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------------------
class Rig(NamedTuple):
    """Everything projection needs: lag (s) and the Mount (axis, direction, zero, R_m, t_m)."""
    lag: float
    mount: Mount


def rpy_of_matrix(matrix):
    """(roll, pitch, yaw) in radians of R = Rz(yaw)·Ry(pitch)·Rx(roll) (geometry.rpy_matrix's convention)."""
    roll, pitch, yaw = rotation_from_matrix(matrix).as_euler("xyz")    # lower case: fixed axes, as in tf
    return float(roll), float(pitch), float(yaw)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


class Parametrisation:
    """Maps the free parameters (in SCALE units) to a Rig around a starting configuration.

    The directions across the axis: ``radial`` is the scan plane's direction perpendicular to the servo axis
    at φ = 0, ``normal`` the plane's normal made perpendicular to the axis. A tilt is a small rotation of R_m
    about ``radial`` (the beam plane leans against the axis); the bearing offset one about ``normal`` (the scan
    turns within its plane). Rotation about the axis itself and offset along it are gauge (see the module).
    """

    def __init__(self, config, free):
        self.config = config
        self.free = tuple(free)
        self.start = mount_from_config(config)
        self.lag0 = float(config["servo_lag"])
        u = self.start.axis
        plane_normal = self.start.rotation[:, 2]
        radial = np.cross(plane_normal, u)
        if np.linalg.norm(radial) < 1e-6:       # a scan plane perpendicular to the axis: any direction
            radial = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        self.radial = _unit(radial)
        # Orient ``radial`` along the laser's own x axis where possible, so positive means "forward".
        if self.radial @ self.start.rotation[:, 0] < 0:
            self.radial = -self.radial
        self.normal = _unit(np.cross(u, self.radial))
        if self.normal @ plane_normal < 0:
            self.normal = -self.normal
        preset = Mount.preset(config["mount"], axis=config.get("servo_axis"))
        self.preset_rotation = preset.rotation

    def values(self, x):
        """{name: SI value} of a parameter vector (free ones from x, others 0 / the starting lag)."""
        out = {name: 0.0 for name in PARAMETERS}
        out["lag"] = self.lag0
        for name, value in zip(self.free, np.asarray(x, dtype=np.float64)):
            out[name] = float(value) * SCALE[name] + (self.lag0 if name == "lag" else 0.0)
        return out

    def x0(self, values=None):
        values = values or {}
        return np.array([(values.get(n, self.lag0 if n == "lag" else 0.0) - (self.lag0 if n == "lag" else 0.0))
                         / SCALE[n] for n in self.free])

    def rig(self, values):
        start = self.start
        correction = (rotation_about_axis(self.radial, values["plane_tilt"])
                      @ rotation_about_axis(self.normal, values["bearing_offset"]))
        offset = start.offset + values["offset_radial"] * self.radial + values["offset_normal"] * self.normal
        mount = Mount(axis=start.axis, direction=start.direction, zero=start.zero,
                      rotation=correction @ start.rotation, offset=offset)
        return Rig(values["lag"], mount)

    def config_of(self, values, zero_deg=None):
        """The configuration keys (a dict) of the rig ``values`` describe."""
        rig = self.rig(values)
        config = dict(self.config)
        config["servo_lag"] = round(float(values["lag"]), 6)
        rpy = rpy_of_matrix(rig.mount.rotation @ self.preset_rotation.T)
        config["mount_rpy"] = [round(math.degrees(v), 5) for v in rpy]
        config["mount_xyz"] = [round(float(v), 6) for v in rig.mount.offset]
        if zero_deg is not None:
            config["servo_zero"] = round(float(zero_deg), 5)
        return config


def rig_of_config(config):
    return Rig(float(config["servo_lag"]), mount_from_config(config))


def project(recording, rig, index):
    """(points N×3, ok) of the beams ``index`` projected with ``rig``; rows where ok is false are NaN."""
    angles, ok = recording.angles(index, rig.lag)
    poses = recording.poses.select(index) if recording.poses is not None else None
    points = beam_pipeline.project(rig.mount, recording.beams.select(index), np.where(ok, angles, 0.0), poses)
    points[~ok] = np.nan
    return points, ok


# --------------------------------------------------------------------------------------------------------
# Neighbourhoods and planes
# --------------------------------------------------------------------------------------------------------
def local_planes(points):
    """Normals, centroids, and eigenvalues (ascending) of the PCA plane of each neighbourhood: ``points``
    is M×K×3 with NaN rows for missing neighbours."""
    valid = np.isfinite(points[..., 0])
    count = valid.sum(axis=1)
    filled = np.where(valid[..., None], points, 0.0)
    centroid = filled.sum(axis=1) / np.maximum(count, 1)[:, None]
    centred = np.where(valid[..., None], points - centroid[:, None, :], 0.0)
    covariance = np.einsum("mki,mkj->mij", centred, centred) / np.maximum(count, 1)[:, None, None]
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    return eigenvectors[:, :, 0], centroid, eigenvalues, count


class Correspondences(NamedTuple):
    """Query beams, their neighbour beams (M×K, −1 = none) and fixed normals (M×3)."""
    query: np.ndarray
    neighbours: np.ndarray
    normals: np.ndarray


def find_correspondences(recording, rig, query, candidates, k=16, radius=0.25, max_thickness=0.03,
                         min_width=0.03):
    """For each beam of ``query``, its ``k`` nearest beams among ``candidates`` (projected with ``rig``)
    within ``radius``, if they form a plane (thickness σ below max_thickness, spread above min_width in two
    directions). Uses scipy.spatial.cKDTree."""
    from scipy.spatial import cKDTree

    q_points, q_ok = project(recording, rig, query)
    c_points, c_ok = project(recording, rig, candidates)
    query, q_points = query[q_ok], q_points[q_ok]
    candidates, c_points = candidates[c_ok], c_points[c_ok]
    empty = Correspondences(np.zeros(0, dtype=np.int64), np.zeros((0, k), dtype=np.int64), np.zeros((0, 3)))
    if query.size == 0 or candidates.size < k:
        return empty
    tree = cKDTree(c_points)
    distance, index = tree.query(q_points, k=k, distance_upper_bound=radius)
    found = np.isfinite(distance)
    index = np.where(found, index, 0)
    neighbourhood = np.where(found[..., None], c_points[index], np.nan)
    normals, centroid, eigenvalues, count = local_planes(neighbourhood)
    good = ((count >= max(6, k // 2)) & (eigenvalues[:, 0] < max_thickness ** 2)
            & (eigenvalues[:, 1] > min_width ** 2))
    neighbours = np.where(found, candidates[index], -1)
    return Correspondences(query[good], neighbours[good], normals[good])


class PreparedPairs(NamedTuple):
    """Correspondences laid out for repeated evaluation: the beams involved (once each), the query's and
    the neighbours' rows among them, and each neighbour's weight in its centroid (0 for none)."""
    beams: np.ndarray
    query_rows: np.ndarray
    neighbour_rows: np.ndarray
    weights: np.ndarray
    normals: np.ndarray


def prepare_pairs(corr):
    present = corr.neighbours >= 0
    beams, inverse = np.unique(np.concatenate([corr.query, corr.neighbours[present]]), return_inverse=True)
    rows = np.zeros(corr.neighbours.shape, dtype=np.int64)
    rows[present] = inverse[corr.query.size:]
    weights = present / np.maximum(present.sum(axis=1), 1)[:, None]
    return PreparedPairs(beams, inverse[:corr.query.size], rows, weights, corr.normals)


def correspondence_residuals(recording, rig, corr):
    """n·(p_query − centroid of its neighbours), both re-projected with ``rig`` (normals held fixed).
    ``corr``: Correspondences or PreparedPairs."""
    if not isinstance(corr, PreparedPairs):
        if corr.query.size == 0:
            return np.zeros(0)
        corr = prepare_pairs(corr)
    if corr.query_rows.size == 0:
        return np.zeros(0)
    points, _ = project(recording, rig, corr.beams)
    points = np.nan_to_num(points, nan=0.0)
    centroid = np.einsum("mk,mki->mi", corr.weights, points[corr.neighbour_rows])
    return np.einsum("mi,mi->m", points[corr.query_rows] - centroid, corr.normals)


def find_planes(points, max_planes=8, threshold=0.03, min_fraction=0.03, seed=0):
    """(index arrays into ``points``, plane models (a, b, c, d) with unit normals) of the large planes,
    largest first, by Open3D's RANSAC segmentation applied repeatedly to what is left."""
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    finite = np.flatnonzero(np.isfinite(points[:, 0]))
    remaining = finite
    planes, models = [], []
    minimum = max(200, int(min_fraction * finite.size))
    o3d.utility.random.seed(seed)
    for _ in range(max_planes):
        if remaining.size < minimum:
            break
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[remaining]))
        model, inliers = cloud.segment_plane(distance_threshold=threshold, ransac_n=3, num_iterations=250)
        inliers = np.asarray(inliers, dtype=np.int64)
        if inliers.size < minimum:
            break
        model = np.asarray(model, dtype=np.float64)
        planes.append(remaining[inliers])
        models.append(model / np.linalg.norm(model[:3]))
        remaining = np.delete(remaining, inliers)
    return planes, models


# A large plane's mean curvature (1/m) must stay below this: a wall seen with a wrong mount twists (a saddle,
# zero mean curvature) or bends slightly, a 3 m sphere's band has 0.33.
MAX_CURVATURE = 0.05


def mean_curvature(points):
    """Trace of the quadratic form of the surface w = a·u² + b·u·v + c·v² + (linear) fitted to ``points``
    in their PCA frame (2 × the mean curvature, 1/m): zero for a plane and for a saddle."""
    centred = points - points.mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov(centred.T))
    w, u, v = (centred @ vectors[:, i] for i in range(3))
    design = np.stack([u * u, u * v, v * v, u, v, np.ones(u.size)], axis=1)
    coefficients = np.linalg.lstsq(design, w, rcond=None)[0]
    return float(coefficients[0] + coefficients[2])


MIN_FILL = 0.4


def fill_fraction(points, cell=0.25):
    """Fraction of the cells (``cell`` m square) of the central 5–95 % box of ``points`` in their plane that
    hold a point: near 1 for a wall or floor, low for a ring or a few scan lines."""
    centred = points - points.mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov(centred.T))
    u, v = centred @ vectors[:, 2], centred @ vectors[:, 1]
    (u0, u1), (v0, v1) = np.percentile(u, [5, 95]), np.percentile(v, [5, 95])
    nu, nv = int((u1 - u0) // cell) + 1, int((v1 - v0) // cell) + 1
    inside = (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
    cells = np.unique(((u[inside] - u0) // cell).astype(np.int64) * nv + ((v[inside] - v0) // cell).astype(np.int64))
    return cells.size / float(nu * nv)


def plane_residuals(recording, rig, members):
    """Each member beam's distance to the PCA plane of all members of its plane, re-projected with ``rig``."""
    if not members:
        return np.zeros(0)
    beams = np.concatenate(members)
    points, _ = project(recording, rig, beams)
    out = []
    start = 0
    for group in members:
        p = points[start:start + group.size]
        start += group.size
        finite = np.isfinite(p[:, 0])
        if finite.sum() < 3:
            out.append(np.zeros(group.size))
            continue
        centroid = p[finite].mean(axis=0)
        _, vectors = np.linalg.eigh(np.cov((p[finite] - centroid).T))
        # eigh's sign is arbitrary: orient the normal away from the sensor, or a residual could flip sign
        # between two nearby parameter values (and the Jacobian with it).
        normal = vectors[:, 0] if vectors[:, 0] @ centroid >= 0 else -vectors[:, 0]
        out.append((p - centroid) @ normal)
    return np.nan_to_num(np.concatenate(out), nan=0.0)


def robust_sigma(values):
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return math.nan
    return 1.4826 * float(np.median(np.abs(values - np.median(values))))


# --------------------------------------------------------------------------------------------------------
# The estimator
# --------------------------------------------------------------------------------------------------------
class Estimate(NamedTuple):
    name: str
    value: float             # SI (s, m, rad)
    sigma: Optional[float]   # SI one-sigma, None when not estimated
    estimated: bool
    note: str = ""


class Metrics(NamedTuple):
    consistency_rms: float   # m, forward vs backward point-to-plane (trimmed at 10 cm)
    consistency_median: float
    consistency_count: int
    planarity_rms: float     # m, points to their large plane
    planarity_count: int
    plane_count: int


class Result(NamedTuple):
    config: dict             # the calibrated configuration keys
    estimates: list          # Estimate per parameter
    zero: Estimate
    before: Metrics
    after: Metrics
    warnings: list
    notes: list


class Calibrator:
    """Runs the estimation on one Recording. ``work_beams``: beams sampled for the clouds the neighbourhoods
    come from; ``queries``: residuals per direction per solve."""

    def __init__(self, recording, config, work_beams=120000, queries=3000, plane_points=4000, seed=0,
                 log=None, lag_range=(-0.1, 0.4)):
        self.recording = recording
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.queries = queries
        self.plane_points = plane_points
        self.log = log or (lambda message: None)
        self.seed = seed
        self.lag_range = tuple(lag_range)
        self.at_bound = set()     # parameters the last solve pushed to their search bound
        if recording.size == 0:
            raise CalibrationError("the recording has no valid range")
        if recording.angle_times.size < 2:
            raise CalibrationError("the recording has fewer than two servo angle samples")
        # Only beams that have a servo angle at every lag searched, so no candidate loses points.
        everywhere = np.ones(recording.size, dtype=bool)
        for lag in (lag_range[0], lag_range[1], config["servo_lag"]):
            everywhere &= recording.angles(np.arange(recording.size), lag)[1]
        usable = np.flatnonzero(everywhere)
        if usable.size == 0:
            raise CalibrationError("no beam has a servo angle around it at every lag searched")
        count = min(work_beams, usable.size)
        self.work = np.sort(self.rng.choice(usable, count, replace=False))

    # --- beam sets ---------------------------------------------------------------------------------------
    def directions(self, lag):
        """+1 / −1 for work beams moving forward / backward at a good speed, 0 otherwise (near reversals,
        dwells, or without an angle)."""
        rec = self.recording
        _, ok = rec.angles(self.work, lag)
        rate = rec.rates(self.work, lag)
        speed = np.abs(rate[ok])
        if speed.size == 0:
            return np.zeros(self.work.size, dtype=np.int64)
        typical = np.percentile(speed, 90)
        moving = ok & (np.abs(rate) > 0.5 * typical) & (typical > 1e-3)
        # Stay clear of reversals too: the interpolated angle rounds each turn off.
        if rec.reversals.size:
            t = rec.times[self.work] - lag
            position = np.searchsorted(rec.reversals, t)
            before = np.abs(t - rec.reversals[np.maximum(position - 1, 0)])
            after = np.abs(rec.reversals[np.minimum(position, rec.reversals.size - 1)] - t)
            moving &= np.minimum(before, after) > 0.25
        return np.where(moving, np.sign(rate).astype(np.int64), 0)

    def consistency_pairs(self, rig, queries=None, limit=None):
        """Correspondences forward→backward and backward→forward at ``rig``; ``limit``: at most this many
        beams of the other direction to search (the coarse lag search needs fewer)."""
        queries = self.queries if queries is None else queries
        direction = self.directions(rig.lag)
        forward, backward = self.work[direction > 0], self.work[direction < 0]
        parts = []
        for mine, other in ((forward, backward), (backward, forward)):
            if mine.size == 0 or other.size == 0:
                continue
            rng = np.random.default_rng(self.seed + len(parts))
            pick = rng.choice(mine, min(queries, mine.size), replace=False)
            if limit is not None and other.size > limit:
                other = np.sort(rng.choice(other, limit, replace=False))
            parts.append(find_correspondences(self.recording, rig, pick, other))
        if not parts:
            return Correspondences(np.zeros(0, dtype=np.int64), np.zeros((0, 16), dtype=np.int64),
                                   np.zeros((0, 3)))
        return Correspondences(*(np.concatenate([p[i] for p in parts]) for i in range(3)))

    def plane_members(self, rig, threshold=0.03):
        """Beams of each large plane of the cloud at ``rig`` (at most ``plane_points`` each, sampled). The
        planes are found by RANSAC on a sample; their members are then every work beam within
        ``threshold`` of the plane (each beam in the first plane that takes it)."""
        points, _ = project(self.recording, rig, self.work)
        rng = np.random.default_rng(self.seed + 7)
        sample = rng.choice(self.work.size, min(15000, self.work.size), replace=False)
        _, models = find_planes(points[sample], threshold=threshold, seed=self.seed)
        free = np.isfinite(points[:, 0])
        members = []
        for model in models:
            near = free & (np.abs(points @ model[:3] + model[3]) < threshold)
            free &= ~near
            # A plane must be a plane: spread in two directions (its normal well defined), thin in the third.
            if near.sum() < 200:
                continue
            eigenvalues = np.linalg.eigvalsh(np.cov(points[near].T))
            if eigenvalues[1] < 0.3 ** 2 or eigenvalues[0] > 0.05 * eigenvalues[1]:
                continue
            if abs(mean_curvature(points[near])) > MAX_CURVATURE:
                continue     # a band of a curved surface (a sphere, a pillar), not a plane
            if fill_fraction(points[near]) < MIN_FILL:
                continue     # a ring or a few lines (one scan plane cutting a curved surface), not a plane
            beams = self.work[near]
            if beams.size > self.plane_points:
                beams = rng.choice(beams, self.plane_points, replace=False)
            members.append(np.sort(beams))
        return members

    # --- metrics -----------------------------------------------------------------------------------------
    def metrics(self, rig, members=None):
        corr = self.consistency_pairs(rig)
        residual = correspondence_residuals(self.recording, rig, corr)
        inside = np.abs(residual) < 0.1
        if members is None:
            members = self.plane_members(rig)
        planes = plane_residuals(self.recording, rig, members)
        return Metrics(float(np.sqrt(np.mean(residual[inside] ** 2))) if inside.any() else math.nan,
                       float(np.median(np.abs(residual))) if residual.size else math.nan, int(residual.size),
                       float(np.sqrt(np.mean(planes ** 2))) if planes.size else math.nan, int(planes.size),
                       len(members))

    # --- lag ---------------------------------------------------------------------------------------------
    def lag_profile(self, lags, base_rig, queries=600):
        """Trimmed mean point-to-plane disagreement (m) between the passes at each candidate lag."""
        out = []
        for lag in lags:
            rig = Rig(float(lag), base_rig.mount)
            corr = self.consistency_pairs(rig, queries=queries, limit=30000)
            if corr.query.size < 50:
                out.append(math.nan)
                continue
            residual = np.abs(correspondence_residuals(self.recording, rig, corr))
            # Queries without a plane among the other passes count as far off.
            missing = 2 * queries - corr.query.size
            out.append((np.minimum(residual, 0.1).sum() + 0.1 * missing) / (2 * queries))
        return np.array(out)

    def coarse_lag(self, base_rig, lag_range, step):
        lags = np.arange(lag_range[0], lag_range[1] + 0.5 * step, step)
        profile = self.lag_profile(lags, base_rig)
        if not np.isfinite(profile).any():
            return None, lags, profile
        best = int(np.nanargmin(profile))
        # Refine around the best with a finer grid.
        fine = np.arange(lags[best] - step, lags[best] + step + 1e-9, step / 5)
        fine_profile = self.lag_profile(fine, base_rig)
        if np.isfinite(fine_profile).any():
            return float(fine[int(np.nanargmin(fine_profile))]), lags, profile
        return float(lags[best]), lags, profile

    # --- solving -----------------------------------------------------------------------------------------
    def bounds(self, param):
        """(lower, upper) of the free parameters in the solver's units (relative to the start)."""
        lower, upper = [], []
        for name in param.free:
            if name == "lag":
                low, high = ((v - param.lag0) / SCALE["lag"] for v in self.lag_range)
            else:
                high = SEARCH_BOUND[name] / SCALE[name]
                low = -high
            lower.append(low)
            upper.append(high)
        return np.array(lower), np.array(upper)

    def solve(self, param, values, use_planes, outer=4):
        """Minimise the residual blocks over ``param.free`` from ``values``. Returns (values, sigma dict,
        residual count, rms)."""
        from scipy.optimize import least_squares

        x = param.x0(values)
        lower, upper = self.bounds(param)
        sigma = {}
        m = 0
        rms = math.nan
        members = []
        self.at_bound = set()
        for iteration in range(outer):
            margin = 1e-3 * (upper - lower)
            x = np.clip(x, lower + margin, upper - margin)
            rig = param.rig(param.values(x))
            corr = self.consistency_pairs(rig)
            if use_planes and iteration < 2:
                # Planes are found again once the first solve has straightened the cloud, then kept.
                members = self.plane_members(rig)
            if corr.query.size + sum(g.size for g in members) < 10 * max(1, len(param.free)):
                break
            # Trim outliers at the current parameters: three robust sigmas, and never beyond 10 cm.
            r_c = correspondence_residuals(self.recording, rig, corr)
            cut = min(0.1, 3.0 * max(robust_sigma(r_c), 0.002))
            keep = np.abs(r_c) < cut
            pairs = prepare_pairs(Correspondences(corr.query[keep], corr.neighbours[keep], corr.normals[keep]))
            kept = []
            if members:
                r_p = plane_residuals(self.recording, rig, members)
                cut_p = min(0.1, 3.0 * max(robust_sigma(r_p), 0.002))
                start = 0
                for group in members:
                    part = r_p[start:start + group.size]
                    start += group.size
                    group = group[np.abs(part) < cut_p]
                    if group.size >= 50:
                        kept.append(group)

            # The solver starts from zero, a step from the current x: least_squares sizes its first trust
            # region from |x0|, so a start that is tiny but not zero would freeze it.
            def residuals(xv, pairs=pairs, kept=kept, base=x):
                r = param.rig(param.values(base + xv))
                blocks = [correspondence_residuals(self.recording, r, pairs)]
                if kept:
                    blocks.append(plane_residuals(self.recording, r, kept))
                return np.concatenate(blocks)

            def jacobian(xv, residuals=residuals):
                # Forward differences with a fixed step of half a unit (0.5 ms, 0.5 mm, 0.005 deg): far
                # above the float32 trigonometry's noise in Mount.project, far below the curvature.
                here = residuals(xv)
                columns = []
                for i in range(xv.size):
                    step = np.zeros(xv.size)
                    step[i] = 0.5
                    columns.append((residuals(xv + step) - here) / 0.5)
                return np.stack(columns, axis=1)

            solution = least_squares(residuals, np.zeros(x.size), jac=jacobian, method="trf", x_scale=1.0,
                                     bounds=(lower - x, upper - x), max_nfev=30)
            change = np.abs(solution.x)
            x = x + solution.x
            r = solution.fun
            m, n = r.size, x.size
            rms = float(np.sqrt(np.mean(r ** 2))) if m else math.nan
            jac = solution.jac
            try:
                covariance = np.linalg.inv(jac.T @ jac) * (float(r @ r) / max(m - n, 1))
                diag = np.sqrt(np.maximum(np.diag(covariance), 0.0))
            except np.linalg.LinAlgError:
                diag = np.full(n, np.inf)
            sigma = {name: float(s) * SCALE[name] * INFLATION for name, s in zip(param.free, diag)}
            formal = diag
            near = np.minimum(x - lower, upper - x) < 0.01 * (upper - lower)
            self.at_bound = {name for name, hit in zip(param.free, near) if hit}
            for name in self.at_bound:
                sigma[name] = math.inf
            self.log("  solve %d: %s, %d residuals, rms %.2f mm" % (
                iteration + 1, ", ".join("%s %s" % (name, format_value(name, v)) for name, v in
                                         param.values(x).items() if name in param.free), m, 1e3 * rms))
            # Converged when no parameter moved by more than its formal sigma (or a tenth of a unit).
            if np.all(change < np.maximum(formal, 0.1)):
                break
        return param.values(x), sigma, m, rms


def format_value(name, value):
    unit, factor = UNITS[name]
    return "%.3f %s" % (value / factor, unit) if unit != "deg" else "%.4f deg" % math.degrees(value)


def level_floor_zero(recording, rig, members):
    """φ0 (rad, added to the rig's) that makes the floor horizontal, with its one-sigma, or None.

    The floor is the largest plane below the sensor whose normal is within 20° of vertical. A rotation about
    the servo axis u turns the floor normal about u; only the part of its tilt across u can be undone, so
    this needs u roughly horizontal (the parallel mount)."""
    u = rig.mount.axis
    if abs(u[2]) > 0.5:
        return None
    best = None
    for group in members:
        points, _ = project(recording, rig, group)
        centroid = points.mean(axis=0)
        _, vectors = np.linalg.eigh(np.cov((points - centroid).T))
        normal = vectors[:, 0] * (1 if vectors[2, 0] >= 0 else -1)
        if centroid[2] < 0 and normal[2] > math.cos(math.radians(20)):
            if best is None or group.size > best[0]:
                best = (group.size, normal, points, centroid)
    if best is None:
        return None
    _, normal, points, centroid = best
    # Rotate by ε about u: the floor normal n moves to R(u, ε)·n; choose ε so it reaches the vertical plane
    # through u, i.e. the component of n along (u × z) vanishes.
    side = _unit(np.cross(u, [0.0, 0.0, 1.0]))
    up = np.cross(side, u)
    epsilon = -math.atan2(normal @ side, normal @ up)
    # The normal's direction error: residual σ over the floor's extent.
    distances = (points - centroid) @ normal
    extent = math.sqrt(max(float(np.mean(((points - centroid) @ side) ** 2)), 1e-6))
    sigma = INFLATION * float(np.std(distances)) / (extent * math.sqrt(points.shape[0]))
    return epsilon, sigma


def calibrate(recording, config, estimate="auto", zero_mode="keep", lag_range=(-0.1, 0.4), lag_step=0.02,
              log=None, seed=0, **options):
    """Run the whole calibration; returns a Result. ``estimate``: auto (lag always, the mount parameters
    when observable), lag, or an iterable of parameter names. ``zero_mode``: keep, sweep-centre,
    level-floor.

    Three steps, each keeping what it cannot observe at its starting value and saying why in a warning: the
    servo lag (forward against backward passes), the mount (offset and tilt, with the lag, against planes),
    the servo zero (by ``zero_mode``, on the final cloud's planes)."""
    log = log or (lambda message: None)
    calibrator = Calibrator(recording, config, seed=seed, log=log, lag_range=lag_range, **options)
    warnings = []
    start_rig = rig_of_config(config)
    values = {name: 0.0 for name in PARAMETERS}
    values["lag"] = float(config["servo_lag"])
    estimates = {}     # parameter -> one-sigma, for the parameters estimated

    values, lag_observable = _lag_step(calibrator, recording, config, values, estimates, start_rig, lag_range,
                                       lag_step, log, warnings)
    values = _mount_step(calibrator, config, estimate, values, estimates, lag_observable, warnings)
    final_rig = Parametrisation(config, []).rig(values)
    # The large planes of the final cloud: planarity before and after is measured on the same points, and
    # the level-floor reference looks for its floor among them.
    final_members = calibrator.plane_members(final_rig)
    zero_deg, zero_estimate = _zero_step(recording, config, zero_mode, final_rig, final_members, warnings)

    calibrated = Parametrisation(config, []).config_of(values, zero_deg)
    before = calibrator.metrics(start_rig, final_members)
    after = calibrator.metrics(rig_of_config(calibrated), final_members)
    out = []
    for name in PARAMETERS:
        if name in estimates:
            out.append(Estimate(name, values[name], estimates[name], True))
        else:
            out.append(Estimate(name, values[name], None, False, "kept at the starting value"))
    notes = ["the offset along the servo axis and any rotation about it are a shift / turn of the whole "
             "cloud: not observable, kept as given"]
    return Result(calibrated, out, zero_estimate, before, after, warnings, notes)


def _lag_step(calibrator, recording, config, values, estimates, start_rig, lag_range, lag_step, log, warnings):
    """The servo lag alone: a coarse search, then a fit of the lag against the correspondences between the
    passes. Returns (values, lag_observable); adds the lag's sigma to ``estimates`` when it is observable."""
    # Is there anything to compare? Both directions need points.
    direction = calibrator.directions(config["servo_lag"])
    n_forward, n_backward = int((direction > 0).sum()), int((direction < 0).sum())
    if not (n_forward >= 500 and n_backward >= 500):
        warnings.append("servo lag is not observable: the recording has %s (%d forward and %d backward beams "
                        "at speed); it needs at least one reversal with sweeping on both sides. Kept at %.4f s"
                        % ("no sweep reversal" if recording.reversals.size == 0 else "too little sweeping",
                           n_forward, n_backward, values["lag"]))
        return values, False
    coarse, lags, profile = calibrator.coarse_lag(start_rig, lag_range, lag_step)
    if coarse is None:
        warnings.append("servo lag is not observable: no planar surface is seen by both the forward and "
                        "the backward passes (a featureless scene?). Kept at %.4f s" % values["lag"])
        return values, False
    log("coarse lag search %.3f..%.3f s: best %.4f s" % (lags[0], lags[-1], coarse))
    values["lag"] = coarse
    trial, sigma, count, _ = calibrator.solve(Parametrisation(config, ["lag"]), values, use_planes=False)
    lag_sigma = sigma.get("lag", math.inf)
    if not lag_sigma <= OBSERVABLE_SIGMA["lag"]:
        values["lag"] = float(config["servo_lag"])
        warnings.append("servo lag is not observable: the best fit (%.4f s) has a one-sigma of %s, "
                        "more than %s; the forward and backward passes look alike at any lag "
                        "(a featureless scene, or one symmetric about the servo axis?). Kept at "
                        "%.4f s" % (trial["lag"], format_sigma("lag", lag_sigma),
                                    format_value("lag", OBSERVABLE_SIGMA["lag"]), values["lag"]))
        return values, False
    estimates["lag"] = lag_sigma
    if count < 200:
        warnings.append("servo lag rests on only %d point-to-plane residuals: few surfaces are seen by "
                        "both passes" % count)
    return trial, True


def _mount_step(calibrator, config, estimate, values, estimates, lag_observable, warnings):
    """The mount parameters asked for (``estimate``), with the lag when it is observable, against the large
    planes; with ``auto``, those the recording cannot constrain are dropped and the rest fitted again.
    Returns the values; adds each fitted parameter's sigma to ``estimates``."""
    free_mount = []
    if estimate == "auto":
        free_mount = list(MOUNT_PARAMETERS)
    elif estimate != "lag":
        free_mount = [name for name in estimate if name in MOUNT_PARAMETERS]
    if free_mount and not calibrator.plane_members(Parametrisation(config, []).rig(values)):
        warnings.append("no large planar surface (wall, floor, ceiling) was found, so the laser's offset and "
                        "tilt are not observable from this recording: kept at their starting values")
        free_mount = []
    if not free_mount:
        return values
    free = (["lag"] if lag_observable else []) + free_mount
    trial, sigma, count, _ = calibrator.solve(Parametrisation(config, free), values, use_planes=True)
    unobservable = [name for name in free_mount if not sigma.get(name, math.inf) <= OBSERVABLE_SIGMA[name]]
    if unobservable and estimate == "auto":
        for name in unobservable:
            if name in calibrator.at_bound:
                warnings.append("%s is not observable from this recording (the fit ran to the search "
                                "bound, %s from the start): kept at its starting value"
                                % (DESCRIPTION[name], format_value(name, SEARCH_BOUND[name])))
                continue
            warnings.append("%s is not observable from this recording (one-sigma %s > %s): kept at its "
                            "starting value" % (DESCRIPTION[name], format_sigma(name, sigma.get(name)),
                                                format_value(name, OBSERVABLE_SIGMA[name])))
        free_mount = [name for name in free_mount if name not in unobservable]
        free = (["lag"] if lag_observable else []) + free_mount
        if free_mount:
            trial, sigma, count, _ = calibrator.solve(Parametrisation(config, free), values, use_planes=True)
        else:
            trial, sigma, free = values, {}, []
    elif unobservable:
        for name in unobservable:
            warnings.append("%s is poorly constrained by this recording (one-sigma %s)"
                            % (DESCRIPTION[name], format_sigma(name, sigma.get(name))))
    for name in free:
        estimates[name] = sigma.get(name, math.inf)
    return trial


def _zero_step(recording, config, zero_mode, final_rig, final_members, warnings):
    """The servo zero by ``zero_mode``: kept (not observable from self-consistency), the middle of the sweep,
    or the turn that levels the floor. Returns (zero in degrees, its Estimate)."""
    zero_deg = float(config["servo_zero"])
    if zero_mode == "sweep-centre":
        low, high = recording.sweep_span()
        centre = 0.5 * (low + high)
        zero_deg = -math.degrees(centre * config["servo_direction"])
        return zero_deg, Estimate("servo_zero", math.radians(zero_deg), None, True,
                                  "assumed: the middle of the reported sweep (%.2f deg) points along the base "
                                  "frame's zero" % math.degrees(centre))
    kept = Estimate("servo_zero", math.radians(zero_deg), None, False,
                    "not observable from self-consistency (a rotation of the whole cloud about the servo axis); "
                    "kept as given")
    if zero_mode != "level-floor":
        return zero_deg, kept
    found = level_floor_zero(recording, final_rig, final_members)
    if found is None:
        reason = ("the servo axis is vertical, so turning about it cannot level a floor"
                  if abs(final_rig.mount.axis[2]) > 0.5 else "no floor plane was found below the sensor")
        warnings.append("servo zero not estimated from a level floor: %s; kept at %.3f deg" % (reason, zero_deg))
        return zero_deg, kept
    epsilon, sigma_zero = found
    zero_deg = math.degrees(final_rig.mount.zero + epsilon)
    return zero_deg, Estimate("servo_zero", math.radians(zero_deg), sigma_zero, True,
                              "assumed: the floor is level in the sweep base frame")


def format_sigma(name, sigma):
    if sigma is None or not math.isfinite(sigma):
        return "unbounded"
    return format_value(name, sigma)
