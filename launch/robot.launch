<!-- The robot: the servo Arduino (rosserial), the LD19, the sweep assembler, the rig's place on the robot, RViz.
     roslaunch lidar_sweep robot.launch mount:=parallel lidar_port:=/dev/ttyUSB0 arduino_port:=/dev/ttyACM0 rviz:=true
     [fixed_frame:=odom] (a driving robot: the clouds in its odometry frame, from TF) -->
<launch>
  <arg name="mount" default="perpendicular" doc="perpendicular | parallel: which config/MOUNT.yaml to load"/>
  <arg name="config" default="$(find lidar_sweep)/config/$(arg mount).yaml" doc="the assembler's configuration keys"/>
  <arg name="lidar_port" default="/dev/ttyUSB0" doc="serial port of the LD19"/>
  <arg name="lidar_baud" default="230400"/>
  <arg name="arduino_port" default="/dev/ttyACM0" doc="serial port of the servo Arduino (rosserial)"/>
  <arg name="arduino_baud" default="57600"/>
  <arg name="arduino" default="true" doc="start rosserial_python's serial_node (false: servo/angle comes from elsewhere)"/>
  <arg name="rviz" default="false"/>
  <arg name="base_frame" default="base_link" doc="the robot frame the sweep base is fixed to"/>
  <arg name="sweep_pose" default="0 0 0.3 0 0 0" doc="x y z yaw pitch roll of sweep_base in base_frame (m, rad)"/>
  <arg name="rolling_window" default="0" doc="s of newest points on sweep/cloud_live (0: off)"/>
  <arg name="fixed_frame" default="" 
       doc="e.g. odom: every point moved by the robot's pose (TF) at its beam time, clouds in that frame (empty: off)"/>
  <arg name="rviz_fixed_frame" value="$(eval arg('fixed_frame') or 'sweep_base')" doc="RViz follows the clouds' frame"/>

  <node if="$(arg arduino)" pkg="rosserial_python" type="serial_node.py" name="servo_arduino" output="screen"
        respawn="true" respawn_delay="2">
    <param name="port" value="$(arg arduino_port)"/>
    <param name="baud" value="$(arg arduino_baud)"/>
  </node>

  <node pkg="lidar_sweep" type="ld19_driver" name="ld19_driver" output="screen">
    <param name="port" value="$(arg lidar_port)"/>
    <param name="baud" value="$(arg lidar_baud)"/>
    <param name="frame_id" value="laser"/>
  </node>

  <node pkg="lidar_sweep" type="sweep_assembler" name="sweep_assembler" output="screen">
    <rosparam command="load" file="$(arg config)"/>
    <param name="laser_frame" value="laser"/>
    <param name="rolling_window" value="$(arg rolling_window)"/>
    <param if="$(eval arg('fixed_frame') != '')" name="fixed_frame" value="$(arg fixed_frame)"/>
  </node>

  <node pkg="tf2_ros" type="static_transform_publisher" name="sweep_base_on_robot"
        args="$(arg sweep_pose) $(arg base_frame) sweep_base"/>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(find lidar_sweep)/config/lidar_sweep.rviz -f $(arg rviz_fixed_frame)"/>
</launch>
