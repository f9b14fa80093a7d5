"""Readiness checks before anything moves: each a row (check, ok/FAIL, detail, fix) of a table.

:func:`prepare_rig` opens everything ``microinspect fly`` needs, one check at a time, and returns the
:class:`Rig` (cameras, frame source, gimbal link, kinematic model, pipeline components) with the
:class:`Readiness` table; on any FAIL it closes what it opened (the gimbal without a neutral setpoint: nothing is
commanded before every check passed) and raises :class:`NotReadyError`, whose message is the first failure and its
fix on one line. The checks:

* cameras: each opens and delivers frames at the configured size, at the configured rate within
  ``readiness.fps_tolerance`` (20 %) measured over ``readiness.fps_window_s``;
* calibration: the calibration file and the intrinsics files load, and their image sizes match the delivered
  frames (K_nav against the navigation frames, for a stereo camera the rectified size of the stereo calibration;
  K_ins against the inspection frames);
* gimbal: the autopilot's heartbeat and a GIMBAL_DEVICE_ATTITUDE_STATUS arrive within ``mavlink.connect_timeout_s``
  and the gimbal manager grants control;
* checkpoints: the segmentor, tracker and detector build from the configuration's names and parameters (a missing
  ``.onnx`` checkpoint fails here, not in the air).

A dry run (:func:`microinspect.fly.dry_run.prepare_dry_rig`) runs the same gimbal and component checks against the simulator's MAVLink
endpoint on 127.0.0.1, with the simulator's cameras (or the configured video files).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microinspect.errors import MicroInspectError
from microinspect.fly.config import FlyConfig
from microinspect.geometry.camera import Intrinsics
from microinspect.geometry.kinematics import KinematicModel
from microinspect.interfaces import registry

log = logging.getLogger("microinspect.fly")


@dataclass(frozen=True)
class Check:
    """One row of the readiness table."""

    check: str
    ok: bool
    detail: str
    fix: str = ""

    @property
    def status(self) -> str:
        return "ok" if self.ok else "FAIL"


@dataclass
class Readiness:
    """The readiness table."""

    rows: list[Check] = field(default_factory=list)

    def add(self, check: str, ok: bool, detail: str, fix: str = "") -> Check:
        row = Check(check, bool(ok), detail, fix)
        self.rows.append(row)
        log.info("readiness %s: %s: %s%s", check, row.status, detail,
                                          f" (fix: {fix})" if fix and not ok else "")
        return row

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.rows)

    @property
    def first_failure(self) -> Check | None:
        return next((r for r in self.rows if not r.ok), None)

    def table(self) -> str:
        """The rows as an aligned text table; a failed row's fix on the line under its detail."""
        heads = ("check", "status", "detail")
        w0 = max([len(heads[0])] + [len(r.check) for r in self.rows])
        w1 = len(heads[1])
        w2 = max([len(heads[2])] + [len(r.detail) for r in self.rows])
        out = [f"{heads[0]:<{w0}}  {heads[1]:<{w1}}  {heads[2]}", f"{'-' * w0}  {'-' * w1}  {'-' * min(w2, 80)}"]
        for r in self.rows:
            out.append(f"{r.check:<{w0}}  {r.status:<{w1}}  {r.detail}")
            if not r.ok and r.fix:
                out.append(f"{'':<{w0}}  {'':<{w1}}  fix: {r.fix}")
        return "\n".join(out)

    def to_json(self) -> list[dict]:
        return [{"check": r.check, "status": r.status, "detail": r.detail, "fix": r.fix} for r in self.rows]


class NotReadyError(MicroInspectError):
    """A readiness check failed; ``readiness`` holds the whole table, the message the first failure and its fix."""

    def __init__(self, readiness: Readiness):
        self.readiness = readiness
        bad = readiness.first_failure
        super().__init__(f"not ready: {bad.check}: {bad.detail}" + (f"; fix: {bad.fix}" if bad.fix else "")
                         if bad is not None else "not ready")


# --- the rig ----------------------------------------------------------------------------------------------------

