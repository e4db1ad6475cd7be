"""Shared fixtures: a real roscore on a free port, paths to shared data and to the repository."""
import os
import socket
import subprocess
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO / ".." / "shared" / "data").resolve()
REAL_BAG = SHARED_DATA / "ld19_room_static.bag"


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def roscore(tmp_path_factory):
    """Start a real roscore for the session and point ROS_MASTER_URI at it; yields the URI."""
    port = _free_port()
    uri = "http://127.0.0.1:%d" % port
    env = dict(os.environ, ROS_MASTER_URI=uri, ROS_HOSTNAME="127.0.0.1",
               ROS_LOG_DIR=str(tmp_path_factory.mktemp("roslog")))
    proc = subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    os.environ.update(ROS_MASTER_URI=uri, ROS_HOSTNAME="127.0.0.1", ROS_LOG_DIR=env["ROS_LOG_DIR"])
    deadline = time.time() + 30
    import rosgraph
    while not rosgraph.is_master_online(uri):
        if time.time() > deadline or proc.poll() is not None:
            proc.kill()
            raise RuntimeError("roscore did not come up on %s" % uri)
        time.sleep(0.2)
    yield uri
    os.killpg(proc.pid, 15)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)


@pytest.fixture
def real_bag():
    """The real LD19 recording in ../shared/data; skips, saying why, when it is absent, except under CI=true
    (CI always has the shared data, so a missing file there is a failure nobody would notice as a skip)."""
    if not REAL_BAG.is_file():
        message = "real recording %s is absent (shared data not laid out beside the repository)" % REAL_BAG
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message + "; CI=true, so this is a failure, not a skip")
        pytest.skip(message)
    return REAL_BAG
