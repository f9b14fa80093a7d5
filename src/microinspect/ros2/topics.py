"""Topic names, QoS profiles and frame names of the ROS 2 interface (the table in docs/ros2.md).

The camera topics default to the ZED ROS 2 wrapper's names (``/zed/zed_node/...``); every name is a node
parameter and can also be remapped with ``--ros-args -r old:=new``. The node subscribes with the sensor-data
profile (best effort, keep last 1), which a camera driver's publisher always matches.
"""

from __future__ import annotations

#: Navigation camera (RGB-D): rectified colour, depth registered to it (32FC1 metres or 16UC1 millimetres).
NAV_RGB = "/zed/zed_node/rgb/image_rect_color"
NAV_DEPTH = "/zed/zed_node/depth/depth_registered"
NAV_INFO = "/zed/zed_node/rgb/camera_info"
#: Navigation camera (stereo, ``nav_input: stereo``): the rectified pair and both camera_infos; depth by the
#: project's stereo (:class:`~microinspect.perception.stereo.StereoDepth`), the baseline from the right P.
NAV_LEFT = "/zed/zed_node/left/image_rect_color"
NAV_RIGHT = "/zed/zed_node/right/image_rect_color"
NAV_LEFT_INFO = "/zed/zed_node/left/camera_info"
NAV_RIGHT_INFO = "/zed/zed_node/right/camera_info"
#: Inspection camera: raw (``sensor_msgs/Image``) or ``<topic>/compressed`` (``sensor_msgs/CompressedImage``).
INS_IMAGE = "/inspection/image_raw"
INS_INFO = "/inspection/camera_info"

#: What the node publishes.
STATUS = "/microinspect/status"            # diagnostic_msgs/DiagnosticArray, 1 Hz and on every state change
OVERLAY = "/microinspect/overlay"          # sensor_msgs/Image: navigation view, windows, setpoint path
CAPTURE = "/microinspect/capture"          # sensor_msgs/Image, one per capture, stamp of the exposure
CAPTURE_INFO = "/microinspect/capture_info"  # std_msgs/String, one JSON object per capture
DETECTIONS = "/microinspect/detections"    # visualization_msgs/MarkerArray in the navigation optical frame
STEP = "/microinspect/step"                # std_msgs/String, one JSON object per navigation frame handled
CAPTURE_REQUEST = "/microinspect/capture_request"  # std_msgs/Header: a triggered inspection camera exposes now
TRANSFORMS = "/microinspect/transforms"    # geometry_msgs/TransformStamped, transient local: the rig's frames
GIMBAL = "/microinspect/gimbal"            # geometry_msgs/TransformStamped per navigation frame: G -> I at the
                                           # gimbal attitude the sweep used, stamped with the frame's stamp
START = "/microinspect/start"              # std_srvs/Trigger
STOP = "/microinspect/stop"                # std_srvs/Trigger

#: Frames (REP 103 optical frames: z forward, x right, y down).
NAV_FRAME = "nav_optical_frame"            # N, the navigation camera (stereo: the rectified left eye)
NAV_RIGHT_FRAME = "nav_right_optical_frame"  # the rectified right eye (stereo input; B metres along N's +x)
GIMBAL_BASE_FRAME = "gimbal_base"          # G, FRD at the gimbal's rotation centre, zero pan/tilt
INS_FRAME = "inspection_optical_frame"     # I, the inspection camera (at zero pan/tilt in the static list)

NODE_NAME = "microinspect"
SIM_NODE_NAME = "microinspect_sim"


def sensor_qos():
    """Best effort, keep last 1, volatile: what camera drivers publish with (``qos_profile_sensor_data``)."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)


#: History depth of the step records (reliable, keep last): a subscriber that wants every one asks for as many.
STEP_HISTORY = 1000


def reliable_qos(depth: int = 10):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def latched_qos(depth: int = 10):
    """Reliable, transient local: a late subscriber still gets the last ``depth`` messages (the rig's frames)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
