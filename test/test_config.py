"""lidar_sweep.config.validate: the one check of every configuration (files, flags, node parameters)."""
import pytest

from lidar_sweep import config as configuration
from lidar_sweep.config import ConfigError


@pytest.mark.parametrize("given, kept", [("sweep_base", "sweep_base"), ("/sweep_base", "sweep_base"),
                                         ("rig/sweep_base", "rig/sweep_base")])
def test_frame_id_is_kept_as_tf2_names_it(given, kept):
    assert configuration.validate({"frame_id": given})["frame_id"] == kept


@pytest.mark.parametrize("frame", ["", "/", "sweep base", " sweep_base", 7, None])
def test_a_frame_id_that_is_no_frame_name_is_refused(frame):
    with pytest.raises(ConfigError, match="frame_id must be a frame name"):
        configuration.validate({"frame_id": frame})


def test_fixed_frame_must_differ_from_frame_id_however_either_is_written():
    for frame_id, fixed in (("sweep_base", "sweep_base"), ("/sweep_base", "sweep_base"), ("sweep_base", "/sweep_base")):
        with pytest.raises(ConfigError, match="fixed_frame must differ from frame_id"):
            configuration.validate({"frame_id": frame_id, "fixed_frame": fixed})


def test_a_voxel_size_must_hold_a_pass():
    """2 × range_max must fit 2^21 voxels: the smallest voxel at range_max 12 m is about 11 µm."""
    assert configuration.validate({"voxel_size": 1.2e-5})["voxel_size"] == 1.2e-5
    with pytest.raises(ConfigError, match="voxel_size 1e-05 m is too small for range_max 12 m"):
        configuration.validate({"voxel_size": 1e-5})
    with pytest.raises(ConfigError, match="too small for range_max 40 m"):
        configuration.validate({"voxel_size": 3e-5, "range_max": 40.0})
    assert configuration.validate({"voxel_size": 0.0})["voxel_size"] == 0.0


def test_keys_and_numbers_as_yaml_may_read_them_are_named():
    with pytest.raises(ConfigError, match="unknown configuration keys: 1, foo"):
        configuration.validate({1: 2, "foo": 3})
    with pytest.raises(ConfigError, match=r"servo_lag must be a finite number, not '3e-2' \(YAML reads that as text: "
                                          r"write 0\.03\)"):
        configuration.validate({"servo_lag": "3e-2"})
    with pytest.raises(ConfigError, match=r"servo_lag must be a finite number, not 'nan'$"):
        configuration.validate({"servo_lag": "nan"})


def test_keep_bearings_wrap_through_zero_as_the_drivers_crop_windows_do():
    """keep_bearings and ~crop_windows are one setting's check and one rule: [350, 10] is the 20° around 0°
    (it was refused as empty for keep_bearings, which the README and filters.in_bearing_windows both read so)."""
    import numpy as np

    from lidar_sweep.filters import bearing_mask
    windows = configuration.validate({"keep_bearings": [[350, 10]]})["keep_bearings"]
    assert windows == [[350.0, 10.0]]
    assert bearing_mask(np.radians([-5.0, 0.0, 5.0, 15.0, 180.0, 355.0]), windows).tolist() == [
        True, True, True, False, False, True]
    assert configuration.bearing_windows("~crop_windows", [[350, 10]]) == windows
    with pytest.raises(ConfigError, match="keep_bearings"):
        configuration.validate({"keep_bearings": [[0, 800]]})
    with pytest.raises(ConfigError, match="keep_bearings entries must be"):
        configuration.validate({"keep_bearings": [[0, 10, 20]]})


def test_a_simulated_recordings_truth_file_gives_its_rig(tmp_path):
    """rec.truth.yaml, which sweep_sim writes beside a recording, was refused as a --config file (unknown keys:
    bag, ...) although the README has bag_to_cloud read its config: section: it is that section."""
    import yaml
    truth = tmp_path / "rec.truth.yaml"
    truth.write_text(yaml.safe_dump({"generator": "sweep_sim", "bag": "rec.bag", "seed": 3,
                                     "config": {"mount": "parallel", "servo_lag": 0.05}}))
    loaded = configuration.load_yaml(str(truth))
    assert loaded == {"mount": "parallel", "servo_lag": 0.05}
    assert configuration.validate(loaded)["mount"] == "parallel"
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump({"bag": "rec.bag", "config": {"mount": "parallel"}}))
    with pytest.raises(ConfigError, match="unknown configuration keys: bag, config"):
        configuration.validate(configuration.load_yaml(str(other)))
