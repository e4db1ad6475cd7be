"""Beam and point filters: which ranges make points, which bearings to keep, voxel downsampling."""
import numpy as np


class VoxelRangeError(ValueError):
    """A cloud wider than voxel keys reach: 2^21 voxels along an axis (about 100 km at 5 cm, 2 km at 1 mm)."""


def valid_ranges(ranges, range_min, range_max):
    """True where a range makes a point: finite, non-zero and inside [range_min, range_max].

    NaN (no return), inf and the LD19's 0.0 readings never become points (never a point at the origin).
    """
    ranges = np.asarray(ranges)
    with np.errstate(invalid="ignore"):
        return np.isfinite(ranges) & (ranges > 0) & (ranges >= range_min) & (ranges <= range_max)


def in_bearing_windows(degrees, windows_deg):
    """True where a bearing (degrees, any turn) lies in one of the windows [from_deg, to_deg] (edges included).

    A window runs counter-clockwise from ``from`` to ``to`` and wraps around the circle: [170, 190] is what is
    behind the laser, so −170° and 190° are the same bearing, and [350, 10] is the 20° around 0°. A window
    360° or more wide (to − from ≥ 360, e.g. [0, 360] or [-180, 540]) is the whole circle; [a, a] is the one
    bearing a. No windows: nothing is inside. The one implementation of bearing windows (the assembler's
    keep_bearings, the LD19 driver's crop_windows).
    """
    degrees = np.asarray(degrees, dtype=np.float64)
    inside = np.zeros(degrees.shape, dtype=bool)
    for low, high in windows_deg:
        if high - low >= 360.0:
            inside[:] = True
        else:
            inside |= np.mod(degrees - low, 360.0) <= (high - low) % 360.0
    return inside


def bearing_mask(bearings, windows_deg):
    """True where a bearing (radians) lies in one of the windows [from_deg, to_deg] to keep
    (in_bearing_windows); no windows keeps every bearing."""
    bearings = np.asarray(bearings, dtype=np.float64)
    if not len(windows_deg):
        return np.ones(bearings.shape, dtype=bool)
    return in_bearing_windows(np.degrees(bearings), windows_deg)


