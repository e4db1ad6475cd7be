"""The sweep assembler: scans and servo angles in, one cloud per sweep pass out.

bag_to_cloud feeds it a recording chunk by chunk; the sweep_assembler node feeds it messages as they arrive.
It holds each scan until the angle samples (and, with a fixed frame, the poses) cover its last beam and the
reversals before it are known (or until they can never be covered), then projects all ready scans at once
through the beam pipeline (lidar_sweep.beams), vectorised.
"""
import math
from typing import NamedTuple, Optional

import numpy as np

from lidar_sweep import beams as beam_pipeline
from lidar_sweep import filters, plausibility, timing
from lidar_sweep.cloud import Cloud
from lidar_sweep.geometry import mount_from_config
from lidar_sweep.sweeps import ReversalDetector, pass_index


class SweepPass(NamedTuple):
    """One sweep pass: ``index`` counts passes from the first data, ``start``/``end`` are the reversal times
    around it (None where the data began or ended instead), ``cloud`` its points."""
    index: int
    start: Optional[float]
    end: Optional[float]
    cloud: Cloud

    @property
    def complete(self):
        return self.start is not None and self.end is not None


class Counts(dict):
    """Counters with a default of 0."""

    def add(self, key, amount=1):
        self[key] = self.get(key, 0) + int(amount)


# Reasons a whole scan makes no point, as the summary prints them.
NO_VALID_RANGE = "no valid range"
NO_ANGLE = "no servo angle around it"
NO_POSE = "no transform to the fixed frame at its time"
TOO_LATE = "arrived after its sweep pass was published"
PENDING_CAP = "too many scans waiting (oldest dropped)"
# Scans held at most while streaming (a minute at 10 Hz): the oldest beyond this are dropped and counted.
MAX_PENDING_SCANS = 600


