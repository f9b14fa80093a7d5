# microinspect fly --config examples/drone.yaml      (the paper's rig; --dry-run to try it on the simulator)
#
# Jetson Orin Nano on a Pixhawk (PX4): ZED 2 as the navigation camera over UVC, Sony ILX-LR1 with a 55 mm lens at
# 4x zoom as the inspection camera through a UVC/HDMI capture device, Gremsy gimbal behind PX4 (gimbal protocol v2).
# Paths are relative to this file. Every key is documented in src/microinspect/fly/config.py.

cameras:
  nav:
    kind: stereo                    # ZED 2 over UVC: both eyes in one image, depth from our stereo matcher
    source: /dev/video0
    layout: side-by-side
    width: 672                      # one eye at VGA (the device delivers 1344x376)
    height: 376
    fps: 15
    fourcc: YUYV
    stereo_calibration: zed2_vga_stereo.yaml   # OpenCV YAML (K1 D1 K2 D2 R T), 0.12 m baseline
  ins:
    source: /dev/video2             # the HDMI capture device
    width: 1280
    height: 720
    fps: 30
    fourcc: MJPG

calibration: drone_calibration.yaml # from 'microinspect calibrate' (G_T_N, K_nav, K_ins)
intrinsics:
  ins: sony_55mm_4x.yaml            # camera_info at the zoom flown (fx ~8070 px, ~9.1 deg HFOV)

mavlink:
  url: serial:/dev/ttyTHS1          # Jetson UART to the Pixhawk's TELEM2 (PX4 MAV_1_CONFIG = TELEM 2)
  baud: 921600
  source_system: 1                  # the vehicle's sysid: we are its companion computer
  source_component: 191             # MAV_COMP_ID_ONBOARD_COMPUTER
  connect_timeout_s: 5

pipeline:                           # the same keys as 'microinspect run --config'
  segmentor:
    name: yolo-onnx
    params: {checkpoint: models/trunk-seg.onnx, conf: 0.27, iou: 0.3}
  detector:
    name: yolo-onnx
    params: {checkpoint: models/micro-det.onnx, conf: 0.05, iou: 0.1}
  partition: {occupancy: 0.3}       # the real rig's threshold
  depth_range_m: [0.3, 10.0]        # the ZED's useful range
  dwell_s: 2.0

trigger:
  key: true                         # Enter (or s + Enter) on the terminal
  mavlink: true                     # MAV_CMD_USER_1 (31010) to 1/191, param1 1 = start, 0 = stop

out_dir: runs/flight
record: true                        # OUT/flight.mcap (replay with 'microinspect run --replay')

dry_run:                            # --dry-run: simulator gimbal over MAVLink on 127.0.0.1, simulator cameras
  scene: tree
  cameras: auto                     # auto: the simulator's stereo pair for a stereo nav camera (sim: RGB-D)