@dataclass
class Rig:
    """Everything a flight runs on, opened and checked.

    Attributes:
        source: the FrameSource (``next_nav``, ``capture_inspection``, ``lost_reason``, ``close``).
        link: the gimbal link (control taken).
        model: the kinematic model with the intrinsics the pipeline works in.
        segmentor, tracker, detector: the pipeline components.
        cameras: the opened camera streams, closed by :meth:`close`.
        pump: called while the link waits for an answer (the simulator's endpoint in a dry run), else None.
        sim: the dry run's simulator (:class:`~microinspect.fly.dry_run.DrySim`), else None.
        config: the configuration the rig was prepared with (a dry run's has ``dry_run.pipeline`` applied).
    """

    source: object
    link: object
    model: KinematicModel
    segmentor: object
    tracker: object
    detector: object
    cameras: list = field(default_factory=list)
    pump: Callable[[], object] | None = None
    sim: object | None = None
    config: FlyConfig | None = None
    closed: bool = False

    def close(self, *, neutral: bool = True) -> dict:
        """Gimbal to neutral (if ``neutral``), control released (-3), cameras closed; never raises. Returns what
        was done (``{"neutral": bool, "release_sent": bool, "cameras_closed": int}``, plus the simulated gimbal's
        end state in a dry run)."""
        done = {"neutral": False, "release_sent": False, "cameras_closed": 0}
        if self.closed:
            return done
        self.closed = True
        done.update(_close_link(self.link, neutral, self.pump))
        for cam in [self.source, *self.cameras]:
            if cam is None:
                continue
            try:
                cam.close()
                done["cameras_closed"] += 1
            except Exception as e:  # noqa: BLE001 - closing must finish
                log.warning("closing %s: %s", type(cam).__name__, e)
        if self.sim is not None:
            done.update(self.sim.finish())
        return done


def _close_link(link, neutral: bool, pump) -> dict:
    if link is None:
        return {}
    want = bool(getattr(link, "_want_control", False))
    try:
        if pump is not None:
            link.close(neutral=neutral, pump=pump)
        else:
            link.close(neutral=neutral)
    except TypeError:  # a link whose close takes no pump
        link.close(neutral=neutral)
    except Exception as e:  # noqa: BLE001 - closing must finish
        log.warning("closing the gimbal link: %s", e)
    return {"neutral": bool(neutral), "release_sent": want}


# --- cameras ----------------------------------------------------------------------------------------------------

def _image(x) -> np.ndarray:
    return getattr(x, "image", x)


def _frame_size(frame) -> tuple[int, int]:
    """(width, height) of a camera frame, of the left eye for a stereo frame."""
    img = _image(getattr(frame, "left", frame))
    return int(img.shape[1]), int(img.shape[0])


def _measure(stream, first, window_s: float) -> tuple[int, float | None]:
    """Frames seen and their rate over ``window_s`` (wall clock), from their own stamps."""
    stamps = [float(first.stamp_s)]
    t_end = time.monotonic() + window_s
    while time.monotonic() < t_end and len(stamps) < 60:  # a file read without pacing gives frames at once
        f = stream.latest()
        if f is None:
            time.sleep(0.002)
            continue
        stamps.append(float(f.stamp_s))
    if len(stamps) < 3 or stamps[-1] <= stamps[0]:
        return len(stamps), None
    return len(stamps), (len(stamps) - 1) / (stamps[-1] - stamps[0])


def expected_size(spec_dict: dict) -> tuple[int, int] | None:
    """The per-eye (width, height) a camera spec asks for (CameraSpec's width is one eye's for side-by-side), None
    when unset."""
    w, h = spec_dict.get("width"), spec_dict.get("height")
    if w is None or h is None:
        return None
    return int(w), int(h)


