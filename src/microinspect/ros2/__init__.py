"""microinspect on ROS 2 (Jazzy): the pipeline as a node, the simulator on topics (extra ``ros2``).

* :mod:`microinspect.ros2.node`: ``microinspect ros2 node``, the node ``microinspect``: camera topics in, the
  same run loop as ``microinspect fly`` (:class:`~microinspect.fly.runner.FlyRunner`, one
  :class:`~microinspect.pipeline.sweep.SweepExecutor` per inspection, the gimbal over MAVLink), status, overlay,
  captures and detections out, start/stop services, ROS parameters onto the validated configuration.
* :mod:`microinspect.ros2.sim`: ``microinspect ros2 sim``, the simulator publishing its cameras and ``/clock``
  with its MAVLink endpoint, in lockstep with the node, scoring the run against ground truth.
* :mod:`microinspect.ros2.topics`: the topic names, QoS profiles and the frames.

rclpy and the message packages come from the ``ros-jazzy-*`` wheels (``pip install 'microinspect[ros2]'``); no
ROS installation is needed. Import :func:`require_rclpy` before anything that touches rclpy.
"""

from __future__ import annotations

import os
from pathlib import Path

from microinspect.errors import MissingDependencyError

__all__ = ["FASTDDS_PROFILE", "require_rclpy", "use_shm_profile"]

#: The Fast DDS profile shipped with microinspect (shared memory with a 32 MiB segment).
FASTDDS_PROFILE = Path(__file__).with_name("fastdds_shm.xml")


def use_shm_profile() -> str:
    """Point Fast DDS at :data:`FASTDDS_PROFILE` unless ``FASTRTPS_DEFAULT_PROFILES_FILE`` is already set (call
    before ``rclpy.init``). Without it an image larger than Fast DDS's default 512 KiB shared-memory segment goes
    over fragmented UDP, and a best-effort subscriber loses most of them. Returns the profile in use."""
    return os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILE))


def require_rclpy():
    """Import rclpy, or raise MissingDependencyError naming the extra ``ros2``."""
    try:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray  # noqa: F401
        from sensor_msgs.msg import Image  # noqa: F401
        from std_srvs.srv import Trigger  # noqa: F401
    except ImportError:
        raise MissingDependencyError("ros-jazzy-rclpy", "ros2", "microinspect ros2") from None
    return rclpy
