# A scenario to copy: `python scripts/launch.py --scenario path/to/my_scenario.yaml`.
# Everything under `launcher` is for scripts/launch.py; everything else is a ROS 2 params file
# (`/**` applies to every node; a section named after a node applies to that node only).
# This example: scenario I mechanics (straight line, 20 mm horizon) to an off-axis target at
# 120 mm depth, 2 mm to the side, with another plant and ultrasound seed.
launcher:
  nodes: [plant, us_sim, robot_driver, us_ingest, tracker, predictor, nmpc]
  rate: 1.0             # real-time factor; != 1: robot_driver publishes /clock, use_sim_time
  max_depth_m: 0.12     # the run ends when joint `insertion` reaches this depth
  duration_s: 90.0      # run time limit in scenario seconds (0: none); 60 s of insertion
  record: true          # record every topic to runs/<timestamp>/bag
  record_raw_images: false  # us/image_raw too (identical to us/image for the mono8 simulator)
  stop_timeout_s: 10.0  # per stage of SIGINT -> SIGTERM -> SIGKILL at the end
  # modules: {my_tracker: my_pkg.my_tracker_node}  # then list my_tracker in nodes

/**:
  ros__parameters:
    use_sim_time: false          # the launcher sets it from `rate`
    insertion_speed_mps: 0.002   # 2 mm/s: the driver's (robot/insertion_speed to the others)
    max_depth_m: 0.12            # total insertion depth, m (robot_driver, predictor)
    # the scenario geometry, given once (needle_common.geometry): the nmpc, viz, igtl_sink,
    # the launcher's progress line, the report and the harness read these keys; the desired
    # path y(x) is derived from them (the straight line to the target, or around an obstacle
    # the cubic with its apex obstacle_distance_m from the centroid)
    target_m: [0.12, 0.002]       # target (x depth, y deflection) in `tissue`, m
    obstacle_center_m: [0.07, 0.0]
    # no obstacle_radius_m: no obstacle, the desired path is y = (0.002 / 0.12) x

robot_driver:
  ros__parameters:
    publish_rate_hz: 30.0        # joint_states and control cycle, sim time
    probe_offset_m: 0.001        # image plane 1 mm behind the tip
    tracking_timeout_s: 0.5      # halt when tracking/tip is older (sim s)
    command_timeout_s: 3.0       # halt when mpc/command is older (sim s); nmpc heartbeat 1 s
    watchdog_enabled: true
    # Fail safe (the node's defaults): nothing moves before the tracker, the controller and
    # the clock are there; a tracking loss, a silent controller, a second or changed publisher
    # on an input, a clock fault or a run of implausible tips halts and holds until robot/stop
    # false with trusted, fresh inputs, or ends the run after watchdog_hold_timeout_s
    # (docs/faults.md).  The main job runs at real time, where the graph keeps tracking on a
    # 2-core machine; faster runs that lose tracking end on the hold timeout unless
    # watchdog_auto_resume: true is set (it never applies after an identity change, a clock
    # fault or a refused input).
    watchdog_auto_resume: false
    watchdog_hold_timeout_s: 10.0
    # clock_rate_factor: set by the launcher to `rate` when rate != 1 (it then publishes
    # the simulated stages' clock, needle_sim.clock, on /clock)

plant:
  ros__parameters:
    seed: 7                      # per-run deviations of Ks, Cs, Q, P and the inhomogeneity
    deviation: 0.25              # +-25 % model mismatch against Table 1
    n_elements: 60
    update_rate_hz: 30.0         # integrates every joint sample; sim/tip_truth rate
    shape_rate_hz: 30.0

us_sim:
  ros__parameters:
    seed: 7
    frame_rate_hz: 30.0
    width: 640
    height: 480
    pixel_size_m: 6.3e-5         # 0.063 mm/px (CONTRACT.md)
    u0: 320.0                    # column of y = 0
    v0: 240.0                    # row of z = 0

us_ingest:
  ros__parameters:
    source: topic

tracker:
  ros__parameters:
    # the needle enters at y = z = 0, i.e. pixel (u0, v0) of the image geometry
    roi_u: 320.0
    roi_v: 240.0
    roi_size: 75
    mask_diameter_px: 21         # 1.27 mm needle / 0.063 mm px
    pixel_size_m: 6.3e-5
    origin_u: 320.0
    origin_v: 240.0
    path_rate_hz: 5.0

predictor:
  ros__parameters:
    rate_hz: 5.0
    model: mechanics
    n_modes: 8           # the nmpc's model (needle_model STEERING_MODES; 4: the paper's)

nmpc:
  ros__parameters:
    scenario: 'I'
    u_max: 3
    horizon_m: -1.0              # scenario default: 20 mm
    solver: exact
    period_s: 1.0                # one decision per second (sim s)
    t_max_s: 1.0                 # delay compensation: d_a = depth + V t_max