def check_camera(ready: Readiness, name: str, spec_dict: dict, opener: Callable, cfg: FlyConfig):
    """Open one camera and check what it delivers; the opened stream and its per-eye frame size, or (None, None).

    ``opener(name, spec_dict, timeout_s)`` returns an opened stream with ``latest()`` (its first frame waited
    for) or raises a MicroInspectError naming the camera.
    """
    check = f"{name} camera"
    src = spec_dict.get("source")
    try:
        stream = opener(name, spec_dict, cfg.readiness.camera_timeout_s)
    except MicroInspectError as e:
        ready.add(check, False, str(e), f"check the {name} camera's source ({src}) in cameras.{name}")
        return None, None
    try:
        t_end = time.monotonic() + cfg.readiness.camera_timeout_s
        first = stream.latest()
        while first is None and time.monotonic() < t_end:
            time.sleep(0.005)
            first = stream.latest()
        if first is None:
            why = getattr(stream, "lost_reason", None) or "no frame"
            ready.add(check, False, f"{src}: opened but delivered no frame within "
                                    f"{cfg.readiness.camera_timeout_s:g} s ({why})",
                      "check the camera's mode and cable; raise readiness.camera_timeout_s for a slow start")
            stream.close()
            return None, None
        size = _frame_size(first)
        want = expected_size(spec_dict)
        if want is not None and size != want:
            ready.add(check, False, f"{src}: delivers {size[0]}x{size[1]} per eye, expected {want[0]}x{want[1]}",
                      f"set cameras.{name}.width/height to the camera's mode, or switch the camera's mode")
            stream.close()
            return None, None
        fps_want = spec_dict.get("fps")
        n, fps = _measure(stream, first, cfg.readiness.fps_window_s) if fps_want else (1, None)
        if fps_want:
            tol = cfg.readiness.fps_tolerance
            if fps is None or abs(fps - fps_want) > tol * fps_want:
                got = "too few frames" if fps is None else f"{fps:.1f} fps"
                ready.add(check, False, f"{src}: {got} over {cfg.readiness.fps_window_s:g} s ({n} frames), "
                                        f"expected {fps_want:g} fps +-{100 * tol:.0f}%",
                          f"set cameras.{name}.fps to the camera's rate, lower the resolution, or check the "
                          "USB bandwidth (one camera per USB 3 port)")
                stream.close()
                return None, None
        rate = f", {fps:.1f} fps" if fps is not None else ""
        ready.add(check, True, f"{src}: {size[0]}x{size[1]}{rate}")
        return stream, size
    except Exception:
        stream.close()
        raise


def open_camera_stream(name: str, spec_dict: dict, timeout_s: float, *, clock=None):
    """The default opener: a :class:`microinspect.io.cameras.CameraStream`, opened (its first frame checked)."""
    from microinspect.io.camera_spec import CameraSpec
    from microinspect.io.cameras import CameraStream

    spec = CameraSpec.from_dict(spec_dict, where=f"cameras.{name}")
    stream = CameraStream(spec, name=name, **({"clock": clock} if clock is not None else {}))
    stream.open(timeout_s=timeout_s)  # closes itself when it raises
    return stream


def open_stereo_stream(name: str, spec_dict: dict, timeout_s: float, right: dict | None = None, *, clock=None):
    """A :class:`microinspect.io.stereo_stream.StereoStream`, opened: one side-by-side camera, or ``spec_dict`` (left)
    and ``right``."""
    from microinspect.io.camera_spec import CameraSpec
    from microinspect.io.cameras import CameraStream
    from microinspect.io.stereo_stream import StereoStream

    kw = {"clock": clock} if clock is not None else {}
    left = CameraStream(CameraSpec.from_dict(spec_dict, where=f"cameras.{name}"), name=name, **kw)
    r = None if right is None else CameraStream(CameraSpec.from_dict(right, where=f"cameras.{name}.right"),
                                                name=f"{name} right", **kw)
    stereo = StereoStream(left, r, name=name)
    try:
        stereo.open(timeout_s)
    except BaseException:
        stereo.close()
        raise
    return stereo


# --- calibration ------------------------------------------------------------------------------------------------

def _size(K: Intrinsics) -> tuple[int, int]:
    return int(K.width), int(K.height)


def load_stereo_calibration(path: str):
    """A StereoCalibration from an OpenCV YAML or a 'left.yaml,right.yaml' camera_info pair."""
    from microinspect.perception.stereo_calibration import StereoCalibration

    parts = [p for p in path.split(",") if p]
    if len(parts) == 2:
        return StereoCalibration.from_camera_info_pair(parts[0], parts[1])
    return StereoCalibration.from_opencv_yaml(parts[0])


