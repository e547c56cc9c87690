# A scenario to copy: `python scripts/launch.py --scenario path/to/my_scenario.yaml`.
# Everything under `launcher` is for scripts/launch.py; everything else is a ROS 2 params file
# (`/**` applies to every node; a section named after a node applies to that node only).
launcher:
  nodes: [plant, us_sim, robot_driver, us_ingest, tracker, predictor, nmpc]
  rate: 1.0
  max_depth_m: 0.12
  duration_s: 90.0
  record: true
  stop_timeout_s: 10.0
  # modules: {my_tracker: my_pkg.my_tracker_node}  # then list my_tracker in nodes

/**:
  ros__parameters:
    use_sim_time: false
    insertion_speed_mps: 0.002
    max_depth_m: 0.12
    target_m: [0.12, 0.002]
    obstacle_center_m: [0.06, 0.0]
    obstacle_radius_m: 0.0
    # a straight line from the entry point to the target: y = (0.002 / 0.12) x
    desired_path_coeffs: [0.0, 0.016666667, 0.0, 0.0]

# tracker:
#   ros__parameters:
#     some_tracker_parameter: 1.0
