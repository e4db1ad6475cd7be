"""Outputs written whole or not at all: full disks, I/O errors, outputs that are inputs, folders,
stale per-sweep files, modes, SIGINT/SIGTERM; and the imports that --help and a plain PLY run need.

The full disk is real where the machine allows it: a 256 KiB tmpfs mounted by the test (we run as root);
elsewhere those tests skip and the fake full-disk / I/O-error writers below still run.
"""
import errno
import hashlib
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rosbag

from lidar_sweep import cloud_io
from lidar_sweep.cloud_io import OutputError

from bagtools import write_wall_bag

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LEFTOVER_SUFFIXES = (".ply", ".pcd", ".png", ".bag", ".part", ".yaml")


def run(*args, timeout=120, umask=None, env=None):
    """Run the installed executable as rosrun would; returns (exit status, stdout, stderr)."""
    result = subprocess.run(["rosrun", "lidar_sweep"] + [str(a) for a in args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, universal_newlines=True, timeout=timeout,
                            stdin=subprocess.DEVNULL, env=env,
                            preexec_fn=None if umask is None else (lambda: os.umask(umask)))
    return result.returncode, result.stdout, result.stderr


@pytest.fixture(scope="module")
def wall_bag(tmp_path_factory):
    """16 s of the wall: 5 sweep passes, ~80 k points (1.6 MB of cloud: far more than the tiny disk)."""
    path = tmp_path_factory.mktemp("outputs") / "wall.bag"
    write_wall_bag(str(path), duration=16.0)
    return path


@pytest.fixture
def tiny(tmp_path):
    """A 256 KiB tmpfs: a real full disk."""
    folder = tmp_path / "tiny"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(folder)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True)
    if mounted.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (%s); the fake full-disk writer tests cover this case"
                    % mounted.stdout.strip())
    yield folder
    subprocess.run(["umount", str(folder)], check=True)


def leftovers(*folders):
    return sorted(name for folder in folders for name in os.listdir(str(folder))
                  if name.endswith(LEFTOVER_SUFFIXES) or ".part" in name)


def expect_refusal(status, stdout, stderr, message):
    """Exit 2, one line on stderr holding ``message``, no traceback, no summary."""
    assert status == 2, (status, stdout, stderr)
    assert "Traceback" not in stderr, stderr
    assert len(stderr.strip().splitlines()) == 1, stderr
    assert message in stderr, stderr
    assert ".part" not in stderr, stderr       # the real output is named, never the temporary file
    assert "bag_to_cloud: " not in stdout


# ------------------------------------------------------------------------------------- a real full disk

@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_full_disk_merged_cloud(wall_bag, tiny, suffix):
    out = tiny / ("x" + suffix)
    status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", out, "--scan-stamp", "end")
    expect_refusal(status, stdout, stderr, "%s: cannot write: No space left on device" % out)
    assert leftovers(tiny) == []


def test_full_disk_per_sweep_commits_nothing(wall_bag, tiny):
    status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", tiny / "s.ply", "--per-sweep", "--scan-stamp",
                                 "end")
    assert "s_0" in stderr and "cannot write: No space left on device" in stderr
    expect_refusal(status, stdout, stderr, "cannot write")
    assert leftovers(tiny) == []


def test_full_disk_bag_out(wall_bag, tiny, tmp_path):
    out = tmp_path / "fine.ply"
    bag_out = tiny / "clouds.bag"
    status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", out, "--bag-out", bag_out, "--scan-stamp", "end")
    expect_refusal(status, stdout, stderr, "%s: cannot write: No space left on device" % bag_out)
    assert leftovers(tiny) == [] and not out.exists()    # all outputs or none


def test_full_disk_sweep_sim(tiny):
    out = tiny / "sim.bag"
    status, stdout, stderr = run("sweep_sim", "--duration", "10", "-o", out)
    assert status == 2, (stdout, stderr)
    assert stderr.strip() == "sweep_sim: error: %s: cannot write: No space left on device" % out
    assert leftovers(tiny) == []