class VoxelGrid:
    """Voxel downsampling that can be fed in parts (one sweep pass at a time), keeping per occupied voxel
    only the sums it needs: the memory is that of the output cloud, not of everything fed.

    Each voxel of edge ``size`` yields the centroid of its points, their mean intensity and their earliest
    time.

    Each voxel's sums have a slot of their own in one store that only grows at its end; the voxels' keys are
    kept with their slots as a few runs sorted by key, each key in exactly one run (a log-structured merge):
    a part costs a sort of its own points, a binary search of its voxels in each run and, amortised, a few
    merges of runs (``_FANOUT`` runs of one level make one of the next), which move keys and slots only. So
    the cost per point stays near constant however large the map grows, where one sorted array re-sorted with
    every part costs the whole map each time.
    """

    # 16 runs a merge, not 8: each voxel is moved by fewer merges (a merge of 8 runs costs nearly what one of
    # 16 does); a pass over ground seen before searches more runs, but those are small. On a growing map
    # (10000 scans, 2.6 M voxels, one process) the merges fell from about 30 to 9 µs a scan.
    _FANOUT = 16

    # Over ground seen before (a room swept again and again), parts are reduced together once this many points
    # wait: the passes see mostly the same voxels, so several passes reduced at once search the map for each
    # of them once, not once a pass. Over new ground (a map that keeps growing) there is nothing to save and
    # the larger sort costs more per point, so each part is reduced as it comes.
    GATHER_POINTS = 1 << 16
    _REVISITED = 0.5                 # share of a part's voxels found in the map that makes it "ground seen before"

    def __init__(self, size):
        if size <= 0:
            raise ValueError("voxel size must be positive")
        self.size = float(size)
        self._runs = []              # (keys, slots, level), oldest (highest level) first
        self._store = _Store()
        self._waiting = []           # parts not reduced yet: (points, intensity, times), float64
        self._waiting_points = 0
        self._revisited = False      # most of the last reduced part's voxels were in the map already
        self._origin = None          # the cell keys count from: the centre of what the map spans
        self._bounds = None          # (low, high): the least and greatest cell fed, per axis

    def add(self, points, intensity, times):
        """Feed a part (points N×3, their intensities and times). It may wait to be reduced with the next ones:
        the arrays are kept until then, so the caller must not change them afterwards (a pass's cloud is not)."""
        points = np.asarray(points, dtype=np.float64)
        if not len(points):
            return
        self._waiting.append((points, np.asarray(intensity, dtype=np.float64), np.asarray(times, dtype=np.float64)))
        self._waiting_points += len(points)
        if not self._revisited or self._waiting_points >= self.GATHER_POINTS:
            self._reduce_waiting()

    def _reduce_waiting(self):
        if not self._waiting:
            return
        parts, self._waiting, self._waiting_points = self._waiting, [], 0
        if len(parts) == 1:
            self._add_part(*parts[0])
        else:
            self._add_part(*(np.concatenate([part[k] for part in parts]) for k in range(3)))

    def _add_part(self, points, intensity, times):
        keys, sums = _reduce(self.size, points, intensity, times, self._cover)
        # Voxels already in a run take the part's sums in their slots; the rest get new slots and a new run.
        # Each run is searched only for the keys no earlier run held (the oldest, largest run first: on ground
        # seen before it holds nearly all of them, and the small runs after it are searched for few keys).
        new = np.arange(keys.size)           # indices of the part's keys not found yet, in key order
        for run_keys, run_slots, _ in self._runs:
            if not new.size:
                break
            wanted = keys[new]
            # Only the run's keys between the wanted first and last can match (none, on new ground).
            low = int(np.searchsorted(run_keys, wanted[0]))
            high = int(np.searchsorted(run_keys, wanted[-1], side="right"))
            if low == high:
                continue
            candidates = run_keys[low:high]
            at = np.minimum(np.searchsorted(candidates, wanted), candidates.size - 1)
            held = candidates[at] == wanted
            if held.any():
                # take: a gather of whole columns, several times faster than fancy indexing sums[:, index]
                self._store.absorb(run_slots[low + at[held]], sums.take(new[held], axis=1))
                new = new[~held]
        self._revisited = keys.size - new.size > self._REVISITED * keys.size
        if new.size:
            slots = self._store.append(sums if new.size == keys.size else sums.take(new, axis=1))
            self._runs.append((keys[new], slots, 0))
        runs = self._runs
        while len(runs) >= self._FANOUT and len({run[2] for run in runs[-self._FANOUT:]}) == 1:
            runs[-self._FANOUT:] = [_merge(runs[-self._FANOUT:])]

    def _cover(self, low, high):
        """The origin to count a part's cells from, given their least and greatest (absolute) cells: the keys
        must reach them as well as what the map holds. Where they do not, the keys are counted from the centre
        of the whole span again (each run's keys shifted by one constant, which keeps their order);
        VoxelRangeError where the span is too wide for any origin."""
        if self._bounds is not None:
            low = [min(a, b) for a, b in zip(low, self._bounds[0])]
            high = [max(a, b) for a, b in zip(high, self._bounds[1])]
        _check_span(low, high, self.size)
        self._bounds = (low, high)
        half = 1 << (_BITS - 1)
        if self._origin is not None and all(
                -half <= a - o and b - o < half for a, b, o in zip(low, high, self._origin)):
            return self._origin
        origin = _centre(low, high)
        if self._origin is not None:
            dx, dy, dz = (new - old for new, old in zip(origin, self._origin))
            shift = (dx << (2 * _BITS)) + (dy << _BITS) + dz         # what each key loses (_pack)
            self._runs = [(keys - shift, slots, level) for keys, slots, level in self._runs]
        self._origin = origin
        return origin

    @property
    def occupied(self):
        self._reduce_waiting()
        return self._store.used

    def result(self):
        """(centroids N×3, mean intensity (float32), earliest time) of every occupied voxel, in key order."""
        self._reduce_waiting()
        if len(self._runs) > 1:
            self._runs = [_merge(self._runs)]
        if not self._runs:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.float32), np.zeros(0)
        return self._store.results(self._runs[0][1])


