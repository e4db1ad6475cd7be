"""make demo's main job, shortened: simulate, convert, preview, accuracy against the truth."""
import os
import re
import subprocess
import sys


def test_demo_writes_its_outputs_and_reports_accuracy(tmp_path):
    out = tmp_path / "demo"
    result = subprocess.run([sys.executable, "-m", "lidar_sweep.tools.demo", "--out", str(out), "--duration", "12"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True, timeout=300)
    assert result.returncode == 0, result.stderr
    for name in ("room_perpendicular.bag", "room_perpendicular.truth.yaml", "room_perpendicular.ply",
                 "room_perpendicular.png", "room_perpendicular.config.yaml"):
        assert (out / name).stat().st_size > 0, name
    rms = [float(v) for v in re.findall(r"RMS\s+([0-9.]+) mm", result.stdout)]
    assert len(rms) == 2
    # With the true lag the cloud sits at the LD19's noise floor (sigma 10 mm); with lag 0 it does not.
    assert rms[0] < 10.0 < rms[1]
    assert "scans:" in result.stdout and "points:" in result.stdout
    assert not [f for f in os.listdir(str(out)) if ".part" in f]
