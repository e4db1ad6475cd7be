"""calibrate_sweep on short simulated recordings with known truth: the real sweep_sim and
calibrate_sweep processes, the YAML they write loaded back by config.validate and by bag_to_cloud --config,
warnings for what a recording cannot show, and clean exit 2 on bad input."""
import math
import re
import subprocess

import numpy as np
import pytest
import yaml

from lidar_sweep import calibration
from lidar_sweep import config as configuration
from lidar_sweep.geometry import Mount, mount_from_config, rpy_matrix

RIG = {"mount": "perpendicular", "mount_xyz": [0.015, -0.01, 0.0], "mount_rpy": [1.2, -0.5, 0.0]}
LAG = 0.07


def run(*command, check=True):
    result = subprocess.run(["rosrun", "lidar_sweep"] + [str(c) for c in command], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, universal_newlines=True, timeout=300)
    if check and result.returncode != 0:
        raise AssertionError("%s exited %d: %s" % (command[0], result.returncode, result.stderr))
    return result


def simulate(folder, name, rig, duration, lag, scene="room", extra=()):
    rig_path = folder / (name + "_rig.yaml")
    rig_path.write_text(yaml.safe_dump(rig))
    bag = folder / (name + ".bag")
    run("sweep_sim", "--scene", scene, "--config", rig_path, "--duration", duration, "--lag", lag, "-o", bag,
        *extra)
    truth = yaml.safe_load((folder / (name + ".truth.yaml")).read_text())
    return bag, truth


def start_config(folder, mount):
    path = folder / ("start_%s.yaml" % mount)
    path.write_text("mount: %s\nscan_stamp: end\n" % mount)
    return path


@pytest.fixture(scope="module")
def perpendicular(tmp_path_factory):
    """A 20 s recording (three full passes) of the room with an offset, tilted laser, calibrated by the CLI."""
    folder = tmp_path_factory.mktemp("calib")
    bag, truth = simulate(folder, "perp", RIG, 20, LAG)
    out = folder / "calibrated.yaml"
    result = run("calibrate_sweep", bag, "--mount", "perpendicular", "--config", start_config(folder, "x"),
                 "-o", out)
    return {"folder": folder, "bag": bag, "truth": truth, "out": out, "result": result}


def test_cli_estimates_lag_offset_and_tilt(perpendicular):
    truth = configuration.validate(perpendicular["truth"]["config"])
    text = perpendicular["out"].read_text()
    calibrated = configuration.validate(yaml.safe_load(text))     # loads unchanged
    assert calibrated["mount"] == "perpendicular" and calibrated["scan_stamp"] == "end"
    # README: lag errors within 0.21 ms measured (60 s recordings; goal 2 ms), offsets within 3 mm, tilt
    # within 0.2 deg. This 20 s recording: the lag to 1.5 times the measured figure, the rest to the goals.
    assert abs(calibrated["servo_lag"] - truth["servo_lag"]) < 1.5 * 0.21e-3
    true_mount, mount = mount_from_config(truth), mount_from_config(calibrated)
    # Perpendicular: offset_radial is x, offset_normal is y; both are across the servo axis, so the physics
    # lets the walls show them (the bench finds both within 0.74 mm): neither may be left out as "not
    # observable" (which would keep the start, 0, and pass a 10 mm error). Along the vertical axis is gauge.
    stderr = perpendicular["result"].stderr
    assert "not observable" not in stderr, stderr
    np.testing.assert_allclose(mount.offset[:2], true_mount.offset[:2], atol=3e-3, err_msg=stderr)
    # Tilt: the rotation between estimated and true R_m, leaving out the part about the axis (gauge).
    relative = mount.rotation @ true_mount.rotation.T
    tilt = math.degrees(math.hypot(relative[2, 1] - relative[1, 2], relative[0, 2] - relative[2, 0]) / 2)
    assert tilt < 0.2
    # The report: each estimate with an uncertainty, the consistency and planarity before and after.
    stdout = perpendicular["result"].stdout
    assert "lag" in stdout and "+/-" in stdout
    assert "forward/backward consistency" in stdout and "planarity" in stdout
    assert "servo_zero" in text and "not observable" in text      # the YAML says what was kept and why


def test_consistency_improves_and_is_reported(perpendicular):
    line = next(text for text in perpendicular["result"].stdout.splitlines() if "forward/backward consistency" in text)
    before, after = (float(v) for v in re.search(r"([0-9.]+) mm before, ([0-9.]+) mm after", line).groups())
    assert after < 0.5 * before, line