class SweepAssembler:
    """Assembler for one configuration (see lidar_sweep.config.validate).

    ``streaming`` (the live node): scans are projected and passes published as soon as their angles and
    reversals are known. Not streaming (a recording, whose chunks need not come in time order): input is
    only collected, and ``process(final=True)`` does everything at once over the time-sorted angles.
    ``hold_time``: a scan whose angles have not arrived this long (in data time) after newer scans is
    processed anyway, its uncovered beams dropped. ``angle_history``: seconds of angle samples kept behind
    the newest one, so scans that arrive late still find their angles. ``reorder_window``: how far (s) a
    scan may arrive out of order; a pass is published once scans this much newer than its end have come.
    ``on_piece(cloud)``: called with the points of each pass in every batch as it is projected (the live
    node's rolling window), before the pass itself is complete.

    With ``fixed_frame`` set, ``poses`` is the pose hook (poses.FixedFramePoses or the live node's tf2
    equivalent): ``poses(frame, times)`` gives the pose of ``frame`` in the fixed frame at each time (a
    poses.Poses) and ``covered_until(frame)`` the newest time it can give one for. Every point is moved by
    the sweep base frame's pose at its own beam time; a scan waits for its poses as for its angles, at most
    until scans ``pose_wait`` s newer have come, then beams without a pose are dropped ("no transform").
    Clouds are in ``target_frame`` (default the fixed frame) as it was at the cloud's stamp.
    """

    def __init__(self, config, streaming=True, hold_time=1.0, angle_history=30.0, reorder_window=0.0,
                 block_beams=1 << 20, on_piece=None, poses=None, pose_wait=None):
        self.config = config
        self.fixed_frame = config.get("fixed_frame") or ""
        self.cloud_frame = (config.get("target_frame") or self.fixed_frame) or config["frame_id"]
        if self.fixed_frame and poses is None:
            raise ValueError("fixed_frame %r needs a source of poses" % self.fixed_frame)
        self.poses = poses if self.fixed_frame else None
        self.pose_wait = hold_time if pose_wait is None else pose_wait
        self.mount = mount_from_config(config)
        self.lag = config["servo_lag"]
        self.hold_time = hold_time
        self.angle_history = angle_history
        self.reorder_window = reorder_window
        self.streaming = streaming
        self.block_beams = block_beams    # beams projected at once: bounds the temporaries' memory
        self.on_piece = on_piece
        self.scans = Counts()      # read, used, and a key per drop reason
        self.beams = Counts()      # total, used, invalid range, outside bearing windows, no servo angle
        self.angle_filter = plausibility.angle_filter_from_config(config)   # .dropped: angles, by reason
        self.max_pending = MAX_PENDING_SCANS
        self.reset()

    def reset(self):
        """Forget all state (the live node calls this when time jumps backwards); counters are kept."""
        self.detector = ReversalDetector(math.radians(self.config["reversal_hysteresis"]))
        self._angle_times = np.zeros(0)
        self._angle_values = np.zeros(0)
        self._pending = []         # (batch, earliest beam times, latest beam times) waiting for angles
        self._pieces = {}          # pass index -> [Cloud, ...] not yet emitted
        self._next_pass = 0        # passes below this were emitted
        self._newest_scan_end = -math.inf
        self.angle_filter.reset()

    # --- input -------------------------------------------------------------------------------------------
    def add_angles(self, times, angles):
        """Servo angle samples: times (s) and angles (rad, as reported), in any order."""
        times = np.asarray(times, dtype=np.float64)
        angles = np.asarray(angles, dtype=np.float64)
        finite = np.isfinite(times) & np.isfinite(angles)
        times, angles = times[finite], angles[finite]
        self.angle_filter.count(plausibility.ANGLE_NOT_FINITE, finite.size - times.size)
        if times.size > 1 and np.any(np.diff(times) < 0):
            order = np.argsort(times, kind="stable")
            times, angles = times[order], angles[order]
        plausible = self.angle_filter.keep(times, angles)
        times, angles = times[plausible], angles[plausible]
        if not times.size:
            return
        if self._angle_times.size and times[0] < self._angle_times[-1]:
            merged_t = np.concatenate([self._angle_times, times])
            order = np.argsort(merged_t, kind="stable")
            self._angle_times, self._angle_values = merged_t[order], np.concatenate(
                [self._angle_values, angles])[order]
        else:
            self._angle_times = np.concatenate([self._angle_times, times])
            self._angle_values = np.concatenate([self._angle_values, angles])
        if self.streaming:
            # Samples older than what the detector has seen do not move reversals already found.
            self.detector.feed(times, angles)
            self._trim_angles()

    def add_scans(self, batch):
        """A ScanBatch of scans (any number, in any order)."""
        if not batch.size:
            return
        self.scans.add("read", batch.size)
        first, last = timing.beam_time_span(batch, self.config["scan_stamp"], self.config["beam_order"])
        self._pending.append((batch, first, last))
        self._newest_scan_end = max(self._newest_scan_end, float(last.max()))
        while self.streaming and len(self._pending) > 1 and self.pending_scans > self.max_pending:
            self.scans.add(PENDING_CAP, self._pending.pop(0)[0].size)

    def count_dropped(self, reason, amount=1):
        """Count scans a front end dropped before they reached the assembler (undecodable ones, say)."""
        if amount:
            self.scans.add("read", amount)
            self.scans.add(reason, amount)

    # --- output ------------------------------------------------------------------------------------------
    @property
    def reversals(self):
        return self.detector.reversals

    def process(self, final=False):
        """Project every scan that is ready and return the sweep passes completed since the last call.
        ``final``: the input has ended, so process and emit everything left."""
        if not self.streaming:
            if not final:
                return []
            self.detector.feed(self._angle_times, self._angle_values)
        self._project_ready(final)
        return self._emit(final)

    def angle_at(self, time):
        """Interpolated servo angle (rad, as reported) at ``time`` − lag, or None where there is none."""
        angles, ok = beam_pipeline.servo_angles(self._angle_times, self._angle_values, np.array([time]), self.lag,
                                                self.config["max_angle_gap"])
        return float(angles[0]) if ok[0] else None

    @property
    def pending_scans(self):
        return sum(b.size for b, _, _ in self._pending)

    @property
    def newest_scan_end(self):
        """Time of the latest beam of any scan added (−inf before the first)."""
        return self._newest_scan_end

    @property
    def pass_end_known(self):
        """The reversal that ends the pass being collected has been found: processing may complete it."""
        return len(self.reversals) > self._next_pass

    def unpublished_since(self):
        """Time of the reversal that opened the pass being collected (−inf before the first reversal)."""
        index = self._next_pass
        return self.reversals[index - 1] if 0 < index <= len(self.reversals) else -math.inf

    # --- internals ---------------------------------------------------------------------------------------
    def _trim_angles(self):
        keep_from = self._angle_times[-1] - self.angle_history
        if self._angle_times[0] < keep_from and self._angle_times.size > 4096:
            start = int(np.searchsorted(self._angle_times, keep_from))
            self._angle_times = self._angle_times[start:]
            self._angle_values = self._angle_values[start:]

    def _waited_until(self):
        """The scan time waiting is measured against: a scan still without its angles (poses) is given up once
        scans hold_time (pose_wait) s newer than it have come."""
        return self._newest_scan_end

    def _project_ready(self, final):
        if not self._pending:
            return
        covered = self._angle_times[-1] if self._angle_times.size else -math.inf
        settled = self.detector.settled_until
        posed = self.poses.covered_until(self.config["frame_id"]) if self.poses is not None else math.inf
        newest = self._waited_until()
        ready, waiting = [], []
        for batch, first, last in self._pending:
            lagged_end = last - self.lag
            if final:
                is_ready = np.ones(batch.size, dtype=bool)
            else:
                angles_ready = ((lagged_end <= covered) & (lagged_end < settled)) | (
                    last < newest - self.hold_time)
                poses_ready = (last <= posed) | (last < newest - self.pose_wait)
                is_ready = angles_ready & poses_ready
            if is_ready.all():
                ready.append(batch)
            elif is_ready.any():
                ready.append(batch.select(is_ready))
                waiting.append((batch.select(~is_ready), first[~is_ready], last[~is_ready]))
            else:
                waiting.append((batch, first, last))
        self._pending = waiting
        block, beams = [], 0
        for batch in ready:
            block.append(batch)
            beams += batch.ranges.size
            if beams >= self.block_beams:
                self._project(timing.ScanBatch.concatenate(block))
                block, beams = [], 0
        if block:
            self._project(timing.ScanBatch.concatenate(block))

    def _project(self, batch):
        config = self.config
        beams, left_out = beam_pipeline.candidate_beams(batch, config)
        angles, has_angle = beam_pipeline.servo_angles(self._angle_times, self._angle_values, beams.times,
                                                       self.lag, config["max_angle_gap"])
        passes = self._pass_indices(beams.scan, beams.times - self.lag, batch.size)
        late = has_angle & (passes < self._next_pass) if passes.size and passes.min() < self._next_pass else None
        placed = has_angle if late is None else has_angle & ~late
        poses = None
        if self.poses is not None:
            # Poses only for the beams that can still make a point: the lookup is the costliest step per beam.
            everyone = bool(placed.all())
            wanted = None if everyone else np.flatnonzero(placed)
            poses = self.poses.poses(config["frame_id"], beams.times if everyone else beams.times[wanted])
            if not poses.ok.all():
                placed = placed.copy() if placed is has_angle else placed
                placed[np.flatnonzero(~poses.ok) if everyone else wanted[~poses.ok]] = False
                poses = poses.select(poses.ok)
        used_count = int(np.count_nonzero(placed))
        angle_count = used_count if placed is has_angle else int(np.count_nonzero(has_angle))

        total = int(batch.ranges.size)
        self.beams.add("total", total)
        for reason, count in left_out.items():
            self.beams.add(reason, count)
        self.beams.add(beam_pipeline.NO_ANGLE, beams.size - angle_count)
        if self.poses is not None:
            unposed = has_angle & ~placed if late is None else has_angle & ~late & ~placed
            self.beams.add(beam_pipeline.NO_TRANSFORM, int(np.count_nonzero(unposed)))
        self.beams.add("late", 0 if late is None else int(np.count_nonzero(late)))
        self.beams.add("used", used_count)
        self._count_scans(batch.size, beams.scan, has_angle, angle_count, placed, late)
        if not used_count:
            return

        if used_count < beams.size:
            use = np.flatnonzero(placed)     # indices into the candidate beams
            beams, angles, passes = beams.select(use), angles[use], passes[use]
        points = beam_pipeline.project(self.mount, beams, angles, poses)
        intensity = batch.intensities[beams.index]
        frame = self.fixed_frame or config["frame_id"]
        if passes.size < 2 or not np.any(passes[1:] < passes[:-1]):
            # Beams in time order (the usual case): each pass's beams are one run, taken as views.
            bounds = np.concatenate([[0], np.flatnonzero(passes[1:] != passes[:-1]) + 1, [passes.size]])
            groups = [slice(start, end) for start, end in zip(bounds[:-1].tolist(), bounds[1:].tolist())]
        else:
            order = np.argsort(passes, kind="stable")
            groups = np.split(order, np.flatnonzero(np.diff(passes[order])) + 1)
        for group in groups:
            piece = Cloud(points[group], intensity[group], beams.times[group], frame)
            self._pieces.setdefault(int(passes[group][0]), []).append(piece)
            if self.on_piece is not None:
                self.on_piece(piece)

    def _pass_indices(self, scan, lagged, scans):
        """pass_index of each candidate beam (``scan``: each one's scan, in order; ``lagged``: its time − lag).
        A scan's beam times run one way, so a scan whose first and last beams fall in one pass has all its
        beams there: only the few scans a reversal cuts through are looked up beam by beam."""
        reversals = self.reversals
        if not reversals or not lagged.size:
            return pass_index(reversals, lagged)
        starts = np.searchsorted(scan, np.arange(scans + 1))
        counts = np.diff(starts)
        nonempty = np.flatnonzero(counts)
        first = pass_index(reversals, lagged[starts[nonempty]])
        last = pass_index(reversals, lagged[starts[nonempty + 1] - 1])
        passes = np.repeat(first, counts[nonempty])
        for k in np.flatnonzero(first != last).tolist():
            beams = slice(starts[nonempty[k]], starts[nonempty[k] + 1])
            passes[beams] = pass_index(reversals, lagged[beams])
        return passes

    def _count_scans(self, scans, scan, has_angle, angle_count, placed, late):
        """Count the scans of a projected batch by what became of their beams: used, or why not. ``scan``: the
        scan of each candidate beam; the masks over the candidate beams (``late`` None: no beam was late)."""
        def per_scan_count(selected):     # np.bincount of sorted scan numbers, from where each scan's begin
            return np.diff(np.searchsorted(selected, np.arange(scans + 1)))
        with_candidates = per_scan_count(scan)
        # Where every candidate has an angle, or none was late or unposed, the counts are those of the
        # wider set: no need to count again.
        with_angle = with_candidates if angle_count == scan.size else per_scan_count(scan[has_angle])
        if late is None and placed is has_angle:
            with_both = per_scan = with_angle
        else:
            with_both = with_angle if self.poses is None else per_scan_count(
                scan[has_angle & (placed if late is None else placed | late)])
            per_scan = per_scan_count(scan[placed])
        self.scans.add("used", int(np.count_nonzero(per_scan)))
        self.scans.add(NO_VALID_RANGE, int(np.count_nonzero(with_candidates == 0)))
        self.scans.add(NO_ANGLE, int(np.count_nonzero((with_candidates > 0) & (with_angle == 0))))
        self.scans.add(NO_POSE, int(np.count_nonzero((with_angle > 0) & (with_both == 0))))
        self.scans.add(TOO_LATE, int(np.count_nonzero((with_both > 0) & (per_scan == 0))))

    def _in_target_frame(self, cloud):
        """The cloud (in the fixed frame) expressed in target_frame as that frame was at the cloud's stamp;
        None when there is no pose of target_frame then."""
        if self.cloud_frame == cloud.frame_id or not cloud.size:
            return Cloud(cloud.points, cloud.intensity, cloud.times, self.cloud_frame)
        pose = self.poses.poses(self.cloud_frame, np.array([cloud.stamp]))
        if not pose.ok[0]:
            return None
        inverse = pose.inverse()
        points = inverse.apply(cloud.points) if cloud.size else cloud.points
        return Cloud(points, cloud.intensity, cloud.times, self.cloud_frame)

    def _emit(self, final):
        reversals = self.reversals
        # Scan time up to which every scan has arrived (the scans' own clock: a recording's chunks need not
        # interleave angles and scans; a scan arrives after its last beam, and revolutions follow each other,
        # so none still to come starts before the newest one's end), less any that wait for their angles.
        arrived_until = self._newest_scan_end - self.reorder_window
        arrived_until = min([arrived_until] + [float(first.min()) for _, first, _ in self._pending])
        emitted = []
        while True:
            index = self._next_pass
            if index < len(reversals):
                if not final and arrived_until - self.lag < reversals[index]:
                    break   # a scan that may still add points to this pass has not been projected
            elif not final or not self._pieces:
                break
            self._next_pass += 1
            pieces = self._pieces.pop(index, [])
            if not pieces:
                continue
            cloud = pieces[0] if len(pieces) == 1 else Cloud.concatenate(pieces)
            if self.poses is not None and self.cloud_frame != self.fixed_frame:
                moved = self._in_target_frame(cloud)
                if moved is None:
                    self.beams.add("used", -cloud.size)
                    self.beams.add(beam_pipeline.NO_TRANSFORM + " (target frame)", cloud.size)
                    continue
                cloud = moved
            if self.config["voxel_size"] > 0:
                cloud = Cloud(*filters.voxel_downsample(cloud.points, self.config["voxel_size"],
                                                        cloud.intensity, cloud.times), cloud.frame_id)
            start = reversals[index - 1] if 0 < index <= len(reversals) else None
            end = reversals[index] if index < len(reversals) else None
            emitted.append(SweepPass(index, start, end, cloud))
        return emitted
