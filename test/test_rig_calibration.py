"""calibrate_sweep tells forward from reverse beam order on recordings in the drivers' layouts,
read as rosbag2 (mcap): a wrong order makes the forward and backward passes disagree at every lag."""
import pytest
import yaml
from rigbags import write_rig_recording

from lidar_sweep.tools import calibrate_sweep


@pytest.mark.parametrize("layout,expected", [("ldlidar_stl_ros", "reverse"), ("forward_end", "forward")])
def test_calibrate_sweep_finds_the_beam_order(tmp_path, capsys, layout, expected):
    path = str(tmp_path / "rec")
    flags = write_rig_recording(path, "mcap", "servo", layout=layout, duration=16.0)
    flags = [f for f in flags if f not in ("--beam-order", "reverse")]       # not told
    out = tmp_path / "calibrated.yaml"
    assert calibrate_sweep.main([path, "-o", str(out), "--estimate", "lag"] + flags) == 0
    printed = capsys.readouterr().out
    assert "beam order: %s fits" % expected in printed
    written = yaml.safe_load(out.read_text())
    assert written["beam_order"] == expected
    assert written["servo_lag"] == pytest.approx(0.05, abs=0.004)


def test_a_given_beam_order_is_kept_and_the_disagreement_said(tmp_path, capsys):
    path = str(tmp_path / "rec")
    flags = write_rig_recording(path, "mcap", "servo", layout="ldlidar_stl_ros", duration=16.0)
    flags = [f for f in flags if f != "reverse"] + ["forward"]        # told the wrong order
    out = tmp_path / "calibrated.yaml"
    assert calibrate_sweep.main([path, "-o", str(out), "--estimate", "lag"] + flags) == 0
    printed = capsys.readouterr().out
    assert "reverse fits" in printed and "but beam_order forward was given, so kept" in printed
    assert yaml.safe_load(out.read_text())["beam_order"] == "forward"
