"""Scene ray casting and distances against hand-computed values; scene files and their errors."""
import math

import numpy as np
import pytest
import yaml

from lidar_sweep.scene import (
    Scene,
    SceneError,
    available_scenes,
    load_scene,
    surface_error,
)


def unit(*v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def cast(scene, origin, direction):
    return float(scene.ray_cast(np.array([origin], float), np.array([unit(*direction)]))[0])


BOX = Scene("box", [{"type": "box", "min": [1, -0.5, -0.5], "max": [2, 0.5, 0.5]}])
ROOM = Scene("room", [{"type": "room", "min": [-2, -1, -0.4], "max": [3, 4, 2.2]}])
CYLINDER = Scene("cylinder", [{"type": "cylinder", "center": [2, 0], "radius": 0.5, "z": [-1, 1]}])
SPHERE = Scene("sphere", [{"type": "sphere", "center": [0, 3, 0], "radius": 1}])


def test_box_hits_and_misses():
    assert cast(BOX, (0, 0, 0), (1, 0, 0)) == pytest.approx(1.0)
    # Towards (1, 0.25, 0) on the near face: range √(1 + 0.25²).
    assert cast(BOX, (0, 0, 0), (1, 0.25, 0)) == pytest.approx(math.sqrt(1 + 0.0625))
    # Hits the top face z = 0.5 at x = 1.5 from above.
    assert cast(BOX, (1.5, 0, 3), (0, 0, -1)) == pytest.approx(2.5)
    # From inside, the ray meets the far face.
    assert cast(BOX, (1.2, 0, 0), (1, 0, 0)) == pytest.approx(0.8)
    assert cast(BOX, (0, 0, 0), (-1, 0, 0)) == math.inf            # pointing away
    assert cast(BOX, (0, 0, 0), (1, 1, 0)) == math.inf             # passes beside it (y = 1 at x = 1)
    assert cast(BOX, (0, 0.7, 0), (1, 0, 0)) == math.inf           # parallel to a face, outside it


def test_room_seen_from_inside():
    assert cast(ROOM, (0, 0, 0), (1, 0, 0)) == pytest.approx(3.0)
    assert cast(ROOM, (0, 0, 0), (-1, 0, 0)) == pytest.approx(2.0)
    assert cast(ROOM, (0, 0, 0), (0, 0, -1)) == pytest.approx(0.4)
    assert cast(ROOM, (0, 0, 0), (0, 1, 0)) == pytest.approx(4.0)
    # 45° down towards +x: the floor (0.4 below) comes before the wall (3 ahead): range 0.4·√2.
    assert cast(ROOM, (0, 0, 0), (1, 0, -1)) == pytest.approx(0.4 * math.sqrt(2))
    # Straight up from an off-centre point.
    assert cast(ROOM, (1, 2, 0.5), (0, 0, 1)) == pytest.approx(1.7)


def test_cylinder_side_caps_and_misses():
    assert cast(CYLINDER, (0, 0, 0), (1, 0, 0)) == pytest.approx(1.5)
    assert cast(CYLINDER, (2, 0.2, 5), (0, 0, -1)) == pytest.approx(4.0)        # top cap
    assert cast(CYLINDER, (2, 0.2, -3), (0, 0, 1)) == pytest.approx(2.0)        # bottom cap
    # Off-axis in y by 0.3: the side is hit where x = 2 − √(0.25 − 0.09) = 1.6.
    assert cast(CYLINDER, (0, 0.3, 0), (1, 0, 0)) == pytest.approx(1.6)
    assert cast(CYLINDER, (0, 0.6, 0), (1, 0, 0)) == math.inf                   # passes beside it
    # Aimed at (2, 0, 1.5): at the side (x = 1.5) z = 1.125 is above the top, and where it crosses z = 1
    # (x = 4/3) it is 0.67 from the axis: a miss over the top.
    assert cast(CYLINDER, (0, 0, 0), (2, 0, 1.5)) == math.inf
    # From inside, the ray leaves through the side.
    assert cast(CYLINDER, (2, 0, 0), (0, 1, 0)) == pytest.approx(0.5)
    # Vertical ray beside the cylinder never meets it.
    assert cast(CYLINDER, (3, 0, 5), (0, 0, -1)) == math.inf


def test_sphere():
    assert cast(SPHERE, (0, 0, 0), (0, 1, 0)) == pytest.approx(2.0)
    assert cast(SPHERE, (0, 0, 0), (0, 1, 1)) == math.inf          # nearest approach 3/√2 > 1
    assert cast(SPHERE, (0, 3, 0), (1, 0, 0)) == pytest.approx(1.0)   # from the centre


def test_scene_takes_the_nearest_solid():
    scene = Scene("two", [ROOM.solids[0], BOX.solids[0], CYLINDER.solids[0]])
    origins = np.zeros((3, 3))
    directions = np.array([unit(1, 0, 0), unit(-1, 0, 0), unit(0, 0, -1)])
    np.testing.assert_allclose(scene.ray_cast(origins, directions), [1.0, 2.0, 0.4])


def test_every_ray_of_the_room_scene_hits_a_surface_point():
    rng = np.random.default_rng(3)
    scene = load_scene("room")
    directions = rng.normal(size=(5000, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    origins = np.zeros_like(directions)
    ranges = scene.ray_cast(origins, directions)
    assert np.all(np.isfinite(ranges))                          # a closed room: nothing escapes
    hits = origins + ranges[:, None] * directions
    assert np.max(scene.distance(hits)) < 1e-9


def test_distance_hand_computed():
    cube = Scene("cube", [{"type": "box", "min": [0, 0, 0], "max": [1, 1, 1]}])
    points = [(2, 2, 1), (0.5, 0.5, 0.2), (0.5, 0.5, 1.0), (0.5, -3, 0.5), (0.5, 0.5, 0.5)]
    np.testing.assert_allclose(cube.distance(points), [math.sqrt(2), 0.2, 0.0, 3.0, 0.5])
    np.testing.assert_allclose(ROOM.distance([(0, 0, 0), (2.5, 3.9, 1.0), (4, 0, 0)]), [0.4, 0.1, 1.0])
    points = [(2, 0, 0), (3, 0, 2), (2, 0.2, 0.9), (2, 3, 0)]
    np.testing.assert_allclose(CYLINDER.distance(points), [0.5, math.hypot(0.5, 1.0), 0.1, 2.5])
    np.testing.assert_allclose(SPHERE.distance([(0, 0, 0), (0, 3, 0.25)]), [2.0, 0.75])


def test_surface_error_statistics():
    # Points at known heights above the room's floor (z = −0.4), well away from the walls.
    offsets = np.array([0.0, 0.01, -0.02, 0.03])
    points = np.column_stack([np.zeros(4), np.zeros(4), -0.4 + offsets])
    stats = surface_error(ROOM, points)
    assert stats["count"] == 4
    assert stats["mean"] == pytest.approx(0.015)
    assert stats["max"] == pytest.approx(0.03)
    assert stats["rms"] == pytest.approx(math.sqrt(np.mean(offsets ** 2)))
    assert stats["p95"] == pytest.approx(np.percentile(np.abs(offsets), 95))
    empty = surface_error(ROOM, np.zeros((0, 3)))
    assert empty["count"] == 0 and math.isnan(empty["rms"])


def test_bundled_scenes_load_and_round_trip(tmp_path):
    names = available_scenes()
    assert {"room", "corridor", "empty_room"} <= set(names)
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(500, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    for name in names:
        scene = load_scene(name)
        assert scene.name == name
        path = tmp_path / (name + "_copy.yaml")
        path.write_text(yaml.safe_dump(scene.to_dict()))
        again = load_scene(str(path))
        assert again.to_dict() == scene.to_dict()
        origins = np.zeros_like(directions)
        np.testing.assert_array_equal(again.ray_cast(origins, directions), scene.ray_cast(origins, directions))


def test_room_scene_has_the_promised_layout():
    scene = load_scene("room")
    kinds = [s["type"] for s in scene.solids]
    assert kinds.count("room") == 1 and "cylinder" in kinds and "box" in kinds
    walls = next(s for s in scene.solids if s["type"] == "room")
    size = np.subtract(walls["max"], walls["min"])
    np.testing.assert_allclose(size, [6.0, 5.0, 2.6])
    assert walls["min"][2] == pytest.approx(-0.4)
    assert scene.distance([(0, 0, 0)])[0] > 0.3                 # the rig is clear of everything


@pytest.mark.parametrize("text, expected", [
    ("solids: [{type: cone, min: [0, 0, 0], max: [1, 1, 1]}]", "unknown solid type 'cone'"),
    ("solids: [{type: box, min: [0, 0, 0]}]", "box needs key max"),
    ("solids: [{type: box, min: [0, 0, 0], max: [1, 1, 1], colour: red}]", "unknown key colour"),
    ("solids: [{type: box, min: [0, 0, 0], max: [1, -1, 1]}]", "must be below max"),
    ("solids: [{type: cylinder, center: [0, 0], radius: -1, z: [0, 1]}]", "radius must be greater than 0"),
    ("solids: [{type: sphere, center: [0, 0], radius: 1}]", "center must be a list of 3 numbers"),
    ("solids: []", "non-empty list"),
    ("name: x", "missing key solids"),
    ("- just\n- a list", "must hold a mapping"),
    ("solids: [unclosed", "not valid YAML"),
    ("walls: 3\nsolids: [{type: sphere, center: [0, 0, 0], radius: 1}]", "unknown top-level key walls"),
])
def test_bad_scene_files_name_the_problem(tmp_path, text, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(SceneError, match="bad.yaml") as caught:
        load_scene(str(path))
    assert expected in str(caught.value)
    assert isinstance(caught.value, ValueError)


def test_unknown_scene_name_lists_the_available_ones(tmp_path):
    with pytest.raises(ValueError, match=r"unknown scene 'nowhere' \(available: .*room"):
        load_scene("nowhere")
    with pytest.raises(ValueError, match="cannot read scene"):
        load_scene(str(tmp_path / "absent.yaml"))
