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
    figures = [(float(a), float(b)) for a, b in re.findall(r"RMS\s+([0-9.]+) mm\s+p95\s+([0-9.]+) mm", result.stdout)]
    assert len(figures) == 2, result.stdout
    (rms, p95), (rms_lag0, p95_lag0) = figures
    # With the true lag the cloud sits at the LD19's noise floor: the published figure (README, bench_offline,
    # per beam with the true lag) is 8.1 / 16.5 mm; the bounds are 1.5 times that. With lag 0 it does not.
    assert rms < 1.5 * 8.1 and p95 < 1.5 * 16.5, result.stdout
    assert rms > 7.0, result.stdout               # sigma 10 mm along the beam is about 8 mm across surfaces
    assert rms_lag0 > 1.5 * rms and p95_lag0 > 1.5 * p95, result.stdout
    assert "scans:" in result.stdout and "points:" in result.stdout
    assert not [f for f in os.listdir(str(out)) if ".part" in f]
