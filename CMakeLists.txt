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

# `catkin_make run_tests` (or run_tests_lidar_sweep) runs the ROS-free core's unit tests (test/core_tests.txt)
# with pytest; catkin_test_results reads the JUnit file. The rest of test/ needs a roscore, the shared
# recordings and the development machine's tools: run it with `make test`.
if(CATKIN_ENABLE_TESTING)
  file(STRINGS ${PROJECT_SOURCE_DIR}/test/core_tests.txt lidar_sweep_core_tests REGEX "^test/test_.*\\.py$")
  string(REPLACE ";" " " lidar_sweep_core_tests "${lidar_sweep_core_tests}")
  # catkin's run_tests.py takes the command as one string (as rostest's and nosetests' targets pass it).
  catkin_run_tests_target(pytest core pytest-core.xml
    COMMAND "${PYTHON_EXECUTABLE} -m pytest -q -p no:cacheprovider --junitxml=${CATKIN_TEST_RESULTS_DIR}/${PROJECT_NAME}/pytest-core.xml ${lidar_sweep_core_tests}"
    WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
endif()
