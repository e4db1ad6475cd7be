"""Scenes of simple solids for the rig simulator and for measuring how far cloud points lie from the truth.

A scene is a list of solids in the sweep base frame (REP-103: x forward, y left, z up; the origin is on the servo
axis at the laser's height, so a floor is below z = 0). Solid types:

- ``box``: an axis-aligned box, ``min: [x, y, z]``, ``max: [x, y, z]``.
- ``room``: the inside of an axis-aligned box (floor, walls, ceiling), same keys as ``box``. Its surface is the
  box's surface; the separate type only says that the rig stands inside it.
- ``cylinder``: a vertical capped cylinder, ``center: [x, y]``, ``radius``, ``z: [bottom, top]``.
- ``sphere``: ``center: [x, y, z]``, ``radius``.

Every solid may have a ``name``. Scenes live as YAML files in config/scenes/ (see room.yaml). Ray casting and
distances are exact and vectorised over rays and over the solids of each type; nothing here knows about ROS.
"""
import math
from pathlib import Path

import numpy as np

from lidar_sweep.config import ConfigError, finite_number

SOLID_KEYS = {
    "box": ("min", "max"),
    "room": ("min", "max"),
    "cylinder": ("center", "radius", "z"),
    "sphere": ("center", "radius"),
}


class SceneError(ValueError):
    """A scene that cannot be used; the message names the file or solid and the problem."""


# Hits closer than this to a ray's origin are ignored, so a ray starting on a surface does not hit it again.
MIN_HIT = 1e-9


def scenes_dir():
    """The folder of bundled scenes: config/scenes in the source tree, else in the installed package's share."""
    here = Path(__file__).resolve().parents[2] / "config" / "scenes"
    if here.is_dir():
        return here
    try:
        import rospkg
        return Path(rospkg.RosPack().get_path("lidar_sweep")) / "config" / "scenes"
    except (ImportError, LookupError, OSError):  # no rospkg, or package not found: report the source path
        return here


def available_scenes():
    """Names of the bundled scenes."""
    folder = scenes_dir()
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []


def _numbers(where, key, value, count):
    if (not isinstance(value, (list, tuple)) or len(value) != count
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)):
        raise SceneError("%s: %s must be a list of %s numbers, not %r" % (where, key, count, value))
    try:
        return [finite_number("%s: %s" % (where, key), v) for v in value]
    except ConfigError as error:
        raise SceneError(str(error))


def _positive(where, key, value):
    try:
        return finite_number("%s: %s" % (where, key), value, 0.0, low_open=True)
    except ConfigError as error:
        raise SceneError(str(error))


def _check_solid(index, solid, source):
    """A normalised copy of one solid's mapping (floats, lists), or ValueError naming the problem."""
    where = "%s: solid %s" % (source, index)
    if not isinstance(solid, dict):
        raise SceneError("%s must be a mapping with a type, not %r" % (where, solid))
    if "name" in solid:
        where += " (%s)" % (solid["name"],)
    kind = solid.get("type")
    if kind not in SOLID_KEYS:
        known = ", ".join(sorted(SOLID_KEYS))
        raise SceneError("%s: unknown solid type %r (known: %s)" % (where, kind, known))
    required = SOLID_KEYS[kind]
    missing = [key for key in required if key not in solid]
    if missing:
        plural = "s" if len(missing) > 1 else ""
        raise SceneError("%s: %s needs key%s %s" % (where, kind, plural, ", ".join(missing)))
    unknown = sorted(str(key) for key in set(solid) - set(required) - {"type", "name"})    # a key may be a number
    if unknown:
        plural, known = "s" if len(unknown) > 1 else "", ", ".join(("name",) + required)
        raise SceneError("%s: unknown key%s %s for a %s (known: %s)" % (where, plural, ", ".join(unknown), kind, known))
    out = {"type": kind}
    if "name" in solid:
        out["name"] = str(solid["name"])
    if kind in ("box", "room"):
        low, high = _numbers(where, "min", solid["min"], 3), _numbers(where, "max", solid["max"], 3)
        if not all(a < b for a, b in zip(low, high)):
            raise SceneError("%s: min %r must be below max %r on every axis" % (where, low, high))
        out.update(min=low, max=high)
    elif kind == "cylinder":
        bottom, top = _numbers(where, "z", solid["z"], 2)
        if not bottom < top:
            raise SceneError("%s: z = [bottom, top] needs bottom < top, not %r" % (where, [bottom, top]))
        out.update(center=_numbers(where, "center", solid["center"], 2),
                   radius=_positive(where, "radius", solid["radius"]), z=[bottom, top])
    else:
        out.update(center=_numbers(where, "center", solid["center"], 3),
                   radius=_positive(where, "radius", solid["radius"]))
    return out


