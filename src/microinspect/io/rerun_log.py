"""Rerun recordings of a run (optional extra ``viz``: ``pip install 'microinspect[viz]'``, i.e. ``rerun-sdk``).

:class:`RerunRunRecorder` is a ``record`` hook for :func:`microinspect.sim.session.run_inspection` writing a
``.rrd`` file on a ``sim_time`` timeline (robot clock, seconds):

* ``nav/image`` (+ ``nav/depth``): the navigation view each frame, with ``nav/image/windows`` (the current sweep's
  windows as 2D boxes, labelled with their task index), ``nav/image/setpoint_path`` (the window centres the
  pipeline aimed at, navigation pixels) and ``nav/image/actual_path`` (where the inspection camera's optical axis
  met the window's depth plane, from the reported gimbal attitude through the model);
* ``ins/image``: each captured inspection frame;
* with ground truth (simulator runs): ``world/nav_camera`` and ``world/ins_camera`` (poses W_T_N, W_T_I with their
  pinholes), ``world/scene`` (the navigation depth at each partitioning back-projected to W, coloured) and
  ``world/vehicle_path`` (the body's true position).

``rerun`` is imported when a recorder is made; without it, :class:`MissingDependencyError` says how to install it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from microinspect.errors import InputError, MissingDependencyError
from microinspect.geometry.camera import Intrinsics

TIMELINE = "sim_time"


def require_rerun():
    """The ``rerun`` module, or MissingDependencyError with the install command."""
    try:
        import rerun
    except ImportError:
        raise MissingDependencyError("rerun-sdk", "viz", "writing a Rerun recording (--record rerun)") from None
    return rerun


def _set_time(rec, rr, t_s: float) -> None:
    # rerun >= 0.23 has set_time(duration=...); older releases (0.18-0.22) set_time_seconds.
    if hasattr(rec, "set_time"):
        rec.set_time(TIMELINE, duration=float(t_s))
    else:
        rec.set_time_seconds(TIMELINE, float(t_s))


def _pinhole(rr, K: Intrinsics):
    return rr.Pinhole(image_from_camera=K.K, width=K.width, height=K.height)


def _transform(rr, X_T_Y):
    w, x, y, z = (float(v) for v in X_T_Y.quat_wxyz)
    return rr.Transform3D(translation=[float(v) for v in X_T_Y.t], rotation=rr.Quaternion(xyzw=[x, y, z, w]))


class RerunRunRecorder:
    """``record`` hook writing a Rerun recording of a simulated run (see the module docstring for the entities).

    Args:
        path: the ``.rrd`` file to write.
        truth: log the 3D scene and camera poses from the simulator's ground truth.
        scene_stride: keep every ``scene_stride``-th navigation pixel (each way) for the 3D scene points.
        overwrite: replace an existing file.

    Raises:
        MissingDependencyError: rerun-sdk is not installed.
        InputError: ``path`` exists and ``overwrite`` is false.
    """

    def __init__(self, path, *, truth: bool = True, scene_stride: int = 8, overwrite: bool = False):
        self._rr = require_rerun()
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise InputError(f"{self.path} exists; a recording is never overwritten silently: choose another "
                             "--record-path or remove it")
        if not (isinstance(scene_stride, int) and scene_stride >= 1):
            raise InputError(f"scene_stride: expected an integer >= 1, got {scene_stride!r}")
        self.truth = truth
        self.scene_stride = scene_stride
        self.rec = None
        self._ctx = None
        self._partitions = 0
        self._setpoint_uv: list[tuple[float, float]] = []
        self._actual_uv: list[tuple[float, float]] = []
        self._vehicle_W: list[list[float]] = []
        self.frames = 0

    def bind(self, ctx) -> None:
        rr = self._rr
        self._ctx = ctx
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("microinspect")
        self.rec.save(str(self.path))
        # The images stay plain 2D views (a pinhole on them would put them into the root 3D space); the camera
        # frusta live under world/ with the poses.
        if self.truth:
            self.rec.log("world/nav_camera", _pinhole(rr, ctx.env.K_nav), static=True)
            self.rec.log("world/ins_camera", _pinhole(rr, ctx.env.K_ins), static=True)

    def __call__(self, step, obs) -> None:
        if self.rec is None or obs.nav is None:
            return
        rr, rec, ctx = self._rr, self.rec, self._ctx
        frame = obs.nav
        _set_time(rec, rr, frame.stamp_s)
        rec.log("nav/image", rr.Image(frame.rgb))
        depth = np.where(np.isfinite(frame.depth_m), frame.depth_m, 0.0).astype(np.float32)  # 0 = no depth
        rec.log("nav/depth", rr.DepthImage(depth, meter=1.0))
        ex = ctx.executor
        partitioned = ex.partitions > self._partitions
        if partitioned:
            self._partitions = ex.partitions
            self._setpoint_uv, self._actual_uv = [], []  # a new partition: paths in the new view
            boxes = [t.window for t in ex.tasks]
            rec.log("nav/image/windows", rr.Boxes2D(
                mins=[[w.x0, w.y0] for w in boxes], sizes=[[w.x1 - w.x0, w.y1 - w.y0] for w in boxes],
                labels=[str(t.index) for t in ex.tasks]))
        if step.center_uv is not None and np.all(np.isfinite(step.center_uv)):
            self._setpoint_uv.append(tuple(float(v) for v in step.center_uv))
            rec.log("nav/image/setpoint_path", rr.LineStrips2D([self._setpoint_uv], colors=[[255, 0, 0]]))
            state = ctx.link.state_at(frame.stamp_s)
            if state is not None and step.depth_m is not None and np.isfinite(step.depth_m) and step.depth_m > 0:
                K = ctx.model.K_ins
                uv = ctx.model.ins_to_nav_at_depth(np.array([[K.cx, K.cy]]), float(step.depth_m), state.G_R_Gt)[0]
                if np.all(np.isfinite(uv)):
                    self._actual_uv.append((float(uv[0]), float(uv[1])))
                    rec.log("nav/image/actual_path", rr.LineStrips2D([self._actual_uv], colors=[[0, 255, 0]]))
        if step.capture is not None and step.capture.image is not None:
            rec.log("ins/image", rr.Image(step.capture.image))
        if self.truth:
            self._log_truth(ctx.env.ground_truth(segmentation=False), frame, partitioned)
        self.frames += 1

    def _log_truth(self, gt, frame, partitioned: bool) -> None:
        rr, rec = self._rr, self.rec
        rec.log("world/nav_camera", _transform(rr, gt.W_T_N))
        rec.log("world/ins_camera", _transform(rr, gt.W_T_I))
        self._vehicle_W.append([float(v) for v in gt.W_T_B.t])
        rec.log("world/vehicle_path", rr.LineStrips3D([self._vehicle_W]))
        if partitioned:
            s = self.scene_stride
            K = self._ctx.env.K_nav
            vv, uu = np.mgrid[0:K.height:s, 0:K.width:s]
            d = np.asarray(frame.depth_m)[vv, uu].ravel()
            ok = np.isfinite(d) & (d > 0)
            uv = np.stack([uu.ravel()[ok], vv.ravel()[ok]], axis=1).astype(float)
            if len(uv):
                p_W = gt.W_T_N.apply(K.backproject(uv, d[ok]))
                colours = np.asarray(frame.rgb)[vv, uu].reshape(-1, 3)[ok]
                rec.log("world/scene", rr.Points3D(p_W, colors=colours))

    def close(self) -> None:
        if self.rec is not None:
            rec, self.rec = self.rec, None
            flush = getattr(rec, "flush", None)
            if callable(flush):
                flush()
            disconnect = getattr(rec, "disconnect", None)
            if callable(disconnect):
                disconnect()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()
        return False
