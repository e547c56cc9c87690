# The robot in the loop, only the images from an OpenIGTLink server (the lab's ultrasound
# machine through a PLUS Server): scenario II (obstacle) with the simulated stages of
# robot_driver, whose robot/joint_states give the probe position (the probe rides on the robot,
# igtl_source sends no pose: probe_device ''), the predictor and the nmpc; igtl_sink shows it
# in 3D Slicer.  No plant and no us_sim: the needle and its images are the lab's.
#   needle_launch --scenario igtl_robot --set igtl_source.port=18944
launcher:
  nodes: [igtl_source, us_ingest, tracker, predictor, nmpc, robot_driver, igtl_sink]
  rate: 1.0
  max_depth_m: 0.14
  duration_s: 200.0
  record: true
  record_raw_images: false
  stop_timeout_s: 10.0

/**:
  ros__parameters:
    use_sim_time: false
    insertion_speed_mps: 0.002
    max_depth_m: 0.14
    target_m: [0.14, 0.0]
    obstacle_center_m: [0.07, 0.0]
    obstacle_radius_m: 0.002
    obstacle_distance_m: 0.003   # the desired path (needle_common.geometry) 3 mm from it

igtl_source:
  ros__parameters:
    host: 127.0.0.1
    port: 18944
    image_device: Image_Reference
    probe_device: ''              # the probe position is the robot's probe joint
    stamp_source: receipt         # the robot's clock: the frame is stamped when it arrives
    pixel_size_m: 6.3e-5
    spacing_check: warn

robot_driver:
  ros__parameters:
    publish_rate_hz: 30.0
    probe_offset_m: 0.001
    tracking_timeout_s: 0.5
    command_timeout_s: 3.0
    watchdog_enabled: true
    watchdog_auto_resume: false
    watchdog_hold_timeout_s: 10.0
    require_depth_limit: true

us_ingest:
  ros__parameters:
    source: topic

tracker:
  ros__parameters:
    probe_source: joint_states
    roi_u: 320.0
    roi_v: 240.0
    roi_size: 75
    mask_diameter_px: 21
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
    obstacle_margin_m: 0.001
    rotation_penalty_mm2: 0.05
    u_max: 3
    horizon_m: -1.0
    solver: exact
    period_s: 1.0
    t_max_s: 1.0
    adaptation: true
    clearance_check: true
    clearance_required_m: 0.001

igtl_sink:
  ros__parameters:
    port: 18945