def test_bag_to_cloud_loads_the_calibration(perpendicular):
    # The calibrated cloud is as close to the room as the cloud made with the true rig (README: within 5 %;
    # measured within 0.4 %), and that one is at the published noise floor (8.1 mm, bound 1.5 times it).
    from lidar_sweep.cloud_io import read_cloud
    from lidar_sweep.scene import load_scene, surface_error
    folder = perpendicular["folder"]
    true_config = folder / "true_config.yaml"
    true_config.write_text(yaml.safe_dump(perpendicular["truth"]["config"]))
    scene = load_scene("room")
    errors = {}
    for name, config in (("calibrated", perpendicular["out"]), ("true", true_config)):
        cloud = folder / ("cloud_%s.ply" % name)
        run("bag_to_cloud", perpendicular["bag"], "--config", config, "-o", cloud)
        errors[name] = surface_error(scene, read_cloud(str(cloud)).points)
    assert errors["true"]["rms"] < 1.5 * 0.0081, errors
    assert errors["calibrated"]["rms"] <= 1.05 * errors["true"]["rms"], errors
    assert errors["calibrated"]["p95"] <= 1.05 * errors["true"]["p95"], errors


def test_too_short_recording_warns_and_keeps_the_lag(tmp_path):
    # 4 s at 30 deg/s over -90..90: not even one reversal, so no forward/backward pair.
    bag, _ = simulate(tmp_path, "short", {"mount": "perpendicular"}, 4, LAG)
    start = tmp_path / "start.yaml"
    start.write_text("mount: perpendicular\nscan_stamp: end\nservo_lag: 0.033\n")
    out = tmp_path / "out.yaml"
    result = run("calibrate_sweep", bag, "--config", start, "--estimate", "lag", "-o", out)
    assert "servo lag is not observable" in result.stderr
    assert "Traceback" not in result.stderr
    assert configuration.validate(yaml.safe_load(out.read_text()))["servo_lag"] == pytest.approx(0.033)


def test_featureless_scene_warns(tmp_path):
    # A sphere centred on the servo axis looks the same at every servo angle: nothing shows the lag.
    scene = tmp_path / "ball.yaml"
    scene.write_text("name: ball\nsolids:\n  - {type: sphere, name: shell, center: [0, 0, 0], radius: 3.0}\n")
    bag, _ = simulate(tmp_path, "ball", {"mount": "perpendicular"}, 8, LAG, scene=scene,
                      extra=("--limits", "-45", "45"))
    out = tmp_path / "out.yaml"
    result = run("calibrate_sweep", bag, "--config", start_config(tmp_path, "perpendicular"),
                 "--lag-range", "0", "0.2", "-o", out)
    assert "servo lag is not observable" in result.stderr, result.stderr
    # Nor is anything about the mount: no plane to hold it to, so every parameter is kept.
    assert "offset and tilt are not observable" in result.stderr, result.stderr
    calibrated = configuration.validate(yaml.safe_load(out.read_text()))
    assert calibrated["servo_lag"] == 0.0
    assert calibrated["mount_xyz"] == [0.0, 0.0, 0.0] and calibrated["mount_rpy"] == [0.0, 0.0, 0.0]


def test_parallel_mount_zero_from_level_floor(tmp_path):
    rig = {"mount": "parallel", "servo_zero": 2.0, "mount_rpy": [0.0, 0.8, 0.0]}
    bag, truth = simulate(tmp_path, "par", rig, 20, 0.03)
    out = tmp_path / "out.yaml"
    result = run("calibrate_sweep", bag, "--mount", "parallel", "--config", start_config(tmp_path, "x"),
                 "--estimate", "tilt", "--lag-range", "0", "0.2", "--servo-zero-from", "level-floor", "-o", out)
    calibrated = configuration.validate(yaml.safe_load(out.read_text()))
    assert calibrated["mount"] == "parallel"
    # Lag to 1.5 times the README's measured 0.21 ms; the zero and the tilt to its 0.2 deg goal.
    assert abs(calibrated["servo_lag"] - 0.03) < 1.5 * 0.21e-3, result.stdout
    assert abs(calibrated["servo_zero"] - 2.0) < 0.2, result.stdout
    assert abs(calibrated["mount_rpy"][1] - 0.8) < 0.2, result.stdout


