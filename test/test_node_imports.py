"""The live nodes must run on a robot without Open3D (Ubuntu 20.04, NumPy 1.17): none of them may import it,
directly or through a core module."""
import subprocess
import sys

NODES = ("lidar_sweep.nodes.sweep_assembler", "lidar_sweep.nodes.ld19_driver", "lidar_sweep.nodes.servo_bridge",
         "lidar_sweep.nodes.sweep_sim_node", "lidar_sweep.tools.sweep_sim")


def test_live_nodes_do_not_import_open3d():
    code = "import sys\n" + "".join("import %s\n" % name for name in NODES) + "print('open3d' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            universal_newlines=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"
