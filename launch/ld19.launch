<!-- LD19 / LD06 driver: sensor_msgs/LaserScan on scan (relative: push a namespace to rename), diagnostics on
     /diagnostics. roslaunch lidar_sweep ld19.launch port:=/dev/ttyUSB0 bins:=720
     Parameters are described in docs/ld19_driver.md. -->
<launch>
  <arg name="port" default="/dev/ttyUSB0"/>
  <arg name="frame_id" default="laser"/>
  <arg name="bins" default="0" doc="0: the sensor's own beam count; N > 0: exactly N fixed bins (slam_toolbox, costmaps)"/>
  <arg name="direction" default="ccw" doc="ccw: REP-103 beam order; sensor: the sensor's clockwise order"/>
  <arg name="crop_windows" default="[]" doc="[[from_deg, to_deg], ...] REP-103 bearings whose beams read NaN"/>

  <node pkg="lidar_sweep" type="ld19_driver" name="ld19_driver" output="screen">
    <param name="port" value="$(arg port)"/>
    <param name="frame_id" value="$(arg frame_id)"/>
    <param name="bins" value="$(arg bins)"/>
    <param name="direction" value="$(arg direction)"/>
    <rosparam param="crop_windows" subst_value="true">$(arg crop_windows)</rosparam>
  </node>
</launch>
