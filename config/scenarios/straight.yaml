# Scenario I of Khadem et al. 2016: follow a straight line to a target at 140 mm depth.
# ROS 2 params-file format (read by every node through --params-file) plus the `launcher`
# section, which scripts/launch.py removes before handing the file to the nodes.
# Node authors: add your node's parameters under a section named after the node
# (`tracker:`, `nmpc:`, ...), or under `/**` when several nodes share them.
launcher:
  nodes: [plant, us_sim, robot_driver, us_ingest, tracker, predictor, nmpc]
  rate: 1.0             # real-time factor; != 1 sets use_sim_time on every node
  max_depth_m: 0.14     # the run ends when joint `insertion` reaches this depth
  duration_s: 100.0     # run time limit in scenario seconds (0: none); 70 s of insertion
  record: true          # record every topic to runs/<timestamp>/bag
  stop_timeout_s: 10.0  # per stage of SIGINT -> SIGTERM -> SIGKILL at the end
  # modules: {my_node: my_pkg.my_node}   # extra or replacement node modules

/**:
  ros__parameters:
    use_sim_time: false          # the launcher sets it from `rate`
    insertion_speed_mps: 0.002   # 2 mm/s
    max_depth_m: 0.14            # total insertion depth, m
    target_m: [0.14, 0.0]        # target (x depth, y deflection) in `tissue`, m
    obstacle_center_m: [0.07, 0.0]
    obstacle_radius_m: 0.0       # no obstacle in scenario I
    # desired tip path y(x) = c0 + c1 x + c2 x^2 + c3 x^3 (x, y in m): the straight line y = 0
    desired_path_coeffs: [0.0, 0.0, 0.0, 0.0]