def test_read_only_folder_refused_before_work(wall_bag, tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(folder)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if mounted.returncode != 0:
        os.chmod(str(folder), 0o555)
        if os.access(str(folder), os.W_OK):
            pytest.skip("no read-only folder can be made here (root ignores modes, mount is not allowed)")
    try:
        status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", folder / "x.ply")
        expect_refusal(status, stdout, stderr, "%s: folder %s is not writable" % (folder / "x.ply", folder))
    finally:
        if mounted.returncode == 0:
            subprocess.run(["umount", str(folder)], check=True)
    assert leftovers(folder) == []


# ---------------------------------------------------- a fake full disk / failing disk, in the process

class FullDisk:
    """A file on a disk with ``room`` bytes left: what fits is written, then ENOSPC (as write(2) does)."""

    def __init__(self, path, mode, room=3000):
        self.stream = open(path, mode)
        self.room = room

    def write(self, data):
        data = bytes(data)
        fits = data[: self.room]
        self.stream.write(fits)
        self.room -= len(fits)
        if len(fits) < len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return len(data)

    def __getattr__(self, name):
        return getattr(self.stream, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stream.close()


def full_disk(monkeypatch):
    """Writes of cloud_io's files fail as on a full disk; its reads are untouched."""
    monkeypatch.setattr(cloud_io, "open", lambda path, mode="r", *a, **k: FullDisk(path, mode) if "w" in mode
                        else open(path, mode, *a, **k), raising=False)


def broken_disk(monkeypatch):
    """The data is taken, but flushing it to the disk fails (EIO, as a failing disk or a lost NFS server)."""
    def fsync(fd):
        raise OSError(errno.EIO, os.strerror(errno.EIO))
    monkeypatch.setattr(cloud_io.os, "fsync", fsync)


def fake_short_writer(self, *parts):
    """One that loses the end of the data without any error (what Open3D's writer did on a full disk)."""
    data = b"".join(bytes(np.ascontiguousarray(p).view(np.uint8)) if isinstance(p, np.ndarray) else p
                    for p in parts)
    with open(self.temp, "wb") as stream:
        stream.write(data[: len(data) - 60])
    return len(data) - 60


def run_in_process(argv, capsys):
    from lidar_sweep.tools import bag_to_cloud
    status = bag_to_cloud.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.parametrize("disk, reason", [(full_disk, "No space left on device"),
                                          (broken_disk, "Input/output error")])
@pytest.mark.parametrize("per_sweep", [False, True])
def test_failing_disk(wall_bag, tmp_path, monkeypatch, capsys, disk, reason, per_sweep):
    disk(monkeypatch)
    out = tmp_path / "x.ply"
    status, stdout, stderr = run_in_process([wall_bag, "-o", out, "--scan-stamp", "end"]
                                            + (["--per-sweep"] if per_sweep else []), capsys)
    named = tmp_path / "x_000.ply" if per_sweep else out
    expect_refusal(status, stdout, stderr, "%s: cannot write: %s" % (named, reason))
    assert leftovers(tmp_path) == []
    assert not cloud_io._PENDING


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_short_write_is_caught_by_the_read_back(tmp_path, monkeypatch, suffix):
    from test_cloud import sample_cloud
    monkeypatch.setattr(cloud_io.AtomicPath, "write_bytes", fake_short_writer)
    out = str(tmp_path / ("x" + suffix))
    with pytest.raises(OutputError, match="^%s: cannot write: the file read back holds" % out):
        cloud_io.write_cloud(out, sample_cloud())
    assert os.listdir(str(tmp_path)) == []


def test_truncated_header_is_caught(tmp_path):
    path = tmp_path / "cut.ply"
    path.write_bytes(cloud_io.cloud_header(".ply", 10)[:-5])
    with pytest.raises(OutputError, match="no PLY header"):
        cloud_io.read_cloud_header(str(path))


# ------------------------------------------------------------------- outputs that are inputs or folders

def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_bag_out_over_the_input_is_refused(wall_bag, tmp_path):
    before = digest(wall_bag)
    link = tmp_path / "link.bag"
    link.symlink_to(wall_bag)
    hard = tmp_path / "hard.bag"
    os.link(str(wall_bag), str(hard))
    for same in (wall_bag, link, hard, tmp_path / ".." / tmp_path.name / "link.bag"):
        status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", tmp_path / "v.ply", "--bag-out", same)
        expect_refusal(status, stdout, stderr, "%s: --bag-out would overwrite the input recording" % same)
    assert digest(wall_bag) == before
    assert not (tmp_path / "v.ply").exists() and leftovers(tmp_path) == ["hard.bag", "link.bag"]


def test_outputs_that_are_one_file_are_refused(tmp_path):
    a = tmp_path / "a.ply"
    link = tmp_path / "b.ply"
    link.symlink_to(a)
    with pytest.raises(OutputError, match="b.ply: --second is also the -o output"):
        cloud_io.check_distinct([("recording", str(tmp_path / "in.bag"))], [("-o", str(a)), ("--second", str(link))])


def test_per_sweep_files_over_an_input_are_refused(wall_bag, tmp_path):
    named = tmp_path / "s_002.ply"      # a recording someone named like a per-sweep file
    named.write_bytes(wall_bag.read_bytes())
    status, stdout, stderr = run("bag_to_cloud", named, "-o", tmp_path / "s.ply", "--per-sweep")
    expect_refusal(status, stdout, stderr, "the per-sweep files of -o %s would overwrite the recording"
                   % (tmp_path / "s.ply"))
    assert digest(named) == digest(wall_bag)


def test_calibrate_output_over_its_config_is_refused(wall_bag, tmp_path):
    config = tmp_path / "rig.yaml"
    config.write_text("mount: perpendicular\n")
    status, stdout, stderr = run("calibrate_sweep", wall_bag, "--config", config, "-o", config)
    assert status == 2 and "Traceback" not in stderr
    assert stderr.strip() == "calibrate_sweep: error: %s: -o would overwrite the input --config file" % config
    assert config.read_text() == "mount: perpendicular\n"


def test_output_that_is_a_folder_is_refused_at_once(wall_bag, tmp_path):
    folder = tmp_path / "cloud.ply"
    folder.mkdir()
    # The recording is cut in half: had the work started, the message would be about that.
    cut = tmp_path / "cut.bag"
    cut.write_bytes(wall_bag.read_bytes()[:200000])
    status, stdout, stderr = run("bag_to_cloud", cut, "-o", folder)
    expect_refusal(status, stdout, stderr, "%s: is a folder, not a file" % folder)
    status, stdout, stderr = run("bag_to_cloud", cut, "-o", tmp_path / "x.ply", "--bag-out", tmp_path)
    assert status == 2 and "Traceback" not in stderr and "must end in .bag" in stderr
    bag_folder = tmp_path / "b.bag"
    bag_folder.mkdir()
    status, stdout, stderr = run("bag_to_cloud", cut, "-o", tmp_path / "x.ply", "--bag-out", bag_folder)
    expect_refusal(status, stdout, stderr, "%s: is a folder, not a file" % bag_folder)
    assert os.listdir(str(folder)) == [] and sorted(os.listdir(str(tmp_path))) == ["b.bag", "cloud.ply", "cut.bag"]


# ------------------------------------------------------- existing outputs, stale per-sweep files, modes

def test_replacing_an_existing_output_is_said(wall_bag, tmp_path):
    out = tmp_path / "x.ply"
    status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", out, "--scan-stamp", "end")
    assert status == 0, stderr
    assert "replaced" not in stdout
    status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", out, "--scan-stamp", "end")
    assert status == 0, stderr
    assert "  replaced existing %s" % out in stdout.splitlines()


def test_per_sweep_removes_stale_numbered_files(wall_bag, tmp_path):
    for index in range(10):                     # a longer earlier run
        (tmp_path / ("s_%03d.ply" % index)).write_text("old")
    for name in ("s_01.ply", "s_extra.ply", "s_005.pcd", "t_007.ply"):     # not of the pattern: kept
        (tmp_path / name).write_text("other")
    status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", tmp_path / "s.ply", "--per-sweep",
                                 "--scan-stamp", "end")
    assert status == 0, stderr
    assert sorted(os.listdir(str(tmp_path))) == sorted(["s_%03d.ply" % i for i in range(5)] + [
        "s_01.ply", "s_extra.ply", "s_005.pcd", "t_007.ply"])
    for index in range(5):
        assert (tmp_path / ("s_%03d.ply" % index)).read_bytes()[:3] == b"ply"
    assert "removed 5 stale per-sweep files of an earlier, longer run: %s" % (tmp_path / "s_005.ply") in stdout
    assert "replaced existing %s" % (tmp_path / "s_000.ply") in stdout


def test_per_sweep_help_says_what_happens_to_stale_files():
    status, stdout, _ = run("bag_to_cloud", "--help")
    assert status == 0
    assert "removed when the new ones are" in " ".join(stdout.split())


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_files_get_the_umask_mode(wall_bag, tmp_path, umask):
    status, _, stderr = run("bag_to_cloud", wall_bag, "-o", tmp_path / "x.pcd", "--bag-out", tmp_path / "c.bag",
                            "--scan-stamp", "end", umask=umask)
    assert status == 0, stderr
    for name in ("x.pcd", "c.bag"):
        assert os.stat(str(tmp_path / name)).st_mode & 0o777 == 0o666 & ~umask, name
    status, _, stderr = run("sweep_sim", "--duration", "1", "-o", tmp_path / "s.bag", umask=umask)
    assert status == 0, stderr
    for name in ("s.bag", "s.truth.yaml"):
        assert os.stat(str(tmp_path / name)).st_mode & 0o777 == 0o666 & ~umask, name


def test_bag_out_is_read_back_whole(wall_bag, tmp_path):
    bag_out = tmp_path / "c.bag"
    status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", tmp_path / "x.ply", "--bag-out", bag_out,
                                 "--scan-stamp", "end")
    assert status == 0, stderr
    with rosbag.Bag(str(bag_out)) as bag:
        assert bag.get_message_count("/sweep/cloud") == 5


