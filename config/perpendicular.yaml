# The sweep_assembler's private parameters (and bag_to_cloud --config) for the perpendicular mount:
# servo axis vertical (+z), the LD19 standing on its side so that at servo angle 0 it scans the x-z plane.
# A 180 deg sweep covers the whole sphere. Load with: rosparam load perpendicular.yaml /sweep_assembler
mount: perpendicular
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
