# Calibration protocol (issue 28; the paper's Sec. 7.1 identification): k insertions into the
# same tissue at 2 mm/s to 140 mm with planned 180-degree rotations and no controller.  The
# plant's seed fixes the tissue (Ks, Cs, Q, P factors, inhomogeneity, inclusions), so these
# insertions and a steered insertion with the same seed meet the same tissue.  The tracked tips
# and the joint states of each insertion's bag go to `needle_calibrate BAG...`, which writes
# the params file the predictor and nmpc load (docs/needle_model.md, "Calibrating the model").
#
# In process (fast, one bag per insertion):
#   needle_calibration_run --seed 1 --out runs/calib [--sensing tip] [--insertions 3]
# Through the launcher, one insertion per launch: the nmpc node with `fixed_schedule_m`
# publishes that planned schedule on mpc/command and solves nothing (no controller); [0.0] is
# the straight insertion (ROS reads an empty list as not set).  One bag per launch:
#   needle_launch --scenario calibration --set nmpc.fixed_schedule_m=[0.0]
#   needle_launch --scenario calibration --set nmpc.fixed_schedule_m=[0.045]
#   needle_launch --scenario calibration --set nmpc.fixed_schedule_m=[0.045,0.085]
#   needle_calibrate runs/<run>/bag ... --out calib.yaml
launcher:
  nodes: [plant, us_sim, robot_driver, us_ingest, tracker, predictor, nmpc]
  rate: 1.0
  max_depth_m: 0.14
  duration_s: 200.0
  record: true
  stop_timeout_s: 10.0
  calibration:
    depth_m: 0.14
    # rotation schedules [m], one insertion each; `--calibration N` / `--insertions N` take
    # the first N (the paper: none, one at 45 mm, two at 45 and 85 mm)
    insertions:
      - []
      - [0.045]
      - [0.045, 0.085]
      - [0.03, 0.07, 0.11]
      - [0.06]
    # fitted quantities (needle_model.calibration.FIT_NAMES); Ks and Q always, the others
    # where the data determine them
    fit: [ks_n_m2, q_n, cs_ns_m2, p_n, preinsert_m]

/**:
  ros__parameters:
    use_sim_time: false
    insertion_speed_mps: 0.002
    max_depth_m: 0.14
    target_m: [0.14, 0.0]
    obstacle_center_m: [0.07, 0.0]

robot_driver:
  ros__parameters:
    publish_rate_hz: 30.0
    probe_offset_m: 0.001
    tracking_timeout_s: 0.5
    watchdog_enabled: true
    watchdog_auto_resume: false
    watchdog_hold_timeout_s: 10.0

plant:
  ros__parameters:
    seed: 1                      # the tissue: the same seed for every calibration insertion
    deviation: 0.25
    n_elements: 60
    update_rate_hz: 30.0
    shape_rate_hz: 30.0

us_sim:
  ros__parameters:
    seed: 1
    frame_rate_hz: 30.0
    width: 640
    height: 480
    pixel_size_m: 6.3e-5
    u0: 320.0
    v0: 240.0

us_ingest:
  ros__parameters:
    source: topic

tracker:
  ros__parameters:
    roi_u: 320.0
    roi_v: 240.0
    roi_size: 75
    mask_diameter_px: 21
    pixel_size_m: 6.3e-5
    origin_u: 320.0
    origin_v: 240.0
    path_rate_hz: 5.0

nmpc:
  ros__parameters:
    period_s: 0.5
    fixed_schedule_m: [0.045]    # the planned flips of this launch (--set nmpc.fixed_schedule_m=...)

predictor:
  ros__parameters:
    rate_hz: 5.0
    model: mechanics
    n_modes: 8           # the nmpc's model (needle_model STEERING_MODES; 4: the paper's)