def check_calibration(ready: Readiness, cfg: FlyConfig, nav_size, ins_size, *, stereo_loader=None):
    """Load the calibration and intrinsics and check their sizes against the delivered frames.

    Returns (model, stereo depth or None), or (None, None) after a FAIL row."""
    from microinspect.io.calibration_file import load_calibration
    from microinspect.io.camera_info import load_camera_info

    path = cfg.calibration_path
    if not path:
        ready.add("calibration", False, "no calibration file given",
                  "run 'microinspect calibrate' and set calibration: in the drone config")
        return None, None
    try:
        model = load_calibration(path)[0]
    except MicroInspectError as e:
        # The loader names the file itself.
        ready.add("calibration", False, str(e), "point calibration: at the file 'microinspect calibrate' wrote")
        return None, None
    sources = {"K_nav": f"{Path(path).name}", "K_ins": f"{Path(path).name}"}
    for key, p in (("K_nav", cfg.intrinsics.nav), ("K_ins", cfg.intrinsics.ins)):
        if p:
            try:
                K = load_camera_info(p)
            except (MicroInspectError, OSError) as e:
                ready.add("intrinsics", False, f"{p}: {e}", f"fix or remove intrinsics.{key[2:]}")
                return None, None
            model = dataclasses.replace(model, **{key: K})
            sources[key] = Path(p).name
    stereo = None
    nav = cfg.cameras.nav
    if nav.kind == "stereo":
        try:
            calib = (stereo_loader or load_stereo_calibration)(nav.stereo_calibration)
            from microinspect.perception.stereo import StereoDepth

            stereo = StereoDepth(calib, min_depth_m=cfg.pipeline.depth_range_m[0],
                                 max_depth_m=cfg.pipeline.depth_range_m[1])
            K_rect = stereo.rectified_intrinsics
        except (MicroInspectError, ImportError, OSError) as e:
            ready.add("stereo calibration", False, f"{nav.stereo_calibration}: {e}",
                      "point cameras.nav.stereo_calibration at the stereo calibration of this camera")
            return None, None
        calib_size = tuple(int(x) for x in getattr(calib, "image_size", _size(K_rect)))
        if nav_size is not None and calib_size != tuple(nav_size):
            ready.add("stereo calibration", False, f"{nav.stereo_calibration}: calibrated at {calib_size[0]}x"
                                                   f"{calib_size[1]} per eye, the camera delivers {nav_size[0]}x"
                                                   f"{nav_size[1]}",
                      "calibrate the stereo camera at the mode flown, or set the camera's mode to the calibrated one")
            return None, None
        if _size(model.K_nav) != _size(K_rect):
            ready.add("calibration", False, f"{path}: K_nav is {model.K_nav.width}x{model.K_nav.height}, the "
                                            f"rectified stereo image {K_rect.width}x{K_rect.height}",
                      "calibrate with the rectified left image of the stereo camera (its rectified intrinsics)")
            return None, None
        model = dataclasses.replace(model, K_nav=K_rect)
        sources["K_nav"] = "stereo rectification"
        ready.add("stereo calibration", True, f"{Path(nav.stereo_calibration.split(',')[0]).name}: rectified "
                                              f"{K_rect.width}x{K_rect.height}, fx {K_rect.fx:.1f} px")
    else:
        if nav_size is not None and _size(model.K_nav) != tuple(nav_size):
            ready.add("calibration", False, f"K_nav ({sources['K_nav']}) is {model.K_nav.width}x"
                                            f"{model.K_nav.height}, the nav camera delivers {nav_size[0]}x"
                                            f"{nav_size[1]}",
                      "use intrinsics of the camera's mode (intrinsics.nav) or set the camera to the calibrated mode")
            return None, None
    if ins_size is not None and _size(model.K_ins) != tuple(ins_size):
        ready.add("calibration", False, f"K_ins ({sources['K_ins']}) is {model.K_ins.width}x{model.K_ins.height}, "
                                        f"the ins camera delivers {ins_size[0]}x{ins_size[1]}",
                  "use intrinsics of the camera's mode and zoom (intrinsics.ins) or set the camera to that mode")
        return None, None
    ready.add("calibration", True, f"{Path(path).name}: K_nav {model.K_nav.width}x{model.K_nav.height} "
                                   f"({sources['K_nav']}), K_ins {model.K_ins.width}x{model.K_ins.height} "
                                   f"({sources['K_ins']})")
    return model, stereo