class Scene:
    """Solids in the sweep base frame, with exact, vectorised ray casting and point-to-surface distances."""

    def __init__(self, name, solids, description=""):
        self.name = str(name)
        self.description = str(description or "")
        if not isinstance(solids, (list, tuple)) or not solids:
            raise SceneError("scene %s: solids must be a non-empty list" % self.name)
        self.solids = [_check_solid(i, s, "scene " + self.name) for i, s in enumerate(solids)]
        boxes = [s for s in self.solids if s["type"] in ("box", "room")]
        cylinders = [s for s in self.solids if s["type"] == "cylinder"]
        spheres = [s for s in self.solids if s["type"] == "sphere"]
        # One array per solid type, so casting broadcasts over (rays × solids) instead of looping.
        self._box_low = np.array([s["min"] for s in boxes]).reshape(-1, 3)
        self._box_high = np.array([s["max"] for s in boxes]).reshape(-1, 3)
        self._cyl_center = np.array([s["center"] for s in cylinders]).reshape(-1, 2)
        self._cyl_radius = np.array([s["radius"] for s in cylinders], dtype=np.float64)
        self._cyl_z = np.array([s["z"] for s in cylinders]).reshape(-1, 2)
        self._sph_center = np.array([s["center"] for s in spheres]).reshape(-1, 3)
        self._sph_radius = np.array([s["radius"] for s in spheres], dtype=np.float64)

    @classmethod
    def from_dict(cls, data, source="scene"):
        """A Scene from the mapping a scene YAML file holds (``name``, optional ``description``, ``solids``)."""
        if not isinstance(data, dict):
            raise SceneError("%s must hold a mapping with name and solids, not %s" % (source, type(data).__name__))
        unknown = sorted(str(key) for key in set(data) - {"name", "description", "solids"})
        if unknown:
            plural = "s" if len(unknown) > 1 else ""
            raise SceneError("%s: unknown top-level key%s %s (known: name, description, solids)"
                             % (source, plural, ", ".join(unknown)))
        if "solids" not in data:
            raise SceneError("%s: missing key solids (a list of solids)" % (source,))
        solids = data["solids"]
        if not isinstance(solids, list) or not solids:
            raise SceneError("%s: solids must be a non-empty list, not %r" % (source, solids))
        checked = [_check_solid(i, s, source) for i, s in enumerate(solids)]
        return cls(data.get("name", source), checked, data.get("description", ""))

    def to_dict(self):
        """The scene as plain data (round-trips through YAML and from_dict)."""
        out = {"name": self.name}
        if self.description:
            out["description"] = self.description
        out["solids"] = [{k: list(v) if isinstance(v, list) else v for k, v in s.items()}
                         for s in self.solids]
        return out

    def __repr__(self):
        return "Scene(%r, %d solids)" % (self.name, len(self.solids))

    # -- ray casting ------------------------------------------------------------------------------------------
    def ray_cast(self, origins, directions):
        """Range (N,) float64 along each ray to the first surface hit, ``inf`` where nothing is hit.

        ``origins`` and ``directions`` are N×3; directions should be unit vectors for the result to be a range
        in metres (it is the ray parameter t of origin + t·direction).
        """
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if o.shape != d.shape:
            raise SceneError("origins %s and directions %s must have the same shape" % (o.shape, d.shape))
        best = np.full(o.shape[0], np.inf)
        if o.shape[0] == 0:
            return best
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if self._box_low.shape[0]:
                best = np.minimum(best, _cast_boxes(o, d, self._box_low, self._box_high))
            if self._cyl_radius.size:
                best = np.minimum(best, _cast_cylinders(o, d, self._cyl_center, self._cyl_radius, self._cyl_z))
            if self._sph_radius.size:
                best = np.minimum(best, _cast_spheres(o, d, self._sph_center, self._sph_radius))
        return best

    # -- distances --------------------------------------------------------------------------------------------
    def distance(self, points):
        """Unsigned distance (N,) from each point to the nearest surface of any solid (exact)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        best = np.full(p.shape[0], np.inf)
        if p.shape[0] == 0:
            return best
        if self._box_low.shape[0]:
            center = (self._box_low + self._box_high) / 2.0
            half = (self._box_high - self._box_low) / 2.0
            q = np.abs(p[:, None, :] - center[None]) - half[None]          # N×M×3
            outside = np.sqrt((np.maximum(q, 0.0) ** 2).sum(axis=2))
            inside = np.minimum(q.max(axis=2), 0.0)
            best = np.minimum(best, np.abs(outside + inside).min(axis=1))
        if self._cyl_radius.size:
            radial = np.hypot(p[:, None, 0] - self._cyl_center[None, :, 0],
                              p[:, None, 1] - self._cyl_center[None, :, 1]) - self._cyl_radius[None]
            middle = self._cyl_z.mean(axis=1)
            half = (self._cyl_z[:, 1] - self._cyl_z[:, 0]) / 2.0
            vertical = np.abs(p[:, None, 2] - middle[None]) - half[None]
            signed = (np.minimum(np.maximum(radial, vertical), 0.0)
                      + np.hypot(np.maximum(radial, 0.0), np.maximum(vertical, 0.0)))
            best = np.minimum(best, np.abs(signed).min(axis=1))
        if self._sph_radius.size:
            centre_distance = np.sqrt(((p[:, None, :] - self._sph_center[None]) ** 2).sum(axis=2))
            best = np.minimum(best, np.abs(centre_distance - self._sph_radius[None]).min(axis=1))
        return best


def _first_positive(*candidates):
    """Elementwise smallest candidate t above MIN_HIT (NaN and non-positive values ignored), inf if none."""
    best = None
    for t in candidates:
        t = np.where(t > MIN_HIT, t, np.inf)            # NaN > x is False, so NaN becomes inf
        best = t if best is None else np.minimum(best, t)
    return best


def _cast_boxes(o, d, low, high):
    """First hit (N,) of each ray with the surface of any of M axis-aligned boxes (slab method)."""
    inverse = 1.0 / d[:, None, :]                       # inf on an axis the ray runs parallel to
    t1 = (low[None] - o[:, None, :]) * inverse          # N×M×3
    t2 = (high[None] - o[:, None, :]) * inverse
    # fmin/fmax drop the NaN of 0·inf (origin exactly on a slab plane, ray parallel to it): that axis then
    # leaves an empty or unbounded interval rather than poisoning the others.
    near = np.fmin(t1, t2).max(axis=2)
    far = np.fmax(t1, t2).min(axis=2)
    crossing = near <= far
    t = _first_positive(near, far)                      # from outside: near face; from inside: far face
    return np.where(crossing, t, np.inf).min(axis=1)


def _cast_cylinders(o, d, center, radius, zrange):
    """First hit (N,) of each ray with the surface (side and caps) of any of M vertical capped cylinders."""
    ox = o[:, None, 0] - center[None, :, 0]
    oy = o[:, None, 1] - center[None, :, 1]
    dx, dy, dz = d[:, None, 0], d[:, None, 1], d[:, None, 2]
    oz = o[:, None, 2]
    a = dx * dx + dy * dy
    b = 2.0 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - radius[None] ** 2
    disc = b * b - 4.0 * a * c
    root = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
    # Numerically stable roots: q = −(b + sign(b)·√disc)/2, t = q/a and c/q.
    q = -0.5 * (b + np.where(b >= 0.0, root, -root))
    side1, side2 = q / a, c / q
    bottom, top = zrange[None, :, 0], zrange[None, :, 1]

    def on_side(t):
        z = oz + t * dz
        return np.where((z >= bottom) & (z <= top), t, np.nan)

    def on_cap(height):
        t = (height - oz) / dz
        x, y = ox + t * dx, oy + t * dy
        return np.where(x * x + y * y <= radius[None] ** 2, t, np.nan)

    return _first_positive(on_side(side1), on_side(side2), on_cap(bottom), on_cap(top)).min(axis=1)


def _cast_spheres(o, d, center, radius):
    """First hit (N,) of each ray with any of M spheres."""
    rel = o[:, None, :] - center[None]
    a = (d * d).sum(axis=1)[:, None]
    b = 2.0 * (rel * d[:, None, :]).sum(axis=2)
    c = (rel * rel).sum(axis=2) - radius[None] ** 2
    disc = b * b - 4.0 * a * c
    root = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
    q = -0.5 * (b + np.where(b >= 0.0, root, -root))
    return _first_positive(q / a, c / q).min(axis=1)


def load_scene(name_or_path):
    """The Scene named ``name_or_path`` (a bundled scene under config/scenes) or read from that YAML file.

    Raises ValueError naming the problem: unknown name (listing the available ones), unreadable file, bad YAML,
    unknown solid type, missing or bad key.
    """
    import yaml
    text = str(name_or_path)
    path = Path(text)
    looks_like_path = path.suffix in (".yaml", ".yml") or "/" in text or path.is_file()
    if not looks_like_path:
        path = scenes_dir() / (text + ".yaml")
        if not path.is_file():
            available = ", ".join(available_scenes()) or "none found in %s" % scenes_dir()
            raise SceneError("unknown scene %r (available: %s; or give a scene .yaml file)" % (text, available))
    try:
        with open(str(path), encoding="utf-8") as stream:
            data = yaml.safe_load(stream)
    except OSError as error:
        raise SceneError("cannot read scene %s: %s" % (path, error.strerror or error))
    except UnicodeDecodeError as error:
        raise SceneError("scene %s is not UTF-8 text (%s)" % (path, error))
    except yaml.YAMLError as error:
        message = str(error).replace("\n", " ")
        raise SceneError("scene %s is not valid YAML: %s" % (path, message))
    source = "scene %s" % path
    if isinstance(data, dict) and "name" not in data:
        data = dict(data, name=path.stem)
    return Scene.from_dict(data, source=source)


def surface_error(scene, points):
    """Point-to-surface error statistics (metres) of ``points`` (N×3) against ``scene``.

    Returns a dict with ``rms``, ``p95``, ``mean``, ``max`` (NaN when there are no points) and ``count``.
    """
    distances = scene.distance(points)
    if distances.size == 0:
        return {"rms": math.nan, "p95": math.nan, "mean": math.nan, "max": math.nan, "count": 0}
    return {"rms": float(np.sqrt(np.mean(distances ** 2))), "p95": float(np.percentile(distances, 95)),
            "mean": float(np.mean(distances)), "max": float(np.max(distances)), "count": int(distances.size)}


__all__ = ("SOLID_KEYS", "Scene", "SceneError", "available_scenes", "load_scene", "scenes_dir", "surface_error")
