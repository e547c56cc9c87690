# Scenario II of Khadem et al. 2016: a 4 mm circular obstacle at 70 mm depth between the entry
# point and the target at 140 mm depth; the desired path is a cubic (here with c3 = 0) from the
# entry point to the target that passes 3 mm from the obstacle centroid (1 mm from its edge).
# Same format as straight.yaml: ROS 2 params file plus the `launcher` section.
launcher:
  nodes: [plant, us_sim, robot_driver, us_ingest, tracker, predictor, nmpc]
  rate: 1.0
  max_depth_m: 0.14
  duration_s: 100.0
  record: true
  stop_timeout_s: 10.0

/**:
  ros__parameters:
    use_sim_time: false
    insertion_speed_mps: 0.002
    max_depth_m: 0.14
    target_m: [0.14, 0.0]
    obstacle_center_m: [0.07, 0.0]   # centroid (x depth, y), m
    obstacle_radius_m: 0.002         # 4 mm diameter
    # y(x) = 0.6122449 x (0.14 - x): y(0) = 0, y(0.14) = 0, apex y(0.07) = 3.0 mm
    desired_path_coeffs: [0.0, 0.08571429, -0.6122449, 0.0]