# --- gimbal -----------------------------------------------------------------------------------------------------

def check_gimbal(ready: Readiness, cfg: FlyConfig, *, url: str | None = None, clock=None, pump=None,
                 link_factory: Callable | None = None):
    """Open the MAVLink link, wait for the heartbeat and a gimbal attitude report, take control.

    Returns the link, or None after a FAIL row (the link then closed without a setpoint)."""
    from microinspect.errors import LinkError

    m = cfg.mavlink
    url = url or m.url
    factory = link_factory or open_fly_link
    t0 = time.monotonic()
    try:
        link = factory(cfg, url=url, clock=clock, pump=pump)
    except (LinkError, MicroInspectError) as e:
        ready.add("gimbal", False, str(e), _gimbal_fix(url, str(e)))
        return None
    # A heartbeat alone is the autopilot; the gimbal itself must report its attitude.
    deadline = time.monotonic() + m.connect_timeout_s
    while link.timeline.gimbal.newest_s is None and time.monotonic() < deadline:
        if pump is not None:
            pump()
        link.poll()
        time.sleep(0 if pump is not None else 0.01)
    if link.timeline.gimbal.newest_s is None:
        link.close(neutral=False, **({"pump": pump} if pump else {}))
        ready.add("gimbal", False, f"vehicle {link.target_system} on {url} answers, but no "
                                   f"GIMBAL_DEVICE_ATTITUDE_STATUS within {m.connect_timeout_s:g} s",
                  "check the gimbal's power and its link to the autopilot; on PX4 MNT_MODE_IN = 4 and "
                  "MNT_MODE_OUT = 2 (MAVLink gimbal protocol v2)")
        return None
    who = "" if link.has_control is None else f", control {'granted' if link.has_control else 'NOT granted'}"
    ready.add("gimbal", True, f"vehicle {link.target_system} on {url}: heartbeat, gimbal attitude status{who} "
                              f"({time.monotonic() - t0:.1f} s)")
    return link


def _gimbal_fix(url: str, err: str) -> str:
    if "refused" in err or "control" in err:
        return "another controller (a ground station) may hold the gimbal; release it there, or check MNT_MODE_IN/OUT"
    if url.startswith(("udp", "tcp")):
        return ("check mavlink.url and that the autopilot streams MAVLink there (PX4: a MAVLink instance in onboard "
                "mode on that port)")
    return ("check mavlink.url (the serial device) and mavlink.baud against the autopilot's MAV_1 port "
            "(MAV_1_CONFIG, SER_TEL2_BAUD)")


def open_fly_link(cfg: FlyConfig, *, url: str, clock=None, pump=None):
    """The flight's gimbal link (:class:`microinspect.fly.runner.FlyMavlinkLink`): connected, control taken."""
    from microinspect.fly.runner import FlyMavlinkLink

    m = cfg.mavlink
    kw = dict(m.options)
    if clock is not None:
        kw["clock"] = clock
    link = FlyMavlinkLink(url, baud=m.baud, source_system=m.source_system, source_component=m.source_component,
                          target_system=m.target_system, target_component=m.target_component,
                          gimbal_device_id=m.gimbal_device_id, claim_with=m.claim_with,
                          estimate_clock_offset=m.estimate_clock_offset if clock is None else False, **kw)
    try:
        link.connect(timeout_s=m.connect_timeout_s, pump=pump)
        link.take_control(pump=pump)
    except BaseException:
        link.close(neutral=False, **({"pump": pump} if pump else {}))
        raise
    return link


# --- components -------------------------------------------------------------------------------------------------

def check_components(ready: Readiness, cfg: FlyConfig):
    """Build the segmentor, tracker and detector (loading their checkpoints); None for each that failed."""
    out = {}
    for kind, comp, needed in registry.component_slots(cfg.pipeline):
        if not needed:
            out[kind] = None
            continue
        params = dict(comp.params)
        try:
            params = registry.component_params(kind, comp)
            obj = registry.make_component(kind, comp)
        except (MicroInspectError, OSError, TypeError, ValueError) as e:
            ckpt = params.get("checkpoint")
            ready.add(kind, False, f"{comp.name}{f' ({ckpt})' if ckpt else ''}: {e}",
                      f"check pipeline.{kind}.name and params (a .pt exports to ONNX with 'yolo export model=best.pt "
                      "format=onnx imgsz=640')")
            out[kind] = False
            continue
        ckpt = params.get("checkpoint")
        ready.add(kind, True, f"{comp.name}" + (f": {Path(str(ckpt)).name} loaded" if ckpt else ""))
        out[kind] = obj
    return out


