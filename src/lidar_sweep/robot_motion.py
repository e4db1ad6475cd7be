"""A robot base that drives the rig through the scene, and the odometry it reports (DESIGN.md, Motion).

Frames: the world is the scene's frame (with exact odometry ``odom`` == world, so a cloud in ``odom`` is
compared directly with the scene); ``base_link`` moves in it (planar: x, y, yaw, at a constant height);
``sweep_base`` is fixed on the base (``base_to_sweep``: x, y, z, yaw). The base starts where it puts
``sweep_base`` at ``start`` (default: the scene origin, level, facing +x), so a base that never moves leaves
the rig exactly where the standing simulator has it.

- RobotBase: the true pose of base_link and of sweep_base at any times (vectorised).
- Odometry: odom → base_link samples at a rate, optionally stamped late and with a random-walk drift.
- RobotBase.clearance_problem: whether a path keeps the robot clear of every solid and inside the room.
- true_sweep_base_pose(truth, times): the ground truth rebuilt from a sweep_sim truth file, for tests and benches.

Nothing here knows about ROS.
"""
import math

import numpy as np

from lidar_sweep.config import finite_number

MOTIONS = ("none", "circle", "straight", "spin", "stop-and-go")
STOP_AND_GO_PATHS = ("circle", "straight")
ODOM_FRAME, BASE_FRAME = "odom", "base_link"
DEFAULT_DRIVE_SPEED = 0.25           # m/s
DEFAULT_YAW_RATE = {"circle": 25.0, "spin": 30.0}   # deg/s, by path (stop-and-go: its path's)
DEFAULT_STOP_AND_GO = (2.0, 1.0)     # s moving, s stopped
DEFAULT_BASE_TO_SWEEP = (0.1, 0.0, 0.4, 0.0)   # m, m, m, deg: the rig a little forward, at the laser's height
DEFAULT_CLEARANCE = 0.2              # m the robot (the column from base_link up to the rig) keeps from solids
DEFAULT_ODOM_RATE = 50.0             # Hz
# Stop-and-go speeds up and slows down over this long (a half cosine), as a real base cannot jump in speed.
RAMP = 0.25                          # s
ODOM_BLOCK = 1000                    # odometry samples drawn per noise generator (see Odometry.blocks)


def _numbers(name, values, count, low=-1000.0, high=1000.0):
    if not isinstance(values, (list, tuple)) or len(values) != count:
        raise ValueError("%s must be %d numbers, not %r" % (name, count, values))
    return tuple(finite_number(name, v, low, high) for v in values)


