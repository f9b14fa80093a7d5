"""``microinspect bench ros2``: the latency the ROS 2 transport adds, image in -> gimbal setpoint out.

The simulator renders navigation frames first (tree scene, 640x480 RGB-D, GPS noise so that the view moves). Two
paths then run the same sweep executor step on the same frames, with a gimbal that never settles (every frame is
a full aim-and-command step, as ``bench pipeline`` does):

* in-process: the frame is in memory; the time is that of ``SweepExecutor.step`` up to the setpoint;
* ROS 2: a camera-driver process publishes the colour image (rgb8) and the depth (32FC1) as sensor_msgs/Image
  with the sensor-data QoS, and the node's own frame source (:class:`~microinspect.ros2.source.RosFrameSource`)
  pairs them and hands them to the step; the time runs from the driver's message construction (a system-wide
  monotonic clock) to the setpoint. The driver sends the next frame when the step is done (no queueing).

The added latency per frame is the ROS 2 time minus the in-process time of the same frame. Goal: median added
under 5 ms. Also shown: "transport" (the driver's message construction -> both images in the node's callbacks)
and the driver's own build and publish calls. Both processes use microinspect's Fast DDS profile (shared memory with a 32 MiB segment).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

GOAL_MS = 5.0


@dataclass
class Ros2BenchResult:
    frames: int
    inproc_ms: list[float]
    ros2_ms: list[float]
    transport_ms: list[float]  # message construction in the driver -> both images in the node's callbacks
    build_ms: list[float]      # the driver building the two messages from arrays
    publish_ms: list[float]    # the driver's two publish calls

    @property
    def added_ms(self) -> np.ndarray:
        return np.asarray(self.ros2_ms) - np.asarray(self.inproc_ms)

    def to_json(self) -> dict:
        def stats(x):
            x = np.asarray(x, float)
            return {"median_ms": round(float(np.median(x)), 3), "p90_ms": round(float(np.percentile(x, 90)), 3)}

        return {"bench": "ros2", "frames": self.frames, "resolution": "640x480 RGB-D", "goal_added_median_ms": GOAL_MS,
                "inproc": stats(self.inproc_ms), "ros2": stats(self.ros2_ms), "added": stats(self.added_ms),
                **{k: stats(np.asarray(v)[np.isfinite(v)]) for k, v in (
                    ("transport", self.transport_ms), ("driver_build", self.build_ms),
                    ("driver_publish", self.publish_ms))}}


def _executor(model, scene):
    """The pipeline bench's executor (:func:`microinspect.bench.pipeline.bench_executor`) as ``step(frame)``."""
    from microinspect.bench.pipeline import bench_executor

    ex, advance = bench_executor(model, scene)

    def step(frame):
        advance(frame)
        return ex.step(frame)

    return step


def driver(npz_path: str, n: int) -> None:
    """The camera-driver process: publish each frame when the previous one's step is acknowledged."""
    import rclpy
    from std_msgs.msg import Float64, String

    from microinspect.ros2 import convert, use_shm_profile
    from microinspect.ros2 import topics as T

    use_shm_profile()
    with np.load(npz_path) as npz:  # read once: indexing an NpzFile reads the whole array again
        data = {k: npz[k] for k in ("rgb", "depth", "stamp")}
    rclpy.init()
    node = rclpy.create_node("microinspect_bench_camera")
    from sensor_msgs.msg import Image

    pub_rgb = node.create_publisher(Image, T.NAV_RGB, T.sensor_qos())
    pub_depth = node.create_publisher(Image, T.NAV_DEPTH, T.sensor_qos())
    pub_sent = node.create_publisher(String, "/microinspect_bench/sent", T.reliable_qos(10))
    acks: list[float] = []
    node.create_subscription(Float64, "/microinspect_bench/ack", lambda m: acks.append(m.data), T.reliable_qos(10))
    deadline = time.monotonic() + 30
    while (pub_rgb.get_subscription_count() == 0 or pub_sent.get_subscription_count() == 0) \
            and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)
    for i in range(n):
        stamp = float(data["stamp"][i])
        t_send = time.monotonic()
        depth = convert.image_msg(data["depth"][i], "32FC1", stamp, T.NAV_FRAME)
        rgb = convert.image_msg(data["rgb"][i], "rgb8", stamp, T.NAV_FRAME)
        t_built = time.monotonic()
        pub_depth.publish(depth)
        pub_rgb.publish(rgb)
        pub_sent.publish(String(data=json.dumps({"stamp": stamp, "t_send": t_send, "t_built": t_built,
                                                 "t_published": time.monotonic()})))
        wait = time.monotonic() + 5.0
        while (not acks or round(acks[-1], 6) != round(stamp, 6)) and time.monotonic() < wait:
            rclpy.spin_once(node, timeout_sec=0.01)
    node.destroy_node()
    rclpy.shutdown()


