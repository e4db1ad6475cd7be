"""The package's geometry and simulator against a ground truth that does not use them (test/truth_rays.py,
written from DESIGN.md alone), and against points worked out by hand from DESIGN.md's formula."""
import itertools
import math

import numpy as np
import pytest
from truth_rays import BoxRoom, TruthRig

from lidar_sweep.geometry import Mount
from lidar_sweep.scene import load_scene
from lidar_sweep.sim import Ld19Model, RigSimulator, ServoModel

DEG = math.pi / 180.0
RNG = np.random.default_rng(14)
BEARINGS = RNG.uniform(-math.pi, math.pi, 64)
PHI = RNG.uniform(-math.pi / 2, math.pi / 2, 64)
RANGES = RNG.uniform(0.1, 11.0, 64)

AXES = (None, (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.2, -0.3, 1.0))
RPYS = ((0.0, 0.0, 0.0), (3.0, 0.0, 0.0), (0.0, -4.0, 0.0), (0.0, 0.0, 5.0), (10.0, 20.0, 30.0))
OFFSETS = ((0.0, 0.0, 0.0), (0.05, -0.02, 0.03))
CASES = list(itertools.product(("perpendicular", "parallel"), AXES, (1, -1), (0.0, -90.0, 7.5), RPYS, OFFSETS))


@pytest.mark.parametrize("preset", ["perpendicular", "parallel"])
def test_rays_and_projection_agree_with_the_design_formula_for_every_setting(preset):
    checked = 0
    for name, axis, direction, zero, rpy, offset in CASES:
        if name != preset:
            continue
        kwargs = dict(axis=axis, direction=direction, zero=zero * DEG, rpy=tuple(v * DEG for v in rpy),
                      offset=offset)
        mount = Mount.preset(preset, **kwargs)
        truth = TruthRig(preset, **kwargs)
        origins, directions = mount.rays(BEARINGS, PHI)
        true_origins, true_directions = truth.rays(BEARINGS, PHI)
        where = (preset, axis, direction, zero, rpy, offset)
        np.testing.assert_allclose(origins, true_origins, atol=1e-12, err_msg=str(where))
        np.testing.assert_allclose(directions, true_directions, atol=1e-12, err_msg=str(where))
        # project works in float32 trigonometry: within 5 µm at up to 11 m.
        np.testing.assert_allclose(mount.project(RANGES, BEARINGS, PHI), truth.points(RANGES, BEARINGS, PHI),
                                   atol=5e-6, err_msg=str(where))
        checked += 1
    assert checked == len(CASES) // 2


