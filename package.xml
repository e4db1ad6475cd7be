<?xml version="1.0"?>
<package format="3">
  <name>lidar_sweep</name>
  <version>0.1.0</version>
  <description>3D point clouds from a 2D LiDAR (LDROBOT LD19) swept by a hobby servo: LD19 driver, sweep
    assembler, rosbag-to-cloud conversion, rig simulator, calibration and Arduino firmware.</description>
  <maintainer email="dev@lidar-sweep.invalid">lidar_sweep developers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>catkin</buildtool_depend>
  <build_depend>message_generation</build_depend>
  <build_export_depend>message_runtime</build_export_depend>
  <exec_depend>message_runtime</exec_depend>

  <depend>std_msgs</depend>
  <depend>sensor_msgs</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rospy</exec_depend>
  <exec_depend>rosbag</exec_depend>
  <exec_depend>roslz4</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>diagnostic_updater</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosserial_python</exec_depend>
  <exec_depend>rviz</exec_depend>
  <exec_depend condition="$ROS_PYTHON_VERSION == 3">python3-numpy</exec_depend>
  <exec_depend condition="$ROS_PYTHON_VERSION == 3">python3-yaml</exec_depend>
  <exec_depend condition="$ROS_PYTHON_VERSION == 3">python3-serial</exec_depend>
  <exec_depend condition="$ROS_PYTHON_VERSION == 3">python3-scipy</exec_depend>
  <!-- offline tools only (bag_to_cloud files and previews, calibration); never imported by live nodes -->
  <exec_depend condition="$ROS_PYTHON_VERSION == 3">python3-open3d-pip</exec_depend>
  <!-- offline tools only, for rosbag2 recordings and custom message types: the pip package rosbags (0.9.23 on
       Python 3.8), installed by pip install -r requirements-venv.txt. Not an exec_depend: no rosdep key for it
       is known to exist, and an unknown key would make `rosdep install` fail on every robot. Where a key
       python3-rosbags-pip is available:
       <exec_depend condition="$ROS_PYTHON_VERSION == 3">python3-rosbags-pip</exec_depend> -->

  <test_depend>rostest</test_depend>
  <test_depend condition="$ROS_PYTHON_VERSION == 3">python3-pytest</test_depend>
  <test_depend>laser_geometry</test_depend>
  <test_depend condition="$ROS_PYTHON_VERSION == 3">python3-pil</test_depend>
</package>
