# The sweep_assembler's private parameters (and bag_to_cloud --config) for the parallel mount: the LD19 lies
# level and the servo rolls it about the forward axis (+x); at servo angle 0 it scans the level x-y plane.
# For the common nodding rig (tilting about the lateral axis) add: servo_axis: [0, 1, 0]
# Load with: rosparam load parallel.yaml /sweep_assembler
mount: parallel
frame_id: sweep_base
servo_lag: 0.0          # s by which the shaft trails its reported angle (measure it with calibrate_sweep)
servo_zero: 0.0         # deg
servo_direction: 1
mount_xyz: [0.0, 0.0, 0.0]   # m, laser origin relative to the servo axis
mount_rpy: [0.0, 0.0, 0.0]   # deg, after the preset's rotation
scan_stamp: start       # ld19_driver stamps the first beam; the manufacturer's driver stamps the end
max_angle_gap: 0.2      # s
range_min: 0.02         # m
range_max: 12.0         # m
voxel_size: 0.0         # m, 0 = every point
min_height: -0.1        # m, height band of sweep/obstacle_scan in the sweep base frame
max_height: 1.5
