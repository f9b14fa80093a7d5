"""The dry run: ``fly --dry-run`` against the simulator, with the same readiness checks as a real rig.

The simulator's gimbal answers through its MAVLink endpoint on 127.0.0.1 (:class:`DrySim`); the cameras are the
simulator's renders (:class:`SimFrameSource`, :class:`SimStereoFrameSource`) or the configured video files stepped
in lockstep with the simulation (:class:`LockstepSource`). Everything the flight itself does is ``fly``'s own code.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from pathlib import Path

from microinspect.fly.config import FlyConfig
from microinspect.fly.readiness import (
    Readiness,
    Rig,
    _abandon,
    _check_cameras,
    _drone_source,
    _roi_fn_holder,
    check_calibration,
    check_components,
    check_gimbal,
    open_camera_stream,
    open_stereo_stream,
)
from microinspect.geometry.kinematics import KinematicModel
from microinspect.perception.presets import tuned_for_scene

log = logging.getLogger(__name__)


class SimFrameSource:
    """A FrameSource on the simulator's renders: each ``next_nav`` steps the simulation (through its MAVLink
    endpoint, in lockstep) to the next navigation frame. The dry run's stand-in for the real cameras."""

    def __init__(self, sim: DrySim):
        self.sim = sim
        self.lost_reason: str | None = None
        self.roi_holder = None

    @property
    def finished(self) -> bool:
        """The dry run is over (its simulated time is up, or the drone collided): the session ends, it does not
        wait for frames that will never come."""
        return self.lost_reason is not None

    def next_nav(self):
        obs = self.sim.pending
        self.sim.pending = None
        while obs is None or obs.nav is None:
            if self.sim.env.t_s >= self.sim.max_time_s:
                self.lost_reason = f"dry run: simulated time reached {self.sim.max_time_s:g} s"
                return None
            obs = self.sim.endpoint.step()
            if obs.collision:
                self.lost_reason = "dry run: the simulated drone collided"
                return None
        return obs.nav

    def capture_inspection(self):
        from microinspect.interfaces import InspectionFrame

        return InspectionFrame(self.sim.env.render_inspection(), self.sim.env.t_s)

    def close(self) -> None:
        return None


class SimStereoFrameSource(SimFrameSource):
    """The dry run of a stereo drone: the simulator's stereo pair (left eye at the navigation camera's pose) and
    :class:`~microinspect.perception.stereo.StereoDepth` on the surface box, as a real stereo camera would give."""

    def __init__(self, sim: DrySim):
        from microinspect.perception.stereo import StereoDepth

        super().__init__(sim)
        self.depth = StereoDepth(sim.env.stereo_calibration())
        self.roi_holder, self._roi = _roi_fn_holder()

    def next_nav(self):
        from microinspect.interfaces import NavFrame

        frame = super().next_nav()
        if frame is None:
            return None
        st = self.sim.env.render_stereo()
        depth = self.depth.compute(st.left_rgb, st.right_rgb, roi=self._roi())
        return NavFrame(rgb=st.left_rgb, depth_m=depth, stamp_s=frame.stamp_s, seq=frame.seq)


class DrySim:
    """The dry run's simulator: the environment, its MAVLink endpoint on 127.0.0.1, and the shutdown check."""

    def __init__(self, cfg: FlyConfig):
        from microinspect.sim.config import SimConfig
        from microinspect.sim.env import SimEnv
        from microinspect.sim.mavlink_endpoint import SimMavlinkEndpoint
        from microinspect.sim.session import free_udp_port

        d = cfg.dry_run
        render = {"render": {"nav": False}} if d.cameras == "config" else {}
        self.env = SimEnv(SimConfig.build(scene=d.scene, seed=d.seed, **render))
        self.port = free_udp_port()
        self.endpoint = SimMavlinkEndpoint(self.env, f"udpout:127.0.0.1:{self.port}")
        self.pending = self.endpoint.reset(d.seed)
        self.max_time_s = d.max_time_s
        self.settle_s = d.settle_s
        self.final: dict = {}

    @property
    def url(self) -> str:
        return f"udpin:127.0.0.1:{self.port}"

    def finish(self) -> dict:
        """After the link closed: run the simulation ``settle_s`` on to see where the gimbal goes, then close."""
        out = {}
        try:
            t_end = self.env.t_s + self.settle_s
            obs = self.endpoint.observation
            while self.settle_s > 0 and self.env.t_s < t_end and obs is not None and not obs.terminated:
                obs = self.endpoint.step()
            sp = self.endpoint.setpoints[-1] if self.endpoint.setpoints else None
            g = obs.gimbal if obs is not None else None
            out = {
                "sim_last_setpoint_neutral": None if sp is None else bool(sp.neutral),
                "sim_primary_control": list(self.endpoint.primary_control),
                "sim_gimbal_pitch_deg": None if g is None else round(math.degrees(g.pitch_rad), 4),
                "sim_gimbal_yaw_deg": None if g is None else round(math.degrees(g.yaw_rad), 4),
                "sim_time_s": round(self.env.t_s, 3),
                # What the simulated vehicle received from us, by message type (the pipeline never commands motion).
                "sim_received": {k: v for k, v in self.endpoint.counts.items() if k.isupper()},
            }
        except Exception as e:  # noqa: BLE001 - a broken simulator must not stop the shutdown
            log.warning("dry run: could not settle the simulated gimbal: %s", e)
        finally:
            self.endpoint.close()
            self.env.close()
        self.final = out
        return out


