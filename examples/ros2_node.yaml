# microinspect ros2 node --config examples/ros2_node.yaml --ros-args -p use_sim_time:=false
# Every scalar here is also a ROS parameter under its dotted name (e.g. -p pipeline.dwell_s:=1.5).
calibration: calib.yaml          # from 'microinspect calibrate' (relative to the working directory)
topics:                          # the ZED ROS 2 wrapper's names; remapping with -r works too
  nav_rgb: /zed/zed_node/rgb/image_rect_color
  nav_depth: /zed/zed_node/depth/depth_registered
  nav_info: /zed/zed_node/rgb/camera_info
  ins_image: /inspection/image_raw
  ins_info: /inspection/camera_info
  ins_compressed: false
qos: sensor_data                 # best effort keep-last-1, what camera drivers publish with
mavlink:
  url: serial:/dev/ttyTHS1       # PX4's TELEM2 in onboard mode (see docs/flying.md)
  baud: 921600
  estimate_clock_offset: true
pipeline:
  partition: {occupancy: 0.3}
  dwell_s: 2.0
auto_start: false                # start with: ros2 service call /microinspect/start std_srvs/srv/Trigger
out_dir: runs/ros2               # one run folder per inspection, as 'fly' writes
record: false