@pytest.mark.parametrize("preset, axis, direction, zero, rpy, offset", [
    ("perpendicular", None, 1, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ("perpendicular", None, -1, -90.0, (1.5, -2.0, 3.0), (0.03, 0.01, -0.02)),
    ("parallel", None, 1, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ("parallel", (0.0, 1.0, 0.0), -1, 5.0, (2.0, 1.0, -3.0), (0.04, 0.0, 0.02)),
])
def test_the_simulator_casts_every_beam_along_the_design_formula(preset, axis, direction, zero, rpy, offset):
    # Each beam's exact range, cast again from its reported bearing and true shaft angle with rays made by
    # the independent generator, must be the simulator's exact range: beam for beam, every revolution.
    scene = load_scene("room")
    kwargs = dict(axis=axis, direction=direction, zero=zero * DEG, rpy=tuple(v * DEG for v in rpy), offset=offset)
    simulator = RigSimulator(scene, Mount.preset(preset, **kwargs), seed=4,
                             servo=ServoModel(limits=(-80.0, 80.0), speed=90.0, lag=0.03))
    truth = TruthRig(preset, **kwargs)
    beams = 0
    for revolution in simulator.revolutions(2.0):
        origins, directions = truth.rays(revolution.bearings, revolution.shaft_angles)
        expected = scene.ray_cast(origins, directions)
        hit = np.isfinite(expected)
        assert hit.mean() > 0.99                    # a closed room
        np.testing.assert_array_equal(np.isfinite(revolution.exact_ranges), hit)
        np.testing.assert_allclose(revolution.exact_ranges[hit], expected[hit], rtol=0, atol=1e-9)
        beams += revolution.bearings.size
    assert beams > 19 * 447


def test_the_simulated_ranges_put_points_on_an_off_centre_box_in_all_three_coordinates():
    # A scene built of the box alone (walls at different distances on each side): the simulator's noise-free
    # ranges, projected with the independent formula, land on the box's walls, on all six of them.
    room = BoxRoom()
    from lidar_sweep.scene import Scene
    scene = Scene.from_dict({"name": "box", "solids": [
        {"type": "room", "min": room.low.tolist(), "max": room.high.tolist()}]})
    for preset, axis in (("perpendicular", None), ("parallel", None), ("parallel", (0.0, 1.0, 0.0))):
        mount = Mount.preset(preset, axis=axis)
        simulator = RigSimulator(scene, mount, seed=2, ld19=Ld19Model(range_noise=0.0, range_resolution=0.0),
                                 servo=ServoModel(limits=(-90.0, 90.0), speed=180.0, lag=0.0, shaft_jitter=0.0))
        truth = TruthRig(preset, axis=axis)
        for revolution in list(simulator.revolutions(1.0))[:10]:
            points = truth.points(revolution.exact_ranges, revolution.bearings, revolution.shaft_angles)
            assert np.max(room.distance(points)) < 1e-9
            np.testing.assert_allclose(room.ranges(*truth.rays(revolution.bearings, revolution.shaft_angles)),
                                       revolution.exact_ranges, atol=1e-9)


# -- points worked out by hand from DESIGN.md (literal numbers; cos 30° = 0.8660254, sin 30° = 0.5) ----------

def project_one(preset, r, a_deg, phi_deg, **kwargs):
    kwargs = dict(kwargs)
    if "rpy" in kwargs:
        kwargs["rpy"] = tuple(v * DEG for v in kwargs["rpy"])
    if "zero" in kwargs:
        kwargs["zero"] *= DEG
    return Mount.preset(preset, **kwargs).project([r], [a_deg * DEG], [phi_deg * DEG])[0]


@pytest.mark.parametrize("rpy, r, a, phi, expected", [
    # R_m = Rz(90°)·Rx(90°): the laser's x axis is turned to +y, its y axis still up (+z).
    # (The other order, Rx(90°)·Rz(90°), would send the forward beam up to (0, 0, 2).)
    ((0, 0, 90), 2.0, 0.0, 0.0, (0.0, 2.0, 0.0)),
    ((0, 0, 90), 1.0, 90.0, 0.0, (0.0, 0.0, 1.0)),
    ((0, 0, 90), 2.0, 0.0, 90.0, (-2.0, 0.0, 0.0)),        # then 90° about +z: +y goes to −x
    # R_m = Ry(90°)·Rx(90°): the forward beam is pitched to −z, the laser's y axis (up) to +x.
    # (The other order would send the forward beam to (0, 2, 0).)
    ((0, 90, 0), 2.0, 0.0, 0.0, (0.0, 0.0, -2.0)),
    ((0, 90, 0), 1.0, 90.0, 0.0, (1.0, 0.0, 0.0)),
    ((0, 90, 0), 1.0, 90.0, 30.0, (0.8660254, 0.5, 0.0)),
    # Roll 30° after the preset's 90° about x: 120° about x; the beam at a = 90° points (0, −0.5, 0.8660254).
    ((30, 0, 0), 1.0, 90.0, 0.0, (0.0, -0.5, 0.8660254)),
    ((30, 0, 0), 1.0, 90.0, 90.0, (0.5, 0.0, 0.8660254)),
    ((30, 0, 0), 3.0, 0.0, 30.0, (2.5980762, 1.5, 0.0)),
    # Roll 30°, pitch 90°, yaw 90° together: Rz(90)·Ry(90)·Rx(120). The beam at a = 90° is (0, −0.5, 0.866)
    # after the roll, (0.866, −0.5, 0) after the pitch (x' = z, z' = −x), (0.5, 0.866, 0) after the yaw.
    ((30, 90, 90), 1.0, 90.0, 0.0, (0.5, 0.8660254, 0.0)),
    # ... and swept by 30° about +z: (0.5 cos 30 − 0.866 sin 30, 0.5 sin 30 + 0.866 cos 30, 0) = (0, 1, 0).
    ((30, 90, 90), 1.0, 90.0, 30.0, (0.0, 1.0, 0.0)),
    # The forward beam: (1, 0, 0) → roll keeps it → pitch: (0, 0, −1) → yaw keeps it: straight down.
    ((30, 90, 90), 2.0, 0.0, 45.0, (0.0, 0.0, -2.0)),
])
def test_perpendicular_mount_with_roll_pitch_yaw_by_hand(rpy, r, a, phi, expected):
    np.testing.assert_allclose(project_one("perpendicular", r, a, phi, rpy=rpy), expected, atol=2e-6)


@pytest.mark.parametrize("kwargs, r, a, phi, expected", [
    # Nodding rig: parallel preset (R_m = I), u = +y. +30° about +y turns forward (1, 0, 0) to
    # (cos 30, 0, −sin 30): the right-hand rule tilts the beam down.
    ({}, 2.0, 0.0, 30.0, (1.7320508, 0.0, -1.0)),
    ({}, 2.0, 0.0, -30.0, (1.7320508, 0.0, 1.0)),
    ({}, 1.5, 90.0, 30.0, (0.0, 1.5, 0.0)),                 # the lateral beam lies on the axis: unmoved
    ({}, 2.0, 180.0, 30.0, (-1.7320508, 0.0, 1.0)),        # the backward beam tilts up
    ({"direction": -1}, 2.0, 0.0, 30.0, (1.7320508, 0.0, 1.0)),
    ({"zero": 30.0}, 2.0, 0.0, 0.0, (1.7320508, 0.0, -1.0)),
    # Laser 10 cm ahead of and 5 cm above the axis: t_m = (0.1, 0, 0.05) → (0.1·0.866 + 0.05·0.5, 0,
    # −0.1·0.5 + 0.05·0.866) = (0.1116025, 0, −0.0066987); plus the beam.
    ({"offset": (0.1, 0.0, 0.05)}, 2.0, 0.0, 30.0, (1.8436533, 0.0, -1.0066987)),
    # Yaw 90° after the (identity) preset: the forward beam looks left (+y), on the axis: the nod leaves it.
    ({"rpy": (0, 0, 90)}, 2.0, 0.0, 30.0, (0.0, 2.0, 0.0)),
    # Roll 90°: the laser's y axis points up, so its beam at a = 90° is (0, 0, 1), nodded to (sin 30, 0, cos 30).
    ({"rpy": (90, 0, 0)}, 1.0, 90.0, 30.0, (0.5, 0.0, 0.8660254)),
])
def test_nodding_rig_by_hand(kwargs, r, a, phi, expected):
    np.testing.assert_allclose(project_one("parallel", r, a, phi, axis=[0, 1, 0], **kwargs), expected, atol=2e-6)
    origins, directions = Mount.preset("parallel", axis=[0, 1, 0], **{
        k: (tuple(x * DEG for x in v) if k == "rpy" else v * DEG if k == "zero" else v)
        for k, v in kwargs.items()}).rays([a * DEG], [phi * DEG])
    np.testing.assert_allclose(origins[0] + r * directions[0], expected, atol=1e-6)


def test_truth_generator_against_the_hand_points():
    # The generator itself is checked against the same literal numbers, so it cannot drift with the package.
    rig = TruthRig("perpendicular", rpy=(30 * DEG, 90 * DEG, 90 * DEG))
    np.testing.assert_allclose(rig.points([1.0], [90 * DEG], [30 * DEG])[0], (0.0, 1.0, 0.0), atol=1e-12)
    rig = TruthRig("parallel", axis=(0, 1, 0), offset=(0.1, 0.0, 0.05))
    np.testing.assert_allclose(rig.points([2.0], [0.0], [30 * DEG])[0], (1.8436533, 0.0, -1.0066987), atol=1e-6)
    rig = TruthRig("perpendicular", rpy=(0, 0, 90 * DEG))
    np.testing.assert_allclose(rig.points([2.0], [0.0], [90 * DEG])[0], (-2.0, 0.0, 0.0), atol=1e-12)