class RobotBase:
    """The robot's true motion. Speeds in m/s, angles in degrees (settings) and radians (poses).

    ``kind``: ``none`` (standing), ``circle`` (``drive_speed`` along a circle turning at ``yaw_rate``, or of
    ``radius``: positive turns left), ``straight`` (along the base's x at ``drive_speed``), ``spin`` (turning
    in place at ``yaw_rate``), ``stop-and-go`` (``stop_and_go_path`` circle or straight, ``go`` s moving then
    ``stop`` s standing, speeding up and slowing down over RAMP s). ``t_start`` is the time at which the base
    is at its start pose; the motion is defined before it too (continued backwards), for late odometry.
    """

    def __init__(self, kind="none", drive_speed=DEFAULT_DRIVE_SPEED, yaw_rate=None, radius=None,
                 stop_and_go=DEFAULT_STOP_AND_GO, stop_and_go_path="circle", start=(0.0, 0.0, 0.0),
                 base_to_sweep=DEFAULT_BASE_TO_SWEEP, t_start=0.0):
        if kind not in MOTIONS:
            raise ValueError("motion must be one of %s, not %r" % ("|".join(MOTIONS), kind))
        if stop_and_go_path not in STOP_AND_GO_PATHS:
            raise ValueError("stop_and_go_path must be one of %s, not %r"
                             % ("|".join(STOP_AND_GO_PATHS), stop_and_go_path))
        self.kind = kind
        self.stop_and_go_path = stop_and_go_path
        self.drive_speed = finite_number("drive_speed", drive_speed, -5.0, 5.0)
        path = stop_and_go_path if kind == "stop-and-go" else kind
        if radius is not None and yaw_rate is not None:
            raise ValueError("radius and yaw_rate both set: give one of them (a circle's yaw rate is its "
                             "speed / radius)")
        if radius is not None:
            if path != "circle":
                raise ValueError("radius is for a circle, not for motion %s" % kind)
            radius = finite_number("radius", radius, -1000.0, 1000.0)
            if abs(radius) < 0.05:
                raise ValueError("radius = %g m is too tight a circle (at least 0.05 m either way)" % radius)
            if self.drive_speed == 0.0:
                raise ValueError("drive_speed must not be 0 for a circle")
            yaw_rate = math.degrees(self.drive_speed / radius)
        if yaw_rate is None:
            yaw_rate = DEFAULT_YAW_RATE.get(path, 0.0)
        self.yaw_rate = finite_number("yaw_rate", yaw_rate, -360.0, 360.0)
        if path in ("circle", "spin") and self.yaw_rate == 0.0:
            raise ValueError("yaw_rate must not be 0 for motion %s" % kind)
        if path in ("none", "straight") and self.yaw_rate != 0.0:
            raise ValueError("yaw_rate is not used by motion %s%s" % (
                kind, " along a straight path" if kind == "stop-and-go" else ""))
        if path in ("circle", "straight") and self.drive_speed == 0.0:
            raise ValueError("drive_speed must not be 0 for motion %s" % kind)
        go, stop = _numbers("stop_and_go", stop_and_go, 2, -math.inf, math.inf)   # their own bounds below
        if not 0.1 <= go <= 3600.0 or not 0.0 <= stop <= 3600.0:
            raise ValueError("stop_and_go must be GO STOP seconds with GO in [0.1, 3600] and STOP in [0, 3600], "
                             "not %g %g" % (go, stop))
        self.go, self.stop = go, stop
        self.ramp = min(RAMP, go / 2.0)
        self.start = _numbers("start", start, 3)
        self.base_to_sweep = _numbers("base_to_sweep", base_to_sweep, 4)
        self.t_start = finite_number("t_start", t_start)
        # The base's start pose in the world: where it puts sweep_base at ``start``.
        bx, by, bz, byaw = self.base_to_sweep
        sx, sy, syaw = self.start
        yaw0 = math.radians(syaw - byaw)
        c, s = math.cos(yaw0), math.sin(yaw0)
        self.base_start = (sx - (c * bx - s * by), sy - (s * bx + c * by), -bz, yaw0)

    # -- settings ---------------------------------------------------------------------------------------------
    @property
    def moves(self):
        return self.kind != "none"

    @property
    def path(self):
        """The path the base follows: circle, straight, spin or none."""
        return self.stop_and_go_path if self.kind == "stop-and-go" else self.kind

    @property
    def radius(self):
        """Radius (m) of a circle path (positive: turning left), else None."""
        if self.path != "circle":
            return None
        return self.drive_speed / math.radians(self.yaw_rate)

    @property
    def places_sweep_base_at_origin(self):
        """True when sweep_base is always at the world origin, level, facing +x (the standing simulator)."""
        return not self.moves and self.start == (0.0, 0.0, 0.0)

    def settings(self):
        """Every setting, as plain data (for a truth file; RobotBase.from_settings rebuilds the base)."""
        out = {"kind": self.kind, "t_start": self.t_start, "start": list(self.start),
               "base_to_sweep": list(self.base_to_sweep),
               "base_start": [self.base_start[0], self.base_start[1], self.base_start[2],
                              math.degrees(self.base_start[3])],
               "drive_speed": self.drive_speed, "yaw_rate": self.yaw_rate, "radius": self.radius,
               "stop_and_go": [self.go, self.stop], "stop_and_go_path": self.stop_and_go_path, "ramp": self.ramp,
               "frames": {"odom": ODOM_FRAME, "base": BASE_FRAME}}
        return out

    @classmethod
    def from_settings(cls, settings):
        """The RobotBase a truth file's ``motion`` section describes."""
        return cls(kind=settings["kind"], drive_speed=settings["drive_speed"], yaw_rate=settings["yaw_rate"],
                   stop_and_go=tuple(settings["stop_and_go"]), stop_and_go_path=settings["stop_and_go_path"],
                   start=tuple(settings["start"]), base_to_sweep=tuple(settings["base_to_sweep"]),
                   t_start=settings["t_start"])

    # -- motion -----------------------------------------------------------------------------------------------
    def progress(self, times):
        """Seconds of full-speed motion the base has done by ``times`` (negative before t_start)."""
        tau = np.asarray(times, dtype=np.float64) - self.t_start
        if self.kind != "stop-and-go":
            return tau
        go, ramp, period = self.go, self.ramp, self.go + self.stop
        cycles = np.floor(tau / period)
        phase = tau - cycles * period

        def ramped(x):   # ∫ of the half-cosine speed-up (1 − cos(πu/ramp))/2 from 0 to x
            return 0.5 * (x - ramp / math.pi * np.sin(math.pi * x / ramp))

        inside = np.where(phase <= ramp, ramped(np.minimum(phase, ramp)),
                          np.where(phase <= go - ramp, 0.5 * ramp + (phase - ramp),
                                   (go - ramp) - ramped(np.clip(go - phase, 0.0, ramp))))
        inside = np.where(phase >= go, go - ramp, inside)
        return cycles * (go - ramp) + inside

    def pose(self, times):
        """(x, y, yaw) arrays: base_link's position (m) and heading (rad) in the world at ``times``.

        base_link's height is constant: ``base_start[2]`` (the rig's height above base_link, below the origin).
        """
        times = np.asarray(times, dtype=np.float64)
        u = self.progress(times)
        speed, omega = self.drive_speed, math.radians(self.yaw_rate)
        path = self.path
        if path == "none":
            px = py = heading = np.zeros(times.shape)
        elif path == "straight":
            px, py, heading = speed * u, np.zeros(times.shape), np.zeros(times.shape)
        elif path == "spin":
            px, py, heading = np.zeros(times.shape), np.zeros(times.shape), omega * u
        else:
            heading = omega * u
            radius = speed / omega
            px, py = radius * np.sin(heading), radius * (1.0 - np.cos(heading))
        x0, y0, _, yaw0 = self.base_start
        c, s = math.cos(yaw0), math.sin(yaw0)
        return x0 + c * px - s * py, y0 + s * px + c * py, yaw0 + heading

    def sweep_base_planar(self, times):
        """(x, y, yaw) arrays of sweep_base in the world at ``times`` (its height is always 0: the scene's origin)."""
        x, y, yaw = self.pose(times)
        bx, by, _, byaw = self.base_to_sweep
        c, s = np.cos(yaw), np.sin(yaw)
        return x + c * bx - s * by, y + s * bx + c * by, yaw + math.radians(byaw)

    def sweep_base_pose(self, times):
        """(rotations N×3×3, translations N×3): the pose of sweep_base in the world at ``times``, so a point p
        in sweep_base at time t_i is ``rotations[i] @ p + translations[i]`` in the world."""
        x, y, yaw = self.sweep_base_planar(np.atleast_1d(np.asarray(times, dtype=np.float64)))
        rotations = np.zeros((x.size, 3, 3))
        c, s = np.cos(yaw), np.sin(yaw)
        rotations[:, 0, 0], rotations[:, 0, 1], rotations[:, 1, 0], rotations[:, 1, 1] = c, -s, s, c
        rotations[:, 2, 2] = 1.0
        return rotations, np.stack([x, y, np.zeros(x.size)], axis=1)

    def to_world(self, times, origins, directions):
        """Rays (N×3 each) given in sweep_base at ``times`` (N), in the world."""
        x, y, yaw = self.sweep_base_planar(times)
        c, s = np.cos(yaw), np.sin(yaw)

        def rotate(v):
            return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], axis=1)

        world_origins = rotate(origins)
        world_origins[:, 0] += x
        world_origins[:, 1] += y
        return world_origins, rotate(directions)

    # -- room to drive ----------------------------------------------------------------------------------------
    def period(self):
        """Seconds after which the path repeats itself in space, or None (a straight run never does)."""
        if self.path in ("circle", "spin"):
            lap = 2.0 * math.pi / abs(math.radians(self.yaw_rate))
            if self.kind != "stop-and-go":
                return lap
            return math.ceil(lap / (self.go - self.ramp)) * (self.go + self.stop)
        return None

    def clearance_problem(self, scene, t_from, t_to, clearance=DEFAULT_CLEARANCE):
        """None if the robot keeps ``clearance`` m from every solid and stays inside the room(s) over
        [t_from, t_to]; else a sentence naming the solid, the time and where.

        The robot is the vertical column from base_link up to sweep_base's origin (the rig); every solid but a
        room must stay ``clearance`` away from it, and the column that far inside each room's walls.
        """
        solids = scene.solids
        if t_to < t_from:
            t_from, t_to = t_to, t_from
        period = self.period()
        if period is not None:
            t_to = min(t_to, t_from + period)
        bx, by, bz, _ = self.base_to_sweep
        reach = math.hypot(bx, by)
        rig_speed = abs(self.drive_speed) * (self.path in ("circle", "straight")) + abs(
            math.radians(self.yaw_rate)) * reach * (self.path in ("circle", "spin"))
        step = min(0.1, 0.25 * max(clearance, 0.02) / max(rig_speed, 1e-6))
        heights = max(2, int(math.ceil(abs(bz) / max(0.5 * clearance, 0.02))) + 1)
        fractions = np.linspace(0.0, 1.0, heights)
        chunk = 20000
        count = int(math.ceil((t_to - t_from) / step)) + 1
        for first in range(0, count, chunk):
            times = t_from + np.arange(first, min(first + chunk, count)) * step
            times = np.minimum(times, t_to)
            base_x, base_y, _ = self.pose(times)
            rig_x, rig_y, _ = self.sweep_base_planar(times)
            z0 = self.base_start[2]
            # Column points: (times × heights) from base_link up to the rig.
            px = base_x[:, None] + (rig_x - base_x)[:, None] * fractions[None]
            py = base_y[:, None] + (rig_y - base_y)[:, None] * fractions[None]
            pz = np.broadcast_to(z0 + (0.0 - z0) * fractions[None], px.shape)
            points = np.stack([px.ravel(), py.ravel(), pz.ravel()], axis=1)
            for solid in solids:
                gap = _signed_gap(solid, points).reshape(px.shape).min(axis=1)
                bad = np.flatnonzero(gap < clearance)
                if bad.size:
                    k = bad[0]
                    name = solid.get("name", solid["type"])
                    where = "(rig at x %.2f, y %.2f)" % (rig_x[k], rig_y[k])
                    # The check begins a step before the start (odometry may be late): that is "at the start".
                    when = times[k] - self.t_start
                    when = "%.2f s after the start" % when if when > 0.005 else "at the start"
                    if solid["type"] == "room":
                        return ("the robot leaves room %r (or comes within %g m of its walls) %s %s"
                                % (name, clearance, when, where))
                    return ("the robot runs into %s %r (%.2f m from it, clearance %g m) %s %s"
                            % (solid["type"], name, max(gap[k], 0.0), clearance, when, where))
        return None