def prepare_dry_rig(cfg: FlyConfig, *, camera_opener: Callable | None = None,
                    source_factory: Callable | None = None) -> tuple[Rig, Readiness]:
    """The dry run's rig: the simulator's gimbal through MAVLink on 127.0.0.1 and the simulator's cameras (or the
    configured video files with ``dry_run.cameras: config``), with the same readiness checks.

    Raises:
        NotReadyError: a check failed (everything opened is closed again).
    """
    cfg = cfg.for_dry_run()
    ready = Readiness()
    sim = DrySim(cfg)
    try:
        scene = sim.env.scene
        opened: list = []
        mode = cfg.dry_run.cameras
        if mode == "auto":
            mode = "sim-stereo" if cfg.cameras.nav.kind == "stereo" else "sim"
        if mode in ("sim", "sim-stereo"):
            model = sim.env.true_model()
            if mode == "sim-stereo":
                source = SimStereoFrameSource(sim)
                # The left eye sits at the RGB-D camera's optical frame: the same extrinsics, the eye's intrinsics.
                model = KinematicModel(source.depth.rectified_intrinsics, model.K_ins, model.G_T_N, model.Gt_t_G,
                                       model.C_T_Gt)
                what = "stereo pair, depth by StereoDepth on the surface box"
            else:
                source = SimFrameSource(sim)
                what = "RGB-D"
            K_nav, K_ins = model.K_nav, model.K_ins
            ready.add("nav camera", True, f"simulator render {K_nav.width}x{K_nav.height} {what} (dry run, scene "
                                          f"{cfg.dry_run.scene})")
            ready.add("ins camera", True, f"simulator render {K_ins.width}x{K_ins.height} (dry run)")
            ready.add("calibration", True, "simulator's true calibration (dry run)"
                      + (f"; {Path(cfg.calibration_path).name} not used" if cfg.calibration_path else ""))
            stereo = depth_stream = nav = ins = None
            opened = []
        else:
            # Files against the simulator: one frame per call, stamped on the simulation clock (lockstep).
            opener = camera_opener or (lambda n, s, t: open_camera_stream(n, {**s, "realtime": False}, t,
                                                                          clock=sim.endpoint.now_s))
            stereo_opener = None if camera_opener else (lambda n, s, t: open_stereo_stream(
                n, {**s, "realtime": False}, t, cfg.cameras.nav.right, clock=sim.endpoint.now_s))
            nav, nav_size, depth_stream, ins, ins_size, opened = _check_cameras(ready, cfg, opener, stereo_opener)
            model, stereo = check_calibration(ready, cfg, nav_size, ins_size)
            source = None
        cfg = cfg.model_copy(update={"pipeline": tuned_for_scene(cfg.pipeline, scene)})
        comps = check_components(ready, cfg)
        link = None
        if ready.ok:
            link = check_gimbal(ready, cfg, url=sim.url, clock=sim.endpoint.now_s, pump=sim.endpoint.pump)
        else:
            ready.add("gimbal", False, "not contacted: an earlier check failed", "fix the failures above first")
        if not ready.ok:
            _abandon(ready, opened, link, sim.endpoint.pump)
        if source is None:
            holder, roi = _roi_fn_holder()
            source = (source_factory or _drone_source)(nav=nav, ins=ins, depth=stereo, depth_stream=depth_stream,
                                                       K_nav=model.K_nav, roi_fn=roi)
            source = LockstepSource(source, sim)
            source.roi_holder = holder
    except BaseException:
        sim.finish()
        raise
    rig = Rig(source=source, link=link, model=model, segmentor=comps["segmentor"], tracker=comps["tracker"],
              detector=comps["detector"], cameras=opened, pump=sim.endpoint.pump, sim=sim, config=cfg)
    return rig, ready


class LockstepSource:
    """Configured cameras (video files) against the simulator's gimbal: the simulation is stepped up to each
    frame's stamp, so the gimbal's reports cover the frame (the cameras' clock must be the simulator's)."""

    def __init__(self, inner, sim: DrySim):
        self.inner, self.sim = inner, sim
        self.roi_holder = None

    @property
    def lost_reason(self):
        return getattr(self.inner, "lost_reason", None)

    @property
    def last_reason(self):
        """The cameras' reason for the last frame they did not give (a capture's, said in its event)."""
        return getattr(self.inner, "last_reason", None)

    @property
    def finished(self) -> bool:
        return self.sim.env.t_s >= self.sim.max_time_s

    def next_nav(self):
        if self.finished:
            return None
        frame = self.inner.next_nav()
        if frame is None:
            self.sim.endpoint.step()  # time goes on without frames
            return None
        while self.sim.env.t_s < frame.stamp_s:
            obs = self.sim.endpoint.step()
            if obs.terminated:
                raise RuntimeError("dry run: the simulated drone collided")
        return frame

    def capture_inspection(self):
        return self.inner.capture_inspection()

    def close(self) -> None:
        self.inner.close()
