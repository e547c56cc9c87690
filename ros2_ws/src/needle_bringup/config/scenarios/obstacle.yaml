# Scenario II of Khadem et al. 2016 (Sec. 7.2): a 4 mm circular obstacle at 70 mm depth between
# the entry point and the target at 140 mm depth; the desired path is the cubic (here c3 = 0)
# from the entry point to the target that passes 3 mm from the obstacle centroid (1 mm from its
# edge); at most U_max = 3 rotations, the whole insertion as the horizon.
# Same format as straight.yaml: ROS 2 params file plus the `launcher` section.
launcher:
  nodes: [plant, us_sim, robot_driver, us_ingest, tracker, predictor, nmpc]
  rate: 1.0             # real-time factor; != 1: robot_driver publishes /clock, use_sim_time
  max_depth_m: 0.14     # the run ends when joint `insertion` reaches this depth
  duration_s: 200.0     # run time limit in scenario seconds (0: none); 70 s of insertion plus
                        # the auto-resumed tracking-loss halts of a loaded 2-core machine
  record: true          # record every topic to runs/<timestamp>/bag
  record_raw_images: false  # us/image_raw too (identical to us/image for the mono8 simulator)
  stop_timeout_s: 10.0  # per stage of SIGINT -> SIGTERM -> SIGKILL at the end
  # modules: {my_node: my_pkg.my_node}   # extra or replacement node modules

/**:
  ros__parameters:
    use_sim_time: false          # the launcher sets it from `rate`
    insertion_speed_mps: 0.002   # 2 mm/s: the driver's (robot/insertion_speed to the others)
    max_depth_m: 0.14            # total insertion depth, m (robot_driver, predictor)
    # the scenario geometry, given once (needle_common.geometry): the nmpc, viz, igtl_sink,
    # the launcher's progress line, the report and the harness read these keys; the desired
    # path y(x) is derived from them (the straight line to the target, or around an obstacle
    # the cubic with its apex obstacle_distance_m from the centroid)
    target_m: [0.14, 0.0]        # target (x depth, y deflection) in `tissue`, m
    obstacle_center_m: [0.07, 0.0]
    obstacle_radius_m: 0.002     # 4 mm diameter
    obstacle_distance_m: 0.003   # the desired path's apex 3 mm from the centroid: the cubic
    # y = 0.6122449 x (0.14 - x) (c3 = 0): y(0) = 0, y(0.14) = 0, apex y(0.07) = 3.0 mm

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
    # nothing moves before the nmpc's obstacle clearance check runs (its mpc/depth_limit);
    # the insertion stops where it says (before an obstacle no plan clears) and the run ends
    require_depth_limit: true
    # clock_rate_factor: set by the launcher to `rate` when rate != 1 (it then publishes
    # the simulated stages' clock, needle_sim.clock, on /clock)

plant:
  ros__parameters:
    seed: 1                      # per-run deviations of Ks, Cs, Q, P and the inhomogeneity
    deviation: 0.25              # +-25 % model mismatch against Table 1
    n_elements: 60
    update_rate_hz: 30.0         # integrates every joint sample; sim/tip_truth rate
    shape_rate_hz: 30.0

us_sim:
  ros__parameters:
    seed: 1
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
    scenario: 'II'
    obstacle_margin_m: 0.001        # predicted tip path kept radius + 1.0 mm (+ the clearance tube)
    rotation_penalty_mm2: 0.05      # Lambda of eq. 23 (docs/evaluation.md, issue 29 s11; 0.1 s5)
    u_max: 3
    horizon_m: -1.0              # scenario default: the whole insertion
    solver: exact
    period_s: 1.0                # one decision per second (sim s)
    t_max_s: 1.0                 # delay compensation: d_a = depth + V t_max
    # the bevel-force scale re-estimated from the tracked history (model/estimate, recorded)
    adaptation: true
    # the true tip keeps 1 mm from the obstacle's boundary: each decision is checked against
    # 1 mm + k sigma(L), the plan kept in the plan_k tube, and mpc/depth_limit says where to
    # stop when no plan clears.  The ultrasound chain's own tube (needle_mpc.clearance
    # ULTRASOUND_TUBE): sigma from scripts/calibrate_clearance.py on its calibration seeds, k
    # from its closed-loop calibration (--closed-loop); a new image source calibrates its own
    clearance_check: true
    clearance_required_m: 0.001
    clearance_sigma0_m: 7.29e-05
    clearance_sigma_per_m: 0.0137
    clearance_k: 1.25
    clearance_plan_k: 1.25