# --- the whole rig ----------------------------------------------------------------------------------------------

def _abandon(ready: Readiness, opened: list, link, pump) -> None:
    """Close what was opened after a failed check (no gimbal setpoint) and raise."""
    _close_link(link, False, pump)
    for c in opened:
        try:
            c.close()
        except Exception as e:  # noqa: BLE001
            log.warning("closing after a failed check: %s", e)
    raise NotReadyError(ready)


def _roi_fn_holder():
    """A settable ``roi_fn`` for the frame source: the runner points it at the running sweep's surface box."""
    box: dict = {"fn": None}

    def roi():
        fn = box["fn"]
        return None if fn is None else fn()

    return box, roi


def _check_cameras(ready: Readiness, cfg: FlyConfig, camera_opener=None, stereo_opener=None, clock=None):
    """Open and check the navigation camera (and its depth stream) and the inspection camera."""
    opened: list = []
    nav_cfg = cfg.cameras.nav
    kw = {} if clock is None else {"clock": clock}
    cam_open = camera_opener or (lambda n, s, t: open_camera_stream(n, s, t, **kw))
    if nav_cfg.kind == "stereo":
        st_open = stereo_opener or (lambda n, s, t: open_stereo_stream(n, s, t, nav_cfg.right, **kw))
        nav, nav_size = check_camera(ready, "nav", nav_cfg.spec_dict, st_open, cfg)
    else:
        nav, nav_size = check_camera(ready, "nav", nav_cfg.spec_dict, cam_open, cfg)
    opened += [nav] if nav is not None else []
    depth_stream = None
    if nav_cfg.kind != "stereo":
        depth_stream, _ = check_camera(ready, "nav depth", nav_cfg.depth, cam_open, cfg)
        opened += [depth_stream] if depth_stream is not None else []
    ins, ins_size = check_camera(ready, "ins", cfg.cameras.ins, cam_open, cfg)
    opened += [ins] if ins is not None else []
    return nav, nav_size, depth_stream, ins, ins_size, opened


def prepare_rig(cfg: FlyConfig, *, camera_opener: Callable | None = None, stereo_opener: Callable | None = None,
                source_factory: Callable | None = None, link_factory: Callable | None = None,
                stereo_loader: Callable | None = None) -> tuple[Rig, Readiness]:
    """Open and check the real rig (the factories are for tests; the defaults open real devices).

    Raises:
        NotReadyError: a check failed (the table is in the exception; everything opened is closed again).
    """
    ready = Readiness()
    nav, nav_size, depth_stream, ins, ins_size, opened = _check_cameras(ready, cfg, camera_opener, stereo_opener)
    model, stereo = check_calibration(ready, cfg, nav_size, ins_size, stereo_loader=stereo_loader)
    comps = check_components(ready, cfg)
    link = None
    if ready.ok:  # the gimbal is taken only when everything else is ready (control is a command too)
        link = check_gimbal(ready, cfg, link_factory=link_factory)
    else:
        ready.add("gimbal", False, "not contacted: an earlier check failed", "fix the failures above first")
    if not ready.ok:
        _abandon(ready, opened, link, None)
    holder, roi = _roi_fn_holder()
    make_source = source_factory or _drone_source
    source = make_source(nav=nav, ins=ins, depth=stereo, depth_stream=depth_stream, K_nav=model.K_nav, roi_fn=roi)
    source.roi_holder = holder
    rig = Rig(source=source, link=link, model=model, segmentor=comps["segmentor"], tracker=comps["tracker"],
              detector=comps["detector"], cameras=opened, config=cfg)
    return rig, ready


def _drone_source(**kw):
    from microinspect.io.drone_source import DroneFrameSource

    kw = {k: v for k, v in kw.items() if v is not None or k in ("depth",)}
    return DroneFrameSource(kw.pop("nav"), kw.pop("ins"), **kw)