# Rows of a VoxelGrid's store (one column per voxel): sums of x, y, z and of intensities, count, earliest time.
_SUMS, _INTENSITY, _COUNT, _EARLIEST, _ROWS = slice(0, 3), 3, 4, 5, 6


class _Store:
    """The voxels' sums, one column per voxel, in blocks of a fixed size filled in turn: a voxel keeps its
    slot (column) for good, and growing never copies what is stored (nor leaves more than a block unused)."""

    SHIFT = 16                       # 2^16 voxels (3 MiB) a block

    def __init__(self):
        self.blocks = []
        self.used = 0

    def absorb(self, slots, sums):
        """Add ``sums`` (store columns) into the voxels at ``slots`` (distinct)."""
        blocks = slots >> self.SHIFT
        first, last = int(blocks.min()), int(blocks.max())
        for block in range(first, last + 1):
            if first == last:
                where, add = slots - (block << self.SHIFT), sums
            else:
                mask = blocks == block
                if not mask.any():
                    continue
                where, add = slots[mask] - (block << self.SHIFT), sums[:, mask]
            stored = self.blocks[block]
            # Row by row: 1-D gathers and scatters, faster than one 2-D fancy update of the rows together.
            for row in range(_EARLIEST):
                column = stored[row]
                column[where] += add[row]
            earliest = stored[_EARLIEST]
            earliest[where] = np.minimum(earliest[where], add[_EARLIEST])

    def append(self, sums):
        """Store the columns ``sums`` in new slots; returns the slots."""
        size = 1 << self.SHIFT
        start, end = self.used, self.used + sums.shape[1]
        while len(self.blocks) << self.SHIFT < end:
            self.blocks.append(np.empty((_ROWS, size)))
        position = start
        while position < end:
            block, offset = position >> self.SHIFT, position & (size - 1)
            take = min(end - position, size - offset)
            self.blocks[block][:, offset:offset + take] = sums[:, position - start:position - start + take]
            position += take
        self.used = end
        return np.arange(start, end)

    def results(self, slots):
        """(centroids N×3, mean intensity (float32), earliest time) of the voxels at ``slots`` (all of them), in
        that order: written block by block straight to their places, with no copy of the store."""
        used = self.used
        place = np.empty(used, dtype=np.intp)
        place[slots] = np.arange(used)
        centroids = np.empty((used, 3))
        intensity = np.empty(used, dtype=np.float32)
        earliest = np.empty(used)
        for number, block in enumerate(self.blocks):
            start = number << self.SHIFT
            end = min(start + (1 << self.SHIFT), used)
            if start >= end:
                break
            at, stored = place[start:end], block[:, :end - start]
            count = stored[_COUNT]
            for axis in range(3):
                centroids[at, axis] = stored[axis] / count
            intensity[at] = stored[_INTENSITY] / count
            earliest[at] = stored[_EARLIEST]
        return centroids, intensity, earliest


_BITS = 21                           # per axis in a voxel's key: a span of 2^21 voxels (21 km at 1 cm)
VOXEL_KEY_SPAN = 1 << _BITS
_DIGIT = 16                          # bits per radix pass of _voxel_order
_FEW_FALLS = 64                      # voxels of a part whose times fall, taken one by one (else reduceat)