def run_ros2_bench(n_frames: int = 60, seed: int = 0) -> Ros2BenchResult:
    """Time both paths on the same frames (see the module docstring)."""
    import cv2

    from microinspect.ros2 import require_rclpy, use_shm_profile

    rclpy = require_rclpy()
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64, String

    from microinspect.ros2 import topics as T
    from microinspect.ros2.source import RosFrameSource

    cv2.setNumThreads(1)
    from microinspect.bench.pipeline import _frames  # the same tree frames as the in-process bench

    frames, model, scene = _frames(n_frames, seed)
    step = _executor(model, scene)
    inproc = []
    for f in frames:
        t0 = time.perf_counter()
        step(f)
        inproc.append(1e3 * (time.perf_counter() - t0))

    use_shm_profile()
    step = _executor(model, scene)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("microinspect_bench", context=ctx)
    src = RosFrameSource(time.monotonic, model.K_nav, model.K_ins)
    from sensor_msgs.msg import Image

    arrived: dict[float, float] = {}  # stamp -> when the second image of the pair reached its callback

    def on(cb):
        def f(msg):
            cb(msg)
            arrived[round(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec, 6)] = time.monotonic()
        return f

    node.create_subscription(Image, T.NAV_RGB, on(src.on_rgb), T.sensor_qos())
    node.create_subscription(Image, T.NAV_DEPTH, on(src.on_depth), T.sensor_qos())
    sent: dict[float, float] = {}  # stamp -> when the driver started building its messages
    built: dict[float, tuple[float, float]] = {}  # stamp -> (build, publish calls) seconds in the driver

    def on_sent(msg):
        d = json.loads(msg.data)
        sent[round(d["stamp"], 6)] = d["t_send"]
        built[round(d["stamp"], 6)] = (d["t_built"] - d["t_send"], d["t_published"] - d["t_built"])

    node.create_subscription(String, "/microinspect_bench/sent", on_sent, T.reliable_qos(10))
    ack = node.create_publisher(Float64, "/microinspect_bench/ack", T.reliable_qos(10))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    stop = threading.Event()

    def spin():
        while not stop.is_set() and ctx.ok():
            executor.spin_once(timeout_sec=0.01)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    ros, transport = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "frames.npz"
        np.savez(npz, rgb=np.stack([f.rgb for f in frames]), depth=np.stack([f.depth_m for f in frames]),
                 stamp=np.array([f.stamp_s for f in frames]))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[2]), env.get("PYTHONPATH", "")])
        code = f"from microinspect.bench.ros2 import driver; driver({str(npz)!r}, {len(frames)})"
        child = subprocess.Popen([sys.executable, "-c", code], env=env)
        try:
            deadline = time.monotonic() + 60 + 2 * len(frames)
            while len(ros) < len(frames) and time.monotonic() < deadline and child.poll() is None:
                src.wait_for_pair(0.1)
                f = src.next_nav()
                if f is None:
                    continue
                step(f)
                t1 = time.monotonic()
                key = round(f.stamp_s, 6)
                while key not in sent and time.monotonic() < t1 + 1.0:
                    time.sleep(0.0005)
                if key in sent:
                    ros[key] = 1e3 * (t1 - sent[key])
                    if key in arrived:
                        transport[key] = 1e3 * (arrived[key] - sent[key])
                ack.publish(Float64(data=f.stamp_s))
        finally:
            child.wait(timeout=30)
            stop.set()
            thread.join(timeout=2)
            executor.shutdown(timeout_sec=1)
            node.destroy_node()
            rclpy.shutdown(context=ctx)
    keep = [i for i, f in enumerate(frames) if round(f.stamp_s, 6) in ros]
    parts = np.array([built.get(round(frames[i].stamp_s, 6), (np.nan, np.nan)) for i in keep]).reshape(-1, 2) * 1e3
    return Ros2BenchResult(len(keep), [inproc[i] for i in keep], [ros[round(frames[i].stamp_s, 6)] for i in keep],
                           [transport.get(round(frames[i].stamp_s, 6), np.nan) for i in keep],
                           list(parts[:, 0]), list(parts[:, 1]))


@click.command("ros2")
@click.option("--frames", "n_frames", type=click.IntRange(min=1), default=60, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
def cli(n_frames, seed):
    """Latency the ROS 2 transport adds (image in -> gimbal setpoint out) against in-process (goal < 5 ms)."""
    res = run_ros2_bench(n_frames, seed)
    j = res.to_json()
    click.echo(f"{'path':<14} {'median ms':>10} {'p90 ms':>8}")
    for key in ("inproc", "ros2", "added", "transport", "driver_build", "driver_publish"):
        click.echo(f"{key:<14} {j[key]['median_ms']:>10.3f} {j[key]['p90_ms']:>8.3f}")
    click.echo(f"frames {res.frames} at 640x480 RGB-D; goal: added median < {GOAL_MS:g} ms "
               f"({'met' if j['added']['median_ms'] < GOAL_MS else 'NOT met'})")
    click.echo(json.dumps(j))
