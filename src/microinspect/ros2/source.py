"""The FrameSource of the node: navigation and inspection frames from ROS 2 topics.

Subscription callbacks (the rclpy executor's thread) only keep messages; the run loop's thread converts them.
Colour and depth are paired by equal stamps (within ``max_sync_skew_s``); only the newest pair is kept, so a
slow step never builds a queue (newest-frame semantics): a pair replaced before it was taken counts as dropped,
a colour image whose depth never came (or the reverse) as unpaired, and a pair older than the one already taken
as stale. A camera is lost when no navigation pair has arrived for ``stale_after_s`` of node time (the simulator's
clock under ``use_sim_time``). Under ``use_sim_time`` (``clock_stall_s``) it is lost too when the run loop has
waited that many wall seconds for a pair while ``/clock`` stood still: the simulator or bag player stopped, and
node time with it, so no node-time gap could ever show it.

Stereo input (``nav_input: stereo``): the pair is a rectified left and right image, paired by stamps the same way;
the run loop computes the depth of the left image with :class:`~microinspect.perception.stereo.StereoDepth`
(calibration from the two camera_infos: the left P, the baseline from the right P), only inside the surface box
the runner points ``roi_holder`` at once a sweep has partitioned (the whole frame while it acquires), as ``fly``
does with a stereo camera.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from microinspect.errors import InputError
from microinspect.geometry.camera import Intrinsics
from microinspect.interfaces import InspectionFrame, NavFrame
from microinspect.ros2 import convert

log = logging.getLogger(__name__)

#: A navigation pair stamped this many seconds before the last one taken is no late copy (a lockstep simulator's
#: resend, a reordered message) but a camera whose clock started again: the source says so (:attr:`lost_reason`).
STAMPS_BACK_S = 1.0
#: Pairs that keep coming stamped this many seconds (or more) behind the node's clock are on another clock (a bag
#: played without --clock, a driver's hardware clock): the source says so instead of 'no pair for 86400 s'.
STAMPS_OFF_S = 5.0
#: Wall seconds of navigation images arriving without ever making a pair before the camera counts as lost, with
#: why (one stream missing, or stamps further apart than ``max_sync_skew_s``).
NEVER_PAIRED_S = 2.0
#: Pairs in a row that could not be used (a depth encoding not read, a size that is not the calibration's, no
#: camera_info) before the camera counts as lost, with the last one's reason.
SKIPS_LOST = 5


@dataclass
class SourceStats:
    """Counters of the topic frame source."""

    nav_pairs: int = 0
    taken: int = 0
    dropped: int = 0      # a newer pair replaced one before the run loop took it
    stale: int = 0        # a pair older than the last one taken
    unpaired: int = 0     # colour or depth images that found no partner
    ins_frames: int = 0
    bad_messages: int = 0

    def to_dict(self) -> dict:
        return dict(vars(self))


class RosFrameSource:
    """Navigation (colour + registered depth, or a rectified stereo pair) and inspection frames from topics (the
    FrameSource Protocol).

    Args:
        clock: the node's clock in seconds (``use_sim_time``: the simulator's).
        K_nav, K_ins: the calibration's intrinsics; the camera_info and the frames must agree with them.
        max_sync_skew_s: the largest stamp difference of a colour/depth pair.
        stale_after_s: no navigation pair for this long (node time) is a lost camera.
        capture_timeout_s: wall seconds :meth:`capture_inspection` waits for a frame exposed after the request.
        on_pair: called with each new pair's stamp in the callback thread (the node acknowledges frames the run
            loop will not take while it is idle).
        on_skipped: called with a taken pair's stamp and the reason when it could not be made a frame (no
            camera_info yet, a bad image): the node acknowledges it, as a lockstep simulator waits for every frame.
        on_capture_request: called with the request time when a capture is wanted (the node publishes it on
            /microinspect/capture_request for a triggered camera; a free-running one ignores it).
        nav_input: "rgbd" (:meth:`on_rgb` + :meth:`on_depth`) or "stereo" (:meth:`on_left` + :meth:`on_right`,
            :meth:`on_left_info` + :meth:`on_right_info`).
        depth_range_m: the stereo matcher's (min, max) depth, metres (the pipeline's ``depth_range_m``).
        clock_stall_s: under ``use_sim_time``, wall seconds the run loop may wait for a pair with the node's
            clock standing still before the camera counts as lost (None: the node's clock is the wall clock).
    """

    def __init__(self, clock: Callable[[], float], K_nav: Intrinsics, K_ins: Intrinsics, *,
                 max_sync_skew_s: float = 0.005, stale_after_s: float = 0.5, capture_timeout_s: float = 1.0,
                 on_pair: Callable[[float], None] | None = None,
                 on_skipped: Callable[[float, str], None] | None = None,
                 on_capture_request: Callable[[float], None] | None = None, nav_input: str = "rgbd",
                 depth_range_m: tuple[float, float] = (0.2, 19.0), clock_stall_s: float | None = None):
        if nav_input not in ("rgbd", "stereo"):
            raise InputError(f"nav_input: expected 'rgbd' or 'stereo', got {nav_input!r}")
        self.clock = clock
        self.K_nav, self.K_ins = K_nav, K_ins
        self.max_sync_skew_s = float(max_sync_skew_s)
        self.stale_after_s = float(stale_after_s)
        self.clock_stall_s = None if clock_stall_s is None else float(clock_stall_s)
        self._waiting: tuple[float, float] | None = None  # (wall, node clock) when the loop began to wait
        self.capture_timeout_s = float(capture_timeout_s)
        self.on_pair = on_pair
        self.on_skipped = on_skipped
        self.on_capture_request = on_capture_request
        self.stats = SourceStats()
        self.last_reason: str | None = None
        self.last_exposure_s: float | None = None  # stamp of the inspection frame the last capture took
        self.errors: deque[str] = deque(maxlen=20)
        self.nav_input = nav_input
        self.depth_range_m = (float(depth_range_m[0]), float(depth_range_m[1]))
        # Stereo: the runner points roi_holder["fn"] at the sweep's surface box (depth is matched only there).
        self.roi_holder = {"fn": None} if nav_input == "stereo" else None
        self.stereo = None                    # StereoDepth, built from the first pair of camera_infos
        self._stereo_info: dict = {"left": None, "right": None}
        self._lock = threading.Condition()
        self._rgb: deque = deque(maxlen=8)    # (stamp, msg)
        self._depth: deque = deque(maxlen=8)
        self._pair = None                     # (stamp, rgb msg, depth msg), not yet taken
        self._last_pair_s: float | None = None
        self._stamps_back: tuple[float, float] | None = None  # (stamp, last taken) of pairs from a restarted clock
        self._pair_wall: float | None = None  # monotonic time the last pair was made (stale ones too)
        self._image_wall: float | None = None  # ... the first navigation image that found no partner came
        self._skew_s: float | None = None  # the stamp difference to the other stream's nearest image, then
        self._seen: dict = {}  # stream ("colour"/"depth" or "left"/"right") -> monotonic time of its last image
        self._skips = 0  # taken pairs in a row that could not be used
        self._last_taken_s: float | None = None
        self._ins = None                      # (stamp, msg, compressed)
        self._seq = 0
        self._streams = ("left", "right") if nav_input == "stereo" else ("colour", "depth")
        self._skip_reason = ""
        self._frames_warned = False
        self._ahead_since: float | None = None  # monotonic time pairs were first seen stamped ahead of the clock
        self._info_checked = {"nav": False, "ins": False}
        self._closed = False

    # --- callbacks (executor thread) ------------------------------------------------------------------------
    def on_rgb(self, msg) -> None:
        self._add(self._rgb, self._depth, msg, colour=True)

    def on_depth(self, msg) -> None:
        self._add(self._depth, self._rgb, msg, colour=False)

    # Stereo: the left image takes the colour slot (it is the navigation view), the right one the depth slot.
    on_left = on_rgb
    on_right = on_depth

    def on_left_info(self, msg) -> None:
        self._check_info("nav", msg, self.K_nav)
        with self._lock:
            if self._stereo_info["left"] is None:
                self._stereo_info["left"] = msg

    def on_right_info(self, msg) -> None:
        with self._lock:
            if self._stereo_info["right"] is None:
                self._stereo_info["right"] = msg

    def _add(self, mine: deque, other: deque, msg, colour: bool) -> None:
        t = convert.stamp_to_s(msg.header.stamp)
        wall = time.monotonic()
        with self._lock:
            self._seen[self._streams[0 if colour else 1]] = wall
            match = next((m for s, m in other if abs(s - t) <= self.max_sync_skew_s), None)
            if match is None:
                if len(mine) == mine.maxlen:
                    self.stats.unpaired += 1
                mine.append((t, msg))
                if self._image_wall is None:
                    self._image_wall = wall
                self._skew_s = min((abs(s - t) for s, _ in other), default=None)
                return
            self._image_wall = None
            self._pair_wall = wall
            other_kept = [(s, m) for s, m in other if s > t + self.max_sync_skew_s]
            self.stats.unpaired += len(other) - len(other_kept) - 1
            other.clear()
            other.extend(other_kept)
            mine_kept = [(s, m) for s, m in mine if s > t + self.max_sync_skew_s]
            self.stats.unpaired += len(mine) - len(mine_kept)
            mine.clear()
            mine.extend(mine_kept)
            if self._last_taken_s is not None and t <= self._last_taken_s:
                self.stats.stale += 1
                if self._last_taken_s - t > STAMPS_BACK_S:  # not a late copy: the camera's clock started again
                    self._stamps_back = (t, self._last_taken_s)
                return
            self._stamps_back = None
            if self._pair is not None:
                self.stats.dropped += 1
            rgb, depth = (msg, match) if colour else (match, msg)
            self._pair = (t, rgb, depth)
            self._last_pair_s = t
            self.stats.nav_pairs += 1
            self._lock.notify_all()
        if self.on_pair is not None:
            self.on_pair(t)

    def on_ins(self, msg, compressed: bool = False) -> None:
        with self._lock:
            self._ins = (convert.stamp_to_s(msg.header.stamp), msg, compressed)
            self.stats.ins_frames += 1
            self._lock.notify_all()

    def on_nav_info(self, msg) -> None:
        self._check_info("nav", msg, self.K_nav)

    def on_ins_info(self, msg) -> None:
        self._check_info("ins", msg, self.K_ins)

    def _check_info(self, which: str, msg, K: Intrinsics) -> None:
        if self._info_checked[which]:
            return
        self._info_checked[which] = True
        try:
            got = convert.intrinsics_of(msg)
        except InputError as e:
            self.errors.append(str(e))
            log.warning("%s camera_info: %s", which, e)
            return
        if (got.width, got.height) != (K.width, K.height) or max(
                abs(got.fx - K.fx), abs(got.fy - K.fy), abs(got.cx - K.cx), abs(got.cy - K.cy)) > 0.5:
            why = (f"{which} camera_info ({got.width}x{got.height}, fx {got.fx:.2f}) does not match the "
                   f"calibration's ({K.width}x{K.height}, fx {K.fx:.2f}): calibrate at the published "
                   "resolution or set the camera to the calibrated one")
            self.errors.append(why)
            log.warning("%s", why)

    def discard(self, stamp_s: float) -> bool:
        """Drop the pending pair if it is the one stamped ``stamp_s`` (True), so that the run loop never takes it;
        a copy of it that comes later (a lockstep simulator sends a frame again) is stale, as a taken one's."""
        with self._lock:
            if self._pair is not None and abs(self._pair[0] - stamp_s) < 1e-9:
                self._pair = None
                if self._last_taken_s is None or stamp_s > self._last_taken_s:
                    self._last_taken_s = stamp_s
                return True
            return False

    def wait_for_pair(self, timeout_s: float) -> bool:
        """Block until a pair not yet taken is there (True) or ``timeout_s`` wall seconds passed (False)."""
        with self._lock:
            return self._lock.wait_for(lambda: self._pair is not None or self._closed, timeout=timeout_s) \
                and self._pair is not None

    # --- the FrameSource protocol (run loop thread) ---------------------------------------------------------
    @property
    def finished(self) -> bool:
        """Topics never finish: a camera that stops publishing is :attr:`lost_reason`; the node decides the end."""
        return False

    def next_nav(self) -> NavFrame | None:
        """The newest colour/depth (or left/right) pair not yet taken, as a NavFrame (None when there is none)."""
        with self._lock:
            pair, self._pair = self._pair, None
            if pair is not None:
                self._last_taken_s = pair[0]
        if pair is None:
            if self._waiting is None:
                self._waiting = (time.monotonic(), self.clock())
            self.last_reason = self.lost_reason or "no new navigation frame"
            return None
        self._waiting = None
        t, rgb_msg, depth_msg = pair
        got = self._frame_arrays(rgb_msg, depth_msg)
        if got is None:
            self._skips += 1
            self._skip_reason = self.last_reason or "unusable pair"
            if self._skips == SKIPS_LOST:
                log.warning("navigation camera: %d pairs in a row could not be used: %s", self._skips,
                            self._skip_reason)
            if self.on_skipped is not None:
                self.on_skipped(t, self._skip_reason)
            return None
        self._skips = 0
        rgb, depth = got
        self.stats.taken += 1
        seq = self._seq
        self._seq += 1
        self.last_reason = None
        return NavFrame(rgb=rgb, depth_m=depth, stamp_s=t, seq=seq)

    def _frame_arrays(self, rgb_msg, depth_msg):
        """(rgb, depth in metres) of a taken pair, or None (``last_reason`` says why)."""
        if self.nav_input == "stereo":
            return self._stereo_frame(rgb_msg, depth_msg)
        a, b = rgb_msg.header.frame_id, depth_msg.header.frame_id
        if a and b and a != b and not self._frames_warned:
            self._frames_warned = True  # said once: a driver may name a registered depth's frame its own way
            log.warning("navigation camera: depth in frame '%s', colour in '%s': the node takes depth as registered "
                        "to the colour image; subscribe to the depth aligned to colour (RealSense: "
                        "aligned_depth_to_color) if it is not", b, a)
        try:
            rgb = convert.image_array(rgb_msg)
            depth = convert.depth_m(convert.image_array(depth_msg), depth_msg.encoding)
        except InputError as e:
            return self._bad(str(e))
        K = self.K_nav
        if rgb.shape[:2] != (K.height, K.width) or depth.shape != rgb.shape[:2]:
            return self._bad(f"navigation colour {rgb.shape[1]}x{rgb.shape[0]} / depth {depth.shape[1]}x"
                             f"{depth.shape[0]} but the calibration's K_nav is {K.width}x{K.height}: publish "
                             "depth registered to the colour image at the calibrated size")
        return rgb, depth

    def _bad(self, why: str) -> None:
        """Count a frame that could not be used; ``last_reason`` and ``errors`` say why (callers return this)."""
        self.stats.bad_messages += 1
        self.errors.append(why)
        self.last_reason = why

    def _stereo_frame(self, left_msg, right_msg):
        """(left rgb, depth of the left image) of a rectified pair, or None (``last_reason`` says why)."""
        if self.stereo is None:
            with self._lock:
                left, right = self._stereo_info["left"], self._stereo_info["right"]
            if left is None or right is None:
                self.last_reason = "stereo: waiting for the camera_info of both eyes"
                return None
            from microinspect.perception.stereo import StereoDepth

            try:
                calib = convert.stereo_calibration_of(left, right)
            except InputError as e:
                # Try again with the next camera_infos (a driver may publish a wrong one while it starts).
                with self._lock:
                    self._stereo_info = {"left": None, "right": None}
                return self._bad(str(e))
            K, Kl = self.K_nav, calib.K_left
            if (Kl.width, Kl.height) != (K.width, K.height) or max(
                    abs(Kl.fx - K.fx), abs(Kl.fy - K.fy), abs(Kl.cx - K.cx), abs(Kl.cy - K.cy)) > 0.5:
                with self._lock:
                    self._stereo_info = {"left": None, "right": None}
                return self._bad(f"stereo: the left camera_info's P ({Kl.width}x{Kl.height}, fx {Kl.fx:.2f}) is not "
                                 f"the calibration's K_nav ({K.width}x{K.height}, fx {K.fx:.2f}): calibrate with "
                                 "the rectified left image, whose intrinsics are its P")
            self.stereo = StereoDepth(calib, min_depth_m=self.depth_range_m[0], max_depth_m=self.depth_range_m[1])
        try:
            left = convert.image_array(left_msg)
            right = convert.image_array(right_msg)
        except InputError as e:
            return self._bad(str(e))
        K = self.K_nav
        if left.shape[:2] != (K.height, K.width) or right.shape != left.shape:
            return self._bad(f"stereo left {left.shape[1]}x{left.shape[0]} / right {right.shape[1]}x"
                             f"{right.shape[0]} but the calibration's K_nav is {K.width}x{K.height}: calibrate with "
                             "the rectified left image (its camera_info's P) at the published resolution")
        fn = self.roi_holder["fn"]
        roi = fn() if fn is not None else None
        return left, self.stereo.compute(left, right, roi=roi)

    def capture_inspection(self) -> InspectionFrame | None:
        """The newest inspection frame exposed at or after this call (node clock), waiting up to
        ``capture_timeout_s`` wall seconds; None (``last_reason`` says why) when none came."""
        t_call = self.clock()
        if self.on_capture_request is not None:
            self.on_capture_request(t_call)
        deadline = time.monotonic() + self.capture_timeout_s
        with self._lock:
            while self._ins is None or self._ins[0] < t_call - 1e-9:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed:
                    self.last_reason = (f"inspection camera: no frame exposed after t={t_call:.3f} s within "
                                        f"{self.capture_timeout_s:g} s")
                    return None
                self._lock.wait(min(remaining, 0.05))
            t, msg, compressed = self._ins
        try:
            rgb = convert.compressed_array(msg) if compressed else convert.image_array(msg)
        except InputError as e:
            self.stats.bad_messages += 1
            self.last_reason = str(e)
            return None
        self.last_reason = None
        self.last_exposure_s = t
        return InspectionFrame(rgb=rgb, stamp_s=t, seq=self.stats.ins_frames)

    @property
    def lost_reason(self) -> str | None:
        """Why no navigation frame can be had, or None: no pair for ``stale_after_s`` once pairs have come (and
        why, where it can be told: images of one stream only, stamps too far apart, stamps on another clock), pairs
        that could not be used (``SKIPS_LOST`` in a row), a clock that started again, a clock standing still;
        images that have never paired in ``NEVER_PAIRED_S`` of wall time. Nothing yet is not a lost camera."""
        what = "left/right" if self.nav_input == "stereo" else "colour/depth"
        if self._skips >= SKIPS_LOST:
            return f"navigation camera: the last {self._skips} {what} pairs could not be used: {self._skip_reason}"
        last = self._last_pair_s
        if last is None:
            since = self._image_wall
            if since is not None and time.monotonic() - since > NEVER_PAIRED_S:
                return f"navigation camera: {self._why_unpaired()}"
            return None
        back = self._stamps_back
        if back is not None:
            return (f"navigation camera: {what} pairs stamped {back[0]:.3f} s, {back[1] - back[0]:.1f} s before the "
                    "last one taken: their clock started again (a restarted simulator, a bag played again); "
                    "restart the node")
        now = self.clock()
        gap = now - last
        made = self._pair_wall
        ahead = -gap > STAMPS_OFF_S and made is not None and time.monotonic() - made < self.stale_after_s
        if not ahead:
            self._ahead_since = None
        elif self._ahead_since is None:  # a frame may come before the first /clock: said once it lasts
            self._ahead_since = time.monotonic()
        if ahead and time.monotonic() - self._ahead_since >= self.stale_after_s:
            hint = ("use_sim_time without /clock? play the bag with --clock, or set use_sim_time false" if now == 0.0
                    else "synchronise the camera's clock with the computer's")
            return (f"navigation camera: {what} pairs arrive stamped {-gap:.1f} s ahead of the node's clock "
                    f"({now:.3f} s): {hint}")
        if gap > self.stale_after_s:
            if gap > STAMPS_OFF_S and made is not None and time.monotonic() - made < self.stale_after_s:
                return (f"navigation camera: {what} pairs arrive stamped {gap:.1f} s behind the node's clock: play a "
                        "bag with --clock and use_sim_time:=true, or synchronise the camera's clock with the "
                        "computer's")
            if self._image_wall is not None and time.monotonic() - max(self._seen.values()) < self.stale_after_s:
                # images still come, and have made no pair since the last one
                return f"navigation camera: no {what} pair for {gap:.1f} s: {self._why_unpaired()}"
            return f"navigation camera: no {what} pair for {gap:.1f} s"
        waiting = self._waiting
        if waiting is not None and now != waiting[1]:  # the clock moved: a stall would count from here
            self._waiting = waiting = (time.monotonic(), now)
        if self.clock_stall_s is not None and waiting is not None:
            wall = time.monotonic() - waiting[0]
            if wall > self.clock_stall_s:
                return (f"navigation camera: no {what} pair and /clock standing at {now:.3f} s for {wall:.0f} s "
                        "of wall time (use_sim_time: has the simulator or bag player stopped?)")
        return None

    def _why_unpaired(self) -> str:
        """Why the images that come make no pair: one stream only, or stamps further apart than the skew allowed."""
        a, b = self._streams
        now = time.monotonic()
        never = [x for x in (a, b) if x not in self._seen]
        quiet = never or [x for x in (a, b) if now - self._seen[x] > self.stale_after_s]
        if len(quiet) == 1:
            have = b if quiet == [a] else a
            since = "" if never else f" for {now - self._seen[quiet[0]]:.1f} s of wall time"
            return f"{have} images arrive but no {quiet[0]} image{since} (is its topic right, is it published?)"
        skew = self._skew_s
        apart = "" if skew is None else f" (stamps {1000 * skew:.1f} ms apart)"
        return (f"{a} and {b} images arrive but none pair{apart}, max_sync_skew_s {1000 * self.max_sync_skew_s:g} "
                "ms: raise max_sync_skew_s or synchronise the two streams")

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify_all()
