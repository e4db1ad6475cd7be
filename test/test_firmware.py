"""The firmware's own builds: host unit tests of the shared ServoSweep library, and the AVR build's size."""
import re
from pathlib import Path

import pytest

from lidar_sweep.servo_link import FrameDecoder, Sample

from servo_simcheck import make_firmware

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
UNO_FLASH = 32256  # 32 KiB less the 512-byte optiboot bootloader
UNO_RAM = 2048


def make(*targets):
    try:
        return make_firmware(FIRMWARE, *targets)
    except RuntimeError as exc:
        pytest.fail(str(exc))


@pytest.fixture(scope="module")
def host_test_output():
    return make("host-tests")


def test_host_unit_tests_pass(host_test_output):
    m = re.search(r"\[  PASSED  \] (\d+) tests", host_test_output)
    assert m, host_test_output[-3000:]
    assert int(m.group(1)) >= 17
    assert "FAILED" not in host_test_output


def test_python_decoder_reads_the_firmware_golden_frame(host_test_output):
    m = re.search(r"golden sample frame:((?: [0-9A-F]{2})+)", host_test_output)
    assert m, "the C++ frame test did not print its golden frame"
    frame = bytes(int(b, 16) for b in m.group(1).split())
    decoder = FrameDecoder(byte_time=1e-4)
    out = decoder.feed(b"\x00\xa5" + frame, 5.0)  # junk and a false sync first
    assert len(out) == 1 and isinstance(out[0], Sample)
    s = out[0]
    assert (s.seq, s.t_edge_us, s.tx_lag_us, s.width_ticks) == (7, 0x12345678, 321, 3200)
    assert s.angle == pytest.approx(-0.1745)
    assert s.end_time == 5.0


def test_avr_build_fits_the_uno_with_room_to_spare():
    out = make("size")
    flash = int(re.search(r"Program:\s+(\d+) bytes", out).group(1))
    ram = int(re.search(r"Data:\s+(\d+) bytes", out).group(1))
    assert flash < UNO_FLASH * 0.5, out
    assert ram < UNO_RAM * 0.5, out  # the rest is stack, which the interrupt and float code need