def _signed_gap(solid, points):
    """Distance (N,) from each point to a solid: negative inside it; for a room, the horizontal distance to its
    walls from inside (negative outside), as the robot drives on its floor."""
    p = points
    kind = solid["type"]
    if kind == "room":
        low, high = np.asarray(solid["min"]), np.asarray(solid["max"])
        return np.minimum(np.minimum(p[:, 0] - low[0], high[0] - p[:, 0]),
                          np.minimum(p[:, 1] - low[1], high[1] - p[:, 1]))
    if kind == "box":
        low, high = np.asarray(solid["min"]), np.asarray(solid["max"])
        q = np.abs(p - (low + high) / 2.0) - (high - low) / 2.0
        return np.sqrt((np.maximum(q, 0.0) ** 2).sum(axis=1)) + np.minimum(q.max(axis=1), 0.0)
    if kind == "cylinder":
        cx, cy = solid["center"]
        bottom, top = solid["z"]
        radial = np.hypot(p[:, 0] - cx, p[:, 1] - cy) - solid["radius"]
        vertical = np.abs(p[:, 2] - (bottom + top) / 2.0) - (top - bottom) / 2.0
        return (np.minimum(np.maximum(radial, vertical), 0.0)
                + np.hypot(np.maximum(radial, 0.0), np.maximum(vertical, 0.0)))
    centre = np.asarray(solid["center"])
    return np.sqrt(((p - centre) ** 2).sum(axis=1)) - solid["radius"]