@pytest.mark.parametrize("arguments, message", [
    (["missing.bag", "-o", "{dir}/o.yaml"], "no such file"),
    (["{bag}", "-o", "{dir}/o.txt"], ".yaml"),
    (["{bag}", "-o", "{dir}/nowhere/o.yaml"], "does not exist"),
    (["{bag}", "-o", "{dir}/o.yaml", "--estimate", "wobble"], "unknown parameter"),
    (["{bag}", "-o", "{dir}/o.yaml", "--estimate", "auto,lag"], "auto stands alone"),
    (["{bag}", "-o", "{dir}/o.yaml", "--config", "{dir}/bad.yaml"], "servo_lagg"),
    (["{dir}/bad.yaml", "-o", "{dir}/o.yaml"], "not a rosbag"),
    (["{bag}", "-o", "{dir}/o.yaml", "--scan-topic", "/nothing"], "/nothing"),
    (["{bag}", "--mount", "sideways", "-o", "{dir}/o.yaml"], "invalid choice"),
    (["{bag}", "-o", "{dir}/o.yaml", "--seed", "2147483648"], "--seed: must be 0 to 2147483647"),
    (["{bag}", "-o", "{dir}/o.yaml", "--seed", "-1"], "--seed: must be 0 to 2147483647"),
    (["{bag}", "-o", "{dir}/o.yaml", "--config", "{dir}/binary.yaml"], "binary.yaml is not UTF-8 text"),
])
def test_bad_input_exits_2(perpendicular, tmp_path, arguments, message):
    (tmp_path / "bad.yaml").write_text("servo_lagg: 0.1\n")
    (tmp_path / "binary.yaml").write_bytes(b"\xff\xfe\x00garbage")
    arguments = [a.format(dir=tmp_path, bag=perpendicular["bag"]) for a in arguments]
    result = run("calibrate_sweep", *arguments, check=False)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not (tmp_path / "o.yaml").exists()


def test_help_documents_observability():
    result = run("calibrate_sweep", "--help")
    assert "Not observable" in result.stdout and "level-floor" in result.stdout


def test_parametrisation_round_trip():
    config = configuration.validate({"mount": "parallel", "mount_xyz": [0.1, 0.0, 0.02],
                                     "mount_rpy": [0.0, 1.0, 2.0]})
    param = calibration.Parametrisation(config, calibration.PARAMETERS)
    values = param.values([12.0, 3.0, -4.0, 50.0, -20.0])
    assert values["lag"] == pytest.approx(0.012)
    rig = param.rig(values)
    loaded = mount_from_config(configuration.validate(param.config_of(values)))
    assert np.allclose(loaded.rotation, rig.mount.rotation, atol=1e-6)
    assert np.allclose(loaded.offset, rig.mount.offset, atol=1e-6)
    # The two offset directions and both tilt axes are across the servo axis.
    for vector in (param.radial, param.normal):
        assert abs(vector @ rig.mount.axis) < 1e-12
    roll, pitch, yaw = 0.1, -0.2, 0.3
    assert calibration.rpy_of_matrix(rpy_matrix(roll, pitch, yaw)) == pytest.approx((roll, pitch, yaw))
    assert isinstance(rig.mount, Mount)


def test_student_recording_zero_from_sweep_centre(tmp_path):
    # Unstamped whole-degree angles 0-180 (90 = centre): the zero comes from the middle of the sweep.
    bag, truth = simulate(tmp_path, "student", {"mount": "perpendicular"}, 20, 0.06,
                          extra=("--format", "student", "--limits", "-80", "80"))
    out = tmp_path / "out.yaml"
    run("calibrate_sweep", bag, "--config", start_config(tmp_path, "perpendicular"), "--estimate", "lag",
        "--lag-range", "0", "0.2", "--servo-zero-from", "sweep-centre", "-o", out)
    calibrated = configuration.validate(yaml.safe_load(out.read_text()))
    assert calibrated["angle_units"] == "deg"
    assert calibrated["servo_zero"] == pytest.approx(-90.0, abs=0.2)
    # Whole-degree angles stamped on receipt: the README's 2 ms goal (measured here 1.4 ms).
    assert abs(calibrated["servo_lag"] - truth["config"]["servo_lag"]) < 2e-3


def test_a_recording_without_opposite_passes_reports_no_consistency_not_nan(tmp_path):
    """Two seconds of one sweep direction: nothing to compare forward with backward. The tool warns, keeps
    the starting values and says the consistency was not measured (it printed and wrote "nan mm")."""
    bag, _ = simulate(tmp_path, "short", {"mount": "perpendicular"}, "2", "0.03")
    out = tmp_path / "short.yaml"
    result = run("calibrate_sweep", bag, "--config", start_config(tmp_path, "perpendicular"), "-o", out)
    assert "forward/backward consistency: not measured" in result.stdout, result.stdout
    assert "nan" not in result.stdout and "nan" not in out.read_text()
