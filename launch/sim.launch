<!-- The whole system without hardware: the live rig simulator, the assembler, RViz.
     roslaunch lidar_sweep sim.launch [mount:=parallel] [scene:=corridor] [speed:=45] [rviz:=false] [fixed_frame:=odom]
                                      [motion:=circle|spin|stop-and-go|straight]
     A driving robot: roslaunch lidar_sweep sim.launch motion:=circle fixed_frame:=odom -->
<launch>
  <arg name="mount" default="perpendicular" doc="perpendicular | parallel"/>
  <arg name="scene" default="room" doc="bundled scene name (config/scenes) or a scene YAML file"/>
  <arg name="speed" default="30" doc="servo speed, deg/s"/>
  <arg name="lag" default="0.05" doc="s by which the simulated shaft trails its reported angle"/>
  <arg name="seed" default="1"/>
  <arg name="rolling_window" default="2.0" doc="s of newest points on sweep/cloud_live (0: off)"/>
  <arg name="fixed_frame" default="" 
       doc="e.g. odom: every point moved by the robot's pose (TF) at its beam time, clouds in that frame (empty: off)"/>
  <arg name="rviz_fixed_frame" value="$(eval arg('fixed_frame') or 'sweep_base')" doc="RViz follows the clouds' frame"/>
  <arg name="motion" default="none" doc="the simulated robot base: none | circle | spin | stop-and-go | straight (odometry on /tf)"/>
  <arg name="rviz" default="true"/>

  <node pkg="lidar_sweep" type="sweep_sim" name="sweep_sim" output="screen">
    <param name="scene" value="$(arg scene)"/>
    <param name="mount" value="$(arg mount)"/>
    <param name="speed" type="double" value="$(arg speed)"/>
    <param name="lag" type="double" value="$(arg lag)"/>
    <param name="seed" type="int" value="$(arg seed)"/>
    <param name="scan_stamp" value="start"/>
    <param name="motion" value="$(arg motion)"/>
  </node>

  <node pkg="lidar_sweep" type="sweep_assembler" name="sweep_assembler" output="screen">
    <rosparam command="load" file="$(find lidar_sweep)/config/$(arg mount).yaml"/>
    <param name="servo_lag" type="double" value="$(arg lag)"/>
    <param name="rolling_window" type="double" value="$(arg rolling_window)"/>
    <param if="$(eval arg('fixed_frame') != '')" name="fixed_frame" value="$(arg fixed_frame)"/>
  </node>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(find lidar_sweep)/config/lidar_sweep.rviz -f $(arg rviz_fixed_frame)"/>
</launch>
