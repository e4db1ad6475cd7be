"""lidar_sweep: 3D point clouds from a servo-swept 2D LiDAR.

The modules directly in this package are the ROS-free core (geometry, timing, sweeps, filters, cloud layout
and I/O, the bag reader, the rig simulator). ``lidar_sweep.nodes`` and ``lidar_sweep.tools`` are thin front
ends that wire the core to ROS topics or to files.
"""