def _check_span(low, high, size):
    """VoxelRangeError unless the cells from ``low`` to ``high`` (per axis) fit the keys: under 2^21 a side."""
    for axis in range(3):
        if high[axis] - low[axis] >= VOXEL_KEY_SPAN:
            raise VoxelRangeError("the cloud spans more than %d voxels of %g m (%.0f m) along %s: too wide for "
                                  "voxels this small" % (VOXEL_KEY_SPAN, size, VOXEL_KEY_SPAN * size, "xyz"[axis]))


def _centre(low, high):
    return [(a + b) // 2 for a, b in zip(low, high)]


def _part_span(low, high, size):
    """The origin of a part on its own: the centre of its cells (VoxelRangeError if they span too much)."""
    _check_span(low, high, size)
    return _centre(low, high)


def _cells(points, size, origin_of):
    """(cells, low, high): each point's voxel as integer coordinates counted from an origin cell, three int64
    arrays (x, y, z) each worked out on its own column (no N×3 temporaries), and their least and greatest per
    axis (ints). ``origin_of(low, high)`` gives the origin from the part's least and greatest absolute cells
    (its own centre, or a map's: VoxelGrid._cover). VoxelRangeError where a point is not finite."""
    cells, low, high = [], [], []
    for axis in range(3):
        cell = np.floor(points[:, axis] / size)
        least, greatest = float(cell.min()), float(cell.max())
        if not (abs(least) < 2.0 ** 52 and abs(greatest) < 2.0 ** 52):     # NaN fails this too
            raise VoxelRangeError("points that are not finite (or beyond 10^15 voxels) have no voxel")
        cells.append(cell.astype(np.int64))
        low.append(int(least))
        high.append(int(greatest))
    origin = origin_of(low, high)
    for axis in range(3):
        cells[axis] -= origin[axis]
        low[axis] -= origin[axis]
        high[axis] -= origin[axis]
    return cells, low, high


def _pack(x, y, z):
    """Each voxel's key (int64) from its cells: packed so that keys sort as the cells do, x first, then y, z."""
    half = 1 << (_BITS - 1)
    keys = x << (2 * _BITS)
    keys += y << _BITS
    keys += z
    keys += (half << (2 * _BITS)) + (half << _BITS) + half
    return keys


def _local_keys(cells, low, high):
    """(keys, bits): each point's voxel numbered densely inside the part's bounding box (``low`` to ``high``
    cells per axis; x first, then y, z, as _pack orders them), and the bits those numbers need; (None, 0)
    where they need more than 48."""
    extent = [greatest - least + 1 for least, greatest in zip(low, high)]
    bits = (extent[0] * extent[1] * extent[2] - 1).bit_length()
    if bits > 3 * _DIGIT:
        return None, 0
    keys = cells[0] - low[0]
    keys *= extent[1]
    keys += cells[1]
    keys -= low[1]
    keys *= extent[2]
    keys += cells[2]
    keys -= low[2]
    return keys, bits


def _voxel_order(keys, bits):
    """The stable order that sorts ``keys`` (non-negative, < 2^bits): a least-significant-digit radix sort, one
    stable argsort of a 16-bit digit per pass, which NumPy does by counting (linear), where an argsort of the
    int64 keys is a comparison sort, several times slower on a pass's points."""
    order = None
    for shift in range(0, max(bits, 1), _DIGIT):
        digit = ((keys if order is None else keys[order]) >> shift).astype(np.uint16)   # wraps: the low 16 bits
        step = np.argsort(digit, kind="stable")
        order = step if order is None else order[step]
    return order


def _reduce(size, points, intensity, times, origin_of):
    """(sorted distinct keys, their sums as store columns) of one part's points in voxels of edge ``size``,
    the keys counting cells from the origin ``origin_of`` gives (_cells).
    The points are ordered by their voxel numbers inside the part's bounding box (_local_keys), which sort as
    the keys do, with a radix sort (_voxel_order): the same stable order as an argsort of the keys, faster.
    Sums by bincount, which adds each voxel's points in the order fed; the earliest time is each voxel's
    first where its times rise in the order fed, else their least (by reduceat where many voxels need it: it
    is several times slower on a pass of mostly single-point voxels)."""
    cells, low, high = _cells(points, size, origin_of)
    local, bits = _local_keys(cells, low, high)
    spread = local is None
    if spread:                       # a part spanning more than 2^48 voxels: sorted by its keys themselves
        local = _pack(*cells)
    if local.size < 2 or (local[1:] > local[:-1]).all():
        # One point a voxel, in key order (a pass already voxelled, as the assembler hands them on): as is.
        sums = np.empty((_ROWS, local.size))
        sums[_SUMS], sums[_INTENSITY], sums[_COUNT], sums[_EARLIEST] = points.T, intensity, 1.0, times
        return (local if spread else _pack(*cells)), sums
    order = np.argsort(local, kind="stable") if spread else _voxel_order(local, bits)
    ordered = local[order]
    first = np.empty(ordered.size, dtype=bool)
    first[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    starts = np.flatnonzero(first)
    group = np.cumsum(first) - 1                          # each point's voxel, in voxel order
    voxel = np.empty(ordered.size, dtype=np.intp)         # ... and in the order fed
    voxel[order] = group
    count = starts.size
    sums = np.empty((_ROWS, count))
    for row in range(3):
        sums[row] = np.bincount(voxel, points[:, row], count)
    sums[_INTENSITY] = np.bincount(voxel, intensity, count)
    sums[_COUNT] = np.diff(np.append(starts, ordered.size))
    # A voxel's first time is its earliest where its times rise in the order fed (a recording's beams nearly
    # always do); the few voxels where they fall take their least, and many such voxels a reduceat of all.
    ordered_times = times[order]
    sums[_EARLIEST] = ordered_times[starts]
    falls = np.flatnonzero(~first[1:] & (ordered_times[1:] < ordered_times[:-1]))
    if falls.size > _FEW_FALLS:
        sums[_EARLIEST] = np.minimum.reduceat(ordered_times, starts)
    elif falls.size:
        ends = np.append(starts[1:], ordered.size)
        for voxel_index in np.unique(group[falls + 1]).tolist():
            sums[_EARLIEST, voxel_index] = ordered_times[starts[voxel_index]:ends[voxel_index]].min()
    voxels = order[starts]           # each voxel's first point
    return _pack(*(cell[voxels] for cell in cells)), sums


def _merge(runs):
    """One run (keys, slots, level) of runs with no key in common (a stable sort of sorted runs merges them)."""
    keys = np.concatenate([run[0] for run in runs])
    order = np.argsort(keys, kind="stable")
    return keys[order], np.concatenate([run[1] for run in runs])[order], max(run[2] for run in runs) + 1


def voxel_downsample(points, voxel_size, intensity=None, times=None):
    """One point per occupied voxel of edge ``voxel_size`` (see VoxelGrid). Returns (points, intensity,
    times); a voxel size of 0 returns the input unchanged."""
    points = np.asarray(points, dtype=np.float64)
    if voxel_size <= 0 or len(points) == 0:
        return points, intensity, times
    # One part: VoxelGrid's reduction alone, its sums turned into the cloud with no store in between.
    size = float(voxel_size)
    _, sums = _reduce(size, points,
                      np.zeros(len(points)) if intensity is None else np.asarray(intensity, dtype=np.float64),
                      np.zeros(len(points)) if times is None else np.asarray(times, dtype=np.float64),
                      lambda low, high: _part_span(low, high, size))
    count = sums[_COUNT]
    centroids = np.empty((count.size, 3))
    np.divide(sums[_SUMS].T, count[:, None], out=centroids)
    return (centroids, None if intensity is None else (sums[_INTENSITY] / count).astype(np.float32),
            None if times is None else sums[_EARLIEST].copy())    # not a view keeping all the sums
