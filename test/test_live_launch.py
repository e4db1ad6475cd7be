"""The launch files: all parse with their arguments (robot.launch only parses: rosserial_python and the
serial devices are not on this machine), sim.launch and replay.launch run for real and produce clouds."""
import subprocess

import pytest
import rosgraph
import yaml
from roslaunch.config import load_config_default

import bagtools
from test_live_support import REPO, Processes, wait_for

LAUNCH_ARGS = {
    "robot.launch": [[], ["mount:=parallel", "lidar_port:=/dev/ttyUSB1", "arduino_port:=/dev/ttyACM3", "rviz:=true"],
                     ["arduino:=false"], ["rviz:=true", "fixed_frame:=odom"]],
    "replay.launch": [["bag:=/tmp/x.bag"], ["bag:=/tmp/x.bag", "scan_stamp:=end", "servo_lag:=0.05", "loop:=true",
                                            "rviz:=false"], ["bag:=/tmp/x.bag", "fixed_frame:=odom"]],
    "sim.launch": [[], ["mount:=parallel", "rviz:=false", "speed:=45"], ["fixed_frame:=map"]],
}


def roslaunch(*argv, timeout=60):
    return subprocess.run(["roslaunch"] + list(argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          universal_newlines=True, timeout=timeout)


@pytest.mark.parametrize("launch,args", [(name, args) for name, combos in LAUNCH_ARGS.items() for args in combos])
def test_launch_files_parse(roscore, launch, args):
    nodes = roslaunch("--nodes", "lidar_sweep", launch, *args)
    assert nodes.returncode == 0, nodes.stderr
    names = set(nodes.stdout.split())
    assert "/sweep_assembler" in names
    assert ("/rviz" in names) == ("rviz:=true" in args or (launch != "robot.launch" and "rviz:=false" not in args))
    params = roslaunch("--dump-params", "lidar_sweep", launch, *args)
    assert params.returncode == 0, params.stderr
    values = yaml.safe_load(params.stdout)
    mount = "parallel" if "mount:=parallel" in args else "perpendicular"
    assert values["/sweep_assembler/mount"] == mount
    # fixed_frame: passed to the node when given (else the config's, off), and RViz's fixed frame follows it.
    fixed = next((a.split(":=", 1)[1] for a in args if a.startswith("fixed_frame:=")), "")
    assert values.get("/sweep_assembler/fixed_frame", "") == fixed
    if "/rviz" in names:
        rviz = roslaunch("--args", "/rviz", "lidar_sweep", launch, *args)
        assert rviz.returncode == 0, rviz.stderr
        assert (" -f %s" % (fixed or "sweep_base")) in rviz.stdout and "lidar_sweep.rviz" in rviz.stdout
    if launch == "robot.launch":
        assert ("/servo_arduino" in names) == ("arduino:=false" not in args)
        assert {"/ld19_driver", "/sweep_base_on_robot"} <= names
        expected_port = "/dev/ttyUSB1" if "lidar_port:=/dev/ttyUSB1" in args else "/dev/ttyUSB0"
        assert values["/ld19_driver/port"] == expected_port
        if "/servo_arduino" in names:
            assert values["/servo_arduino/port"] == ("/dev/ttyACM3" if "arduino_port:=/dev/ttyACM3" in args
                                                     else "/dev/ttyACM0")
        # rosserial_python is not packaged for Debian: check what the launch file names by loading it the way
        # roslaunch does (without resolving the executables).
        config = load_config_default([(str(REPO / "launch" / launch), list(args))], None)
        kinds = {"/" + n.name: (n.package, n.type) for n in config.nodes}
        if "/servo_arduino" in names:
            assert kinds["/servo_arduino"] == ("rosserial_python", "serial_node.py")
        assert kinds["/ld19_driver"] == ("lidar_sweep", "ld19_driver")
        assert kinds["/sweep_assembler"] == ("lidar_sweep", "sweep_assembler")
        assert kinds["/sweep_base_on_robot"] == ("tf2_ros", "static_transform_publisher")
    if launch == "replay.launch":
        assert values["/use_sim_time"] is True
        player = roslaunch("--args", "/player", "lidar_sweep", launch, *args)
        assert player.returncode == 0 and "--clock" in player.stdout and "/tmp/x.bag" in player.stdout
        assert (" -l " in player.stdout) == ("loop:=true" in args)
        if "scan_stamp:=end" in args:
            assert values["/sweep_assembler/scan_stamp"] == "end"
            assert values["/sweep_assembler/servo_lag"] == pytest.approx(0.05)


def wait_for_cloud(procs, timeout=90):
    """The width of the first sweep/cloud message, read by the real rostopic."""
    echo = procs.start("echo", ["rostopic", "echo", "-n", "1", "/sweep/cloud/width"])
    try:
        echo.wait(timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError("no sweep/cloud within %d s\n%s" % (timeout, procs.describe()))
    numbers = [line for line in procs.log(echo).splitlines() if line.strip().isdigit()]
    assert numbers, procs.describe()
    return int(numbers[0])


def test_sim_launch_runs(roscore, tmp_path):
    procs = Processes(tmp_path)
    try:
        procs.start("launch", ["roslaunch", "lidar_sweep", "sim.launch", "rviz:=false", "speed:=90"])
        assert wait_for_cloud(procs) > 3000     # a pass of 2 s at 90 deg/s
        assert "sweep_sim: scene 'room'" in procs.log(procs.procs[0])
    finally:
        for proc in procs.procs:
            procs.stop(proc, timeout=40)    # roslaunch ends its nodes (their own sessions) on SIGINT
        procs.close()


def test_replay_launch_runs(roscore, tmp_path):
    bag = tmp_path / "wall.bag"
    bagtools.write_wall_bag(str(bag), duration=12.0, lag=0.03, scan_stamp="end")
    procs = Processes(tmp_path)
    master = rosgraph.Master("/lidar_sweep_live_test")
    try:
        procs.start("launch", ["roslaunch", "lidar_sweep", "replay.launch", "bag:=%s" % bag, "rviz:=false",
                               "scan_stamp:=end", "servo_lag:=0.03", "rate:=2", "delay:=1"])
        assert wait_for_cloud(procs) > 1000
        wait_for(lambda: master.getParam("/use_sim_time"), 10, "use_sim_time", procs=procs)
    finally:
        for proc in procs.procs:
            procs.stop(proc, timeout=40)    # roslaunch ends its nodes (their own sessions) on SIGINT
        procs.close()
        if master.hasParam("/use_sim_time"):
            master.deleteParam("/use_sim_time")