class Odometry:
    """odom → base_link as the robot reports it: sample k stamped ``t_start + (k − 1) / rate`` carries the true
    pose ``latency`` s before its stamp (odometry stamped late), plus a random walk in x, y (σ ``noise_xy`` m per
    √s) and yaw (σ ``noise_yaw`` deg per √s) that starts at 0, drawn from ``seed``. The first sample comes one
    step before t_start, so TF covers the first beam although stamps are rounded to the nanosecond and scan
    times are float32."""

    STREAM = 11          # the noise's generator stream, apart from every stream of sim.RigSimulator

    def __init__(self, base, rate=DEFAULT_ODOM_RATE, latency=0.0, noise_xy=0.0, noise_yaw=0.0, seed=1):
        self.base = base
        self.rate = finite_number("odom_rate", rate, 1.0, 1000.0)
        self.latency = finite_number("odom_latency", latency, 0.0, 1.0)
        self.noise_xy = finite_number("odom_noise", noise_xy, 0.0, 1.0)
        self.noise_yaw = finite_number("odom_noise", noise_yaw, 0.0, 90.0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError("seed must be a non-negative integer, not %r" % (seed,))
        self.seed = seed

    def settings(self):
        return {"rate": self.rate, "latency": self.latency,
                "noise": {"xy": self.noise_xy, "yaw": self.noise_yaw, "seed": [self.seed, self.STREAM],
                          "form": "random walk from 0 at the first sample: sigma per sqrt(s) in x, y (m) and "
                                  "yaw (deg), in odom, added to the true pose"}}

    def blocks(self):
        """Yield (stamps, x, y, z, yaw) arrays of ODOM_BLOCK samples each, from one step before the base's
        t_start on, for ever.

        Each block's noise comes from its own generator (seeded from (seed, STREAM, block)), so a longer
        recording begins exactly like a shorter one and the live node can run for ever.
        """
        walk = np.zeros(3)
        dt = 1.0 / self.rate
        sigmas = np.array([self.noise_xy, self.noise_xy, math.radians(self.noise_yaw)]) * math.sqrt(dt)
        noisy = bool(sigmas.any())
        block = 0
        while True:
            index = block * ODOM_BLOCK + np.arange(ODOM_BLOCK)
            stamps = self.base.t_start + (index - 1) * dt
            x, y, yaw = self.base.pose(stamps - self.latency)
            if noisy:
                steps = np.random.default_rng([self.seed, self.STREAM, block]).normal(size=(ODOM_BLOCK, 3)) * sigmas
                if block == 0:
                    steps[0] = 0.0            # the walk starts at the true pose
                offsets = walk + np.cumsum(steps, axis=0)
                walk = offsets[-1]
                x, y, yaw = x + offsets[:, 0], y + offsets[:, 1], yaw + offsets[:, 2]
            yield stamps, x, y, np.full(stamps.shape, self.base.base_start[2]), yaw
            block += 1

    def samples(self, t_to):
        """(stamps, x, y, z, yaw) of every sample stamped up to and including the first one at or after
        ``t_to`` (so TF covers a beam at ``t_to``)."""
        parts = []
        for block in self.blocks():
            parts.append(block)
            if block[0][-1] >= t_to - 1e-9:
                break
        stamps = np.concatenate([p[0] for p in parts])
        keep = int(np.searchsorted(stamps, t_to - 1e-9)) + 1
        return tuple(np.concatenate([p[i] for p in parts])[:keep] for i in range(5))


def true_sweep_base_pose(truth, times):
    """(rotations N×3×3, translations N×3): the true pose of sweep_base in the world (the scene's frame, which
    is ``odom`` with exact odometry) at ``times``, rebuilt from a sweep_sim truth file (its path or the loaded
    mapping). A standing rig (no ``motion`` section, or kind none) is at its start pose throughout."""
    if not isinstance(truth, dict):
        import yaml
        with open(str(truth)) as stream:
            truth = yaml.safe_load(stream)
    motion = truth.get("motion")
    base = RobotBase() if motion is None else RobotBase.from_settings(motion)
    return base.sweep_base_pose(times)


__all__ = ("BASE_FRAME", "MOTIONS", "ODOM_FRAME", "STOP_AND_GO_PATHS", "Odometry", "RobotBase",
           "true_sweep_base_pose")