# ---------------------------------------------------------------------------------------- interrupts

@pytest.fixture(scope="module")
def long_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("outputs_long") / "long.bag"
    write_wall_bag(str(path), duration=40.0)
    return path


def default_signals():
    """A background job's shell leaves SIGINT ignored, and the tool rightly keeps what its caller ignores: the
    test's child gets the default handling an interactive user has."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.mark.parametrize("signal_number, status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_mid_run_leaves_nothing(long_bag, tmp_path, signal_number, status):
    # The per-sweep and --bag-out temporary files exist from the first pass to the end; the preview's
    # rendering (Open3D's import alone takes seconds) keeps the process in that state long enough to be hit.
    process = subprocess.Popen(["rosrun", "lidar_sweep", "bag_to_cloud", str(long_bag), "-o",
                                str(tmp_path / "s.ply"), "--per-sweep", "--bag-out", str(tmp_path / "c.bag"),
                                "--preview", str(tmp_path / "p.png"), "--scan-stamp", "end", "--jobs", "2"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True,
                               start_new_session=True, preexec_fn=default_signals)
    deadline = time.time() + 60
    while not [name for name in os.listdir(str(tmp_path)) if name.startswith(".s_0")]:
        assert process.poll() is None and time.time() < deadline, process.communicate()
        time.sleep(0.005)
    # rosrun is a shell script that execs python: the process is the tool itself.
    os.kill(process.pid, signal_number)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == status, (stdout, stderr)
    assert stderr.strip() == "bag_to_cloud: interrupted; nothing was written", stderr
    assert os.listdir(str(tmp_path)) == []
    # Nor a process: the reader's child process (--jobs 2) ends with the tool.
    with pytest.raises(ProcessLookupError):
        os.killpg(process.pid, 0)


def test_interrupt_while_open3d_initialises_is_an_interrupt(wall_bag, tmp_path):
    # What Ctrl-C during Open3D's import gives (seen on this machine): ImportError("initialization failed")
    # raised from the KeyboardInterrupt inside its native module. A stand-in open3d that does exactly that:
    fake = tmp_path / "fake" / "open3d"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("try:\n    raise KeyboardInterrupt\nexcept KeyboardInterrupt as error:\n"
                                      "    raise ImportError('initialization failed') from error\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "fake") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    status, stdout, stderr = run("bag_to_cloud", wall_bag, "-o", tmp_path / "x.ply", "--preview",
                                 tmp_path / "p.png", "--scan-stamp", "end", env=env)
    assert status == 130, (stdout, stderr)
    assert "needs Open3D" not in stderr
    assert stderr.strip() == "bag_to_cloud: interrupted; nothing was written"
    assert leftovers(tmp_path) == []


def test_interrupted_import_at_start_up_is_an_interrupt(wall_bag, tmp_path, monkeypatch, capsys):
    # Ctrl-C while NumPy's C module initialises (seen here at ~0.2 s after the start) gives an ImportError
    # ("PyCapsule_Import could not import module ...") raised from the KeyboardInterrupt, not a KeyboardInterrupt.
    from lidar_sweep.tools import bag_to_cloud

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as error:
            raise ImportError("PyCapsule_Import could not import module \"datetime\"") from error
    monkeypatch.setattr(bag_to_cloud, "run", interrupted_import)
    status, stdout, stderr = run_in_process([wall_bag, "-o", tmp_path / "x.ply"], capsys)
    assert (status, stderr) == (130, "bag_to_cloud: interrupted; nothing was written\n")

    def broken_import(args):
        raise ImportError("No module named 'somewhere'")
    monkeypatch.setattr(bag_to_cloud, "run", broken_import)
    with pytest.raises(ImportError, match="somewhere"):      # a real ImportError stays one
        bag_to_cloud.main([str(wall_bag), "-o", str(tmp_path / "x.ply")])


def test_remove_pending_after_an_interrupt(tmp_path):
    before = signal.getsignal(signal.SIGTERM)
    staged = cloud_io.AtomicPath(str(tmp_path / "x.ply"))
    assert os.path.exists(staged.temp) and staged.temp in cloud_io._PENDING
    with pytest.raises(KeyboardInterrupt):
        with cloud_io.interrupt_on_signals():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
    assert os.listdir(str(tmp_path)) == [] and not cloud_io._PENDING
    assert signal.getsignal(signal.SIGTERM) == before      # restored on the way out


# ------------------------------------------------------------------------------- misleading messages

def test_non_finite_points_with_voxels_are_named_as_such(tmp_path):
    import rospy
    from sensor_msgs.msg import LaserScan

    def extra(bag):
        t = 1700000005.0
        bad = LaserScan(ranges=[1.0] * 400, intensities=[1.0] * 400, angle_min=0.0, angle_increment=float("nan"),
                        time_increment=1e-4, scan_time=0.1, range_min=0.02, range_max=12.0)
        bad.header.stamp = rospy.Time.from_sec(t)
        bag.write("/scan", bad, rospy.Time.from_sec(t))
    path = tmp_path / "nan.bag"
    write_wall_bag(str(path), duration=8.0, extra=extra)
    status, stdout, stderr = run("bag_to_cloud", path, "-o", tmp_path / "x.ply", "--voxel", "0.05",
                                 "--scan-stamp", "end")
    assert "Traceback" not in stderr
    assert "m from the origin" not in stderr      # the old message: "more than 52429 m from the origin"
    if status == 0:       # a reader that drops such scans (counted) is right too
        assert "dropped" in stdout
    else:
        expect_refusal(status, stdout, stderr, "non-finite")


# ------------------------------------------------------------------------------------------ imports

def imported_after(code):
    result = subprocess.run([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            universal_newlines=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout.splitlines()[-1].split()


HEAVY = ("numpy", "rospy", "rosbag", "open3d", "scipy", "yaml")


def test_help_imports_nothing_heavy():
    loaded = imported_after("import sys\nfrom lidar_sweep.tools import bag_to_cloud\ntry:\n"
                            "    bag_to_cloud.main(['--help'])\nexcept SystemExit:\n    pass\n"
                            "print('loaded:', *[m for m in %r if m in sys.modules])" % (HEAVY,))
    assert loaded == ["loaded:"], loaded


def test_a_ply_run_does_not_import_open3d(wall_bag, tmp_path):
    loaded = imported_after("import sys\nfrom lidar_sweep.tools import bag_to_cloud\n"
                            "status = bag_to_cloud.main([%r, '-o', %r, '--quiet', '--scan-stamp', 'end'])\n"
                            "print(status, 'open3d' in sys.modules)" % (str(wall_bag), str(tmp_path / "x.ply")))
    assert loaded == ["0", "False"]


def test_mount_names_agree_with_geometry():
    from lidar_sweep.geometry import PRESETS
    from lidar_sweep.tools.recording_args import MOUNTS
    assert tuple(MOUNTS) == tuple(PRESETS)
