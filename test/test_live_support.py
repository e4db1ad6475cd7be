"""Helpers of the live tests (no tests here): child processes in their own process groups that are always
killed, waiting on the master's graph with timeouts, recording topics with the real rosbag record."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import rosgraph

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


class Processes:
    """Child processes, each in its own session; ``close`` ends every group (TERM, then KILL)."""

    def __init__(self, log_dir):
        self.log_dir = Path(log_dir)
        self.procs = []

    def start(self, name, argv, env=None):
        log = open(str(self.log_dir / (name + ".log")), "w")
        proc = subprocess.Popen([str(a) for a in argv], stdout=log, stderr=subprocess.STDOUT,
                                env=dict(os.environ, **(env or {})), start_new_session=True,
                                cwd=str(self.log_dir))
        proc.name, proc.log_file, proc.log_path = name, log, self.log_dir / (name + ".log")
        self.procs.append(proc)
        return proc

    def log(self, proc):
        proc.log_file.flush()
        return proc.log_path.read_text(errors="replace")

    def stop(self, proc, sig=signal.SIGINT, timeout=40):
        """Ask a process group to end (SIGINT lets rosbag record close its bag), then kill it."""
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        # The leader may end before the rest of its group (rosbag record's Python wrapper before the recorder
        # that is still closing the bag): let the group finish too before anything is killed.
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and _group_alive(proc.pid):
            time.sleep(0.1)
        self._kill(proc)

    def _kill(self, proc):
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
            except (ProcessLookupError, PermissionError):
                break
            try:
                proc.wait(5)
                # The group may hold more processes than the leader (roslaunch's children).
            except subprocess.TimeoutExpired:
                continue
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        proc.log_file.close()

    def close(self):
        for proc in reversed(self.procs):
            if not proc.log_file.closed:
                self._kill(proc)
        self.procs = []

    def describe(self):
        """The tail of every log, for an assertion message."""
        parts = []
        for proc in self.procs:
            try:
                text = proc.log_path.read_text(errors="replace")
            except OSError:
                text = ""
            parts.append("--- %s (rc %s)\n%s" % (proc.name, proc.poll(), text[-2500:]))
        return "\n".join(parts)


def _group_alive(pgid):
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def wait_for(predicate, timeout, what, interval=0.2, procs=None):
    """Poll ``predicate`` until it returns a true value (returned) or ``timeout`` s pass (AssertionError)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError("timed out after %.0f s waiting for %s\n%s"
                                 % (timeout, what, procs.describe() if procs else ""))
        time.sleep(interval)


def graph():
    """(publishers, subscribers) of the master: topic -> set of node names."""
    master = rosgraph.Master("/lidar_sweep_live_test")
    publishers, subscribers, _ = master.getSystemState()
    return ({t: set(n) for t, n in publishers}, {t: set(n) for t, n in subscribers})


def subscribed(topic, node=None):
    def check():
        subscribers = graph()[1].get(topic, set())
        return bool(subscribers) if node is None else node in subscribers
    return check


def published(topic, node=None):
    def check():
        publishers = graph()[0].get(topic, set())
        return bool(publishers) if node is None else node in publishers
    return check


def assembler_argv(name, namespace="/", **params):
    argv = [PY, REPO / "scripts" / "sweep_assembler", "__name:=%s" % name, "__ns:=%s" % namespace]
    for key, value in params.items():
        argv.append("_%s:=%s" % (key, value))
    return argv


def sim_argv(name, namespace="/", *options):
    return [PY, "-m", "lidar_sweep.nodes.sweep_sim_node", "__name:=%s" % name, "__ns:=%s" % namespace] + list(options)


def record_argv(path, topics, name):
    return ["rosbag", "record", "--tcpnodelay", "-O", str(path), "__name:=%s" % name] + list(topics)


def read_recording(path, topic):
    """[(receive time s, message)] on ``topic`` of a bag rosbag record wrote (a recorder that was killed
    before it closed its bag leaves it .active: reindexed then)."""
    import rosbag
    path = Path(path)
    active = Path(str(path) + ".active")
    if not path.exists() and active.exists():
        folder = path.parent / "reindexed"
        folder.mkdir(exist_ok=True)
        subprocess.run(["rosbag", "reindex", "--output-dir", str(folder), str(active)], timeout=60,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        reindexed = folder / active.name
        if reindexed.exists():
            reindexed.replace(path)
    with rosbag.Bag(str(path)) as bag:
        return [(t.to_sec(), msg) for _, msg, t in bag.read_messages(topics=[topic])]


def diagnostics_values(recording_path, node_name):
    """Key-value dict of the node's last diagnostic status in a recording of /diagnostics."""
    last = {}
    for _, msg in read_recording(recording_path, "/diagnostics"):
        for status in msg.status:
            if status.name.startswith(node_name.strip("/") + ":"):
                last = {v.key: v.value for v in status.values}
                last["_message"] = status.message
    return last


def stall(pid, seconds):
    """Stop a process for ``seconds`` (SIGSTOP, SIGCONT), as a busy machine may."""
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def wait_for_scans(procs, node, count, timeout=90):
    """Wait until the node's diagnostics say it has received ``count`` scans (its callbacks are done with
    them by then), read by the real rostopic echo with a filter."""
    prefix = node.strip("/") + ":"
    expression = ("any(v.key == 'scans received' and int(v.value) >= %d for s in m.status "
                  "if s.name.startswith('%s') for v in s.values)" % (count, prefix))
    echo = procs.start("diagnostics_echo", ["rostopic", "echo", "-n", "1", "--filter", expression, "/diagnostics"])
    try:
        echo.wait(timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError("the node did not report %d scans received within %d s\n%s"
                             % (count, timeout, procs.describe()))
    time.sleep(1.0)      # its last cloud on its way to the recorder
