<!-- A recording through the live assembler on the bag's clock, viewed in RViz.
     roslaunch lidar_sweep replay.launch bag:=/path/rec.bag [mount:=parallel] [scan_stamp:=end] [servo_lag:=0.05]
     [fixed_frame:=odom] (the recording's /tf and /tf_static move every point by the robot's pose) -->
<launch>
  <arg name="bag" doc="rosbag with /scan and /servo/angle"/>
  <arg name="mount" default="perpendicular" doc="perpendicular | parallel: which config/MOUNT.yaml to load"/>
  <arg name="config" default="$(find lidar_sweep)/config/$(arg mount).yaml"/>
  <arg name="scan_stamp" default="" doc="start | end, overrides the config (end: the manufacturer's driver)"/>
  <arg name="servo_lag" default="" doc="s, overrides the config"/>
  <arg name="rate" default="1" doc="playback speed factor"/>
  <arg name="delay" default="2" doc="s between advertising the topics and playing (lets the assembler connect)"/>
  <arg name="loop" default="false"/>
  <arg name="rolling_window" default="0" doc="s of newest points on sweep/cloud_live (0: off)"/>
  <arg name="fixed_frame" default="" 
       doc="e.g. odom: every point moved by the robot's pose (TF) at its beam time, clouds in that frame (empty: off)"/>
  <arg name="rviz_fixed_frame" value="$(eval arg('fixed_frame') or 'sweep_base')" doc="RViz follows the clouds' frame"/>
  <arg name="rviz" default="true"/>

  <param name="/use_sim_time" value="true"/>

  <node unless="$(arg loop)" pkg="rosbag" type="play" name="player" output="screen"
        args="--clock -d $(arg delay) -r $(arg rate) $(arg bag)"/>
  <node if="$(arg loop)" pkg="rosbag" type="play" name="player" output="screen"
        args="--clock -l -d $(arg delay) -r $(arg rate) $(arg bag)"/>

  <node pkg="lidar_sweep" type="sweep_assembler" name="sweep_assembler" output="screen">
    <rosparam command="load" file="$(arg config)"/>
    <param if="$(eval arg('scan_stamp') != '')" name="scan_stamp" value="$(arg scan_stamp)"/>
    <param if="$(eval arg('servo_lag') != '')" name="servo_lag" type="double" value="$(arg servo_lag)"/>
    <param name="rolling_window" value="$(arg rolling_window)"/>
    <param if="$(eval arg('fixed_frame') != '')" name="fixed_frame" value="$(arg fixed_frame)"/>
  </node>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(find lidar_sweep)/config/lidar_sweep.rviz -f $(arg rviz_fixed_frame)"/>
</launch>
