cmake_minimum_required(VERSION 3.0.2)
project(lidar_sweep)

find_package(catkin REQUIRED COMPONENTS message_generation std_msgs sensor_msgs geometry_msgs)

catkin_python_setup()

add_message_files(FILES ServoAngle.msg)
generate_messages(DEPENDENCIES std_msgs)

catkin_package(CATKIN_DEPENDS message_runtime std_msgs sensor_msgs geometry_msgs)

catkin_install_python(PROGRAMS
  scripts/ld19_driver
  scripts/sweep_assembler
  scripts/bag_to_cloud
  scripts/sweep_sim
  scripts/servo_bridge
  scripts/calibrate_sweep
  DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})

install(DIRECTORY launch config DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
