# A real lab, tracking only: ultrasound frames and the probe pose from an OpenIGTLink server
# (a PLUS Server, or `needle_igtl_serve BAG` replaying a recording), no simulator, no robot.
# igtl_source -> us/image_raw -> us_ingest -> us/image -> tracker (probe position from the
# server's ProbeToReference TRANSFORM, on probe/pose) -> tracking/tip, cutting path; viz and the
# recorder as in every run; igtl_sink sends the tracked needle to 3D Slicer (port 18945).
#   needle_launch --scenario igtl --set igtl_source.host=192.168.0.10 --set igtl_source.port=18944
# The run lasts until Ctrl-C (duration_s 0).  docs/real_hardware.md: the PLUS config, Slicer,
# what to calibrate.
launcher:
  nodes: [igtl_source, us_ingest, tracker, viz, igtl_sink]
  rate: 1.0             # a real lab runs at real time
  max_depth_m: 0.14     # (no robot: the run does not end on depth)
  duration_s: 0.0       # until Ctrl-C
  record: true          # record every topic to runs/<timestamp>/bag
  record_raw_images: false  # us/image_raw only where it differs from us/image
  stop_timeout_s: 10.0

/**:
  ros__parameters:
    use_sim_time: false
    max_depth_m: 0.14
    # the planned geometry, drawn by viz and sent to Slicer by igtl_sink (tissue frame, m)
    target_m: [0.14, 0.0]
    obstacle_center_m: [0.07, 0.0]

igtl_source:
  ros__parameters:
    host: 127.0.0.1
    port: 18944                   # PLUS Server's default
    image_device: Image_Reference
    probe_device: ProbeToReference   # '' = a fixed probe at fixed_probe_x_m
    stamp_source: header          # the server's acquisition timestamps
    pixel_size_m: 6.3e-5          # the probe calibration: the tracker's must be the same
    # 'check' refuses frames whose spacing is not pixel_size_m; a server that sends an identity
    # image matrix (spacing 1 mm, an uncalibrated PLUS config) needs 'warn' or 'ignore'
    spacing_check: warn
    window_min: 0.0               # uint16 / int16 / float32 frames: the gray window (equal:
    window_max: 0.0               # each frame's own range)
    # the server's Reference frame -> tissue (x = insertion depth from the entry point), mm
    tissue_from_reference: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]

us_ingest:
  ros__parameters:
    source: topic

tracker:
  ros__parameters:
    probe_source: pose            # probe/pose from igtl_source, not robot/joint_states
    # any server's frames: search the first frame for the needle (set roi_u / roi_v to start
    # at a known pixel, e.g. 320 / 240 for the project's own recordings)
    roi_u: -1.0
    roi_v: -1.0
    roi_size: 75
    mask_diameter_px: 21          # 1.27 mm needle / 0.063 mm px
    pixel_size_m: 6.3e-5          # = igtl_source.pixel_size_m
    origin_u: 320.0               # column of y = 0 (the needle axis)
    origin_v: 240.0               # row of z = 0
    path_rate_hz: 5.0

igtl_sink:
  ros__parameters:
    port: 18945                   # 3D Slicer's OpenIGTLinkIF connects here (client)
    host: ''
