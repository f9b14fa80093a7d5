"""Surface trackers (registry kind ``tracker``): follow the surface box between partitionings.

The tracker is initialised with the surface bounding box at each partitioning (paper, Sec. "pipeline"); every
navigation frame its :class:`~microinspect.interfaces.TrackResult` gives the offset ``(du, dv)`` of the
box centre from the box at initialisation, which moves every window centre, and ``scale``, which scales the
windows' offsets from the box centre; ``flow`` also reports ``rotation_rad`` (in-plane rotation), so that a window
at ``w0`` at initialisation (box centre ``c0``) is at ``c0 + (du, dv) + scale R(rotation_rad) (w0 - c0)``.

Backends:

* ``medianflow`` (:class:`MedianFlowTracker`): OpenCV contrib's Median Flow (``cv2.legacy``), the
  paper's tracker. It estimates translation and scale.
* ``kcf`` (:class:`KcfTracker`): kernelized correlation filter; fixed-scale, so ``scale`` is always 1.
* ``csrt`` (:class:`CsrtTracker`): discriminative correlation filter with channel and spatial reliability;
  estimates scale.
* ``flow`` (default, :class:`FlowTracker`): sparse Lucas-Kanade optical flow with a forward-backward check and a RANSAC
  similarity (``cv2.estimateAffinePartial2D``) for translation, scale and rotation.

``scale`` is the geometric mean of the per-axis size ratios, ``sqrt(w h / (w0 h0))``: for a tracker that scales
its box uniformly it is that factor, and for one that does not it is the factor that preserves the area.

Lost track: every backend shares the same checks, each with a reason in ``TrackResult.reason``:

* the backend's update fails (or OpenCV raises on a degenerate frame);
* the box leaves the image (less than ``min_visible_frac`` of its area inside);
* an implausible jump: the centre moves more than ``max_jump_frac`` of the box width (or height) in one frame;
* an implausible scale change: more than ``max_scale_step`` in one frame, or a total scale outside
  ``[min_scale, max_scale]``;
* the content of the box changes at once (the surface disappeared, or a blank frame): the normalised
  cross-correlation of the box content with that of the previous frame, both shrunk to 32x32 grey, falls below
  ``min_ncc`` (None disables), or its contrast collapses below ``min_texture`` grey levels (rms) from at least
  three times that. A box that was already that plain (a uniform sticky trap seen from afar) is not judged: its NCC
  would be noise. Shrinking makes the check blind to sub-pixel motion and cheap (~0.05 ms).

``init`` may be given the surface's segmentation mask: ``flow`` then takes features on the surface only (on a plain
board the grown box would otherwise reach the background, whose features move differently by parallax). Beside
the trackers, :func:`surface_anchor` and :func:`anchor_similarity` measure a compact surface's outline, an
absolute check of the tracked similarity that the sweep executor uses against drift.

Once lost, a tracker stays lost (``update`` keeps returning ``ok=False``) until the next ``init``: OpenCV's
trackers are in an undefined state after a failure. Bad input (not an image, a box outside the image at init)
raises :class:`~microinspect.errors.InputError`; a blank or featureless frame is a lost track, never an exception.

Cost: the pipeline step budget is 3 ms at 640x480 for tracking + depth + kinematics + command. Median Flow and
``flow`` take about 1.5 ms at full resolution with a 300x200 box on this machine, KCF ~25 ms and CSRT ~80 ms
(docs/perception.md has the table; ``microinspect bench pipeline`` measures the whole step). ``downscale`` (0 < f <= 1) tracks on the image resized by ``f`` (INTER_AREA) and maps
the box back to full resolution: cost drops roughly with f^2, precision with f.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import cv2
import numpy as np

from microinspect.errors import ConfigError, InputError
from microinspect.interfaces import TrackResult
from microinspect.interfaces.registry import register

_NCC_SIZE = 32


def _param(who: str, key: str, v, what: str, ok=lambda v: True, *, integer: bool = False) -> float | int:
    """``v`` as a float (an int with ``integer``) when it is a finite number (not a bool), integral with
    ``integer``, for which ``ok`` holds; else a ConfigError ``"<who> tracker <key>: expected <what>, got <v>"``."""
    good = (isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_) and math.isfinite(v)
            and (not integer or float(v).is_integer()))
    if not (good and ok(v)):
        raise ConfigError(f"{who} tracker {key}: expected {what}, got {v!r}")
    return int(v) if integer else float(v)


def _similarity(a: np.ndarray, b: np.ndarray) -> tuple[complex, complex, np.ndarray]:
    """Least-squares similarity b ~ k a + t between point sets (N, 2), on complex coordinates u + i v.

    Returns k (scale and rotation), t (translation) and each point's residual (N,), pixels.
    """
    za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
    ma, mb = za.mean(), zb.mean()
    da, db = za - ma, zb - mb
    den = float(np.sum(np.abs(da) ** 2))
    k = complex(np.sum(np.conj(da) * db) / den) if den > 1e-12 else 1.0 + 0.0j
    t = complex(mb - k * ma)
    return k, t, np.abs(k * za + t - zb)


def _check_rgb(rgb) -> np.ndarray:
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (1, 3))) or a.size == 0:
        raise InputError(f"tracker: expected an (H, W, 3) RGB or (H, W) grey uint8 image, got shape {a.shape} "
                         f"dtype {a.dtype}")
    return a[..., 0] if a.ndim == 3 and a.shape[2] == 1 else a


def _gray(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def _visible_fraction(box, shape) -> float:
    x, y, w, h = box
    H, W = shape[:2]
    iw = max(0.0, min(x + w, W) - max(x, 0.0))
    ih = max(0.0, min(y + h, H) - max(y, 0.0))
    return (iw * ih) / (w * h) if w > 0 and h > 0 else 0.0


def _thumb(gray: np.ndarray, box) -> tuple[np.ndarray, float] | None:
    """The box content shrunk to 32x32 float32, zero-mean unit-norm, and its standard deviation (grey levels);
    None when the box lies outside the image."""
    H, W = gray.shape
    x, y, w, h = box
    x0, y0 = int(max(0, math.floor(x))), int(max(0, math.floor(y)))
    x1, y1 = int(min(W, math.ceil(x + w))), int(min(H, math.ceil(y + h)))
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    t = cv2.resize(gray[y0:y1, x0:x1], (_NCC_SIZE, _NCC_SIZE), interpolation=cv2.INTER_AREA).astype(np.float32)
    t -= t.mean()
    n = float(np.linalg.norm(t))
    return t / max(n, 1e-6), n / _NCC_SIZE


class _BoxTracker:
    """Shared validation, lost-track checks and resolution mapping; subclasses wrap one tracking method."""

    #: what the backend wants: "gray" or "bgr"
    _input = "gray"
    name = "tracker"

    def __init__(self, *, max_jump_frac: float = 0.25, max_scale_step: float = 0.15, min_scale: float = 0.25,
                 max_scale: float = 4.0, min_visible_frac: float = 0.5, min_ncc: float | None = 0.3,
                 min_texture: float = 3.0, downscale: float = 1.0):
        who = self.name
        positive = "a positive number"
        self.max_jump_frac = _param(who, "max_jump_frac", max_jump_frac, positive + " (a fraction of the box size)",
                                    lambda v: v > 0)
        self.max_scale_step = _param(who, "max_scale_step", max_scale_step, positive + " (e.g. 0.15: 15 % a frame)",
                                     lambda v: v > 0)
        self.min_scale = _param(who, "min_scale", min_scale, "a number in (0, 1)", lambda v: 0 < v < 1)
        self.max_scale = _param(who, "max_scale", max_scale, "a number above 1", lambda v: v > 1)
        self.downscale = _param(who, "downscale", downscale, "0 < f <= 1 (1: full resolution)",
                                lambda v: 0 < v <= 1)
        self.min_visible_frac = _param(who, "min_visible_frac", min_visible_frac, "a fraction 0..1",
                                       lambda v: 0 <= v <= 1)
        self.min_ncc = None if min_ncc is None else _param(
            who, "min_ncc", min_ncc, "a correlation -1..1, or null to disable the check", lambda v: -1 <= v <= 1)
        self.min_texture = _param(who, "min_texture", min_texture, "a number >= 0 (grey levels)", lambda v: v >= 0)
        self._box0: tuple[float, float, float, float] | None = None
        self._box: tuple[float, float, float, float] | None = None
        self._thumb: np.ndarray | None = None
        self._lost: str | None = None
        self._mask0: np.ndarray | None = None  # the surface at init (working resolution), or None

    # --- backend hooks (boxes in the tracker's working resolution) -------------------------------------------
    def _init_backend(self, img: np.ndarray, box) -> None:
        raise NotImplementedError

    def _update_backend(self, img: np.ndarray) -> tuple[bool, tuple[float, float, float, float], str | None]:
        raise NotImplementedError

    # --- public --------------------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._box0 is not None

    @property
    def lost_reason(self) -> str | None:
        return self._lost

    def _prepare(self, rgb) -> tuple[np.ndarray, np.ndarray]:
        """(full-resolution grey, backend image at working resolution)."""
        a = _check_rgb(rgb)
        gray = _gray(a)
        if self._input == "gray":
            img = gray
        else:
            img = cv2.cvtColor(a, cv2.COLOR_GRAY2BGR) if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
        if self.downscale != 1.0:
            H, W = img.shape[:2]
            size = (max(8, round(W * self.downscale)), max(8, round(H * self.downscale)))
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        return gray, img

    def _work_scale(self, img, gray) -> tuple[float, float]:
        return img.shape[1] / gray.shape[1], img.shape[0] / gray.shape[0]

    def init(self, rgb: np.ndarray, bbox_xywh: tuple[float, float, float, float], mask=None) -> None:
        """Start tracking the box (x, y, w, h) (pixels, top-left corner and size) in ``rgb`` (H, W, 3) uint8.

        ``mask`` (H, W) bool, optional: the surface's pixels in this frame (the segmentation the box came from).
        Backends that pick features (``flow``) then take them on the surface only: features on the background
        beside or behind it move differently by parallax and pull the track off the surface.
        """
        gray, img = self._prepare(rgb)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != gray.shape:
                raise InputError(f"{self.name} tracker init: expected a mask of shape {gray.shape} like the image, "
                                 f"got {mask.shape}")
        try:
            x, y, w, h = (float(v) for v in bbox_xywh)
        except (TypeError, ValueError):
            raise InputError(f"{self.name} tracker init: expected bbox (x, y, w, h), got {bbox_xywh!r}") from None
        if not all(math.isfinite(v) for v in (x, y, w, h)) or w < 2 or h < 2:
            raise InputError(f"{self.name} tracker init: expected a finite box at least 2x2 px, got {bbox_xywh!r}")
        if _visible_fraction((x, y, w, h), gray.shape) < 0.5:
            raise InputError(f"{self.name} tracker init: box {bbox_xywh!r} lies mostly outside the "
                             f"{gray.shape[1]}x{gray.shape[0]} image")
        sx, sy = self._work_scale(img, gray)
        self._box0 = self._box = (x, y, w, h)
        self._thumb = _thumb(gray, self._box)
        self._lost = None
        self._mask0 = None
        if mask is not None and mask.any():
            if (sx, sy) != (1.0, 1.0):
                mask = cv2.resize(mask.astype(np.uint8), (img.shape[1], img.shape[0]),
                                  interpolation=cv2.INTER_NEAREST).astype(bool)
            self._mask0 = mask
        try:
            self._init_backend(img, (x * sx, y * sy, w * sx, h * sy))
        except cv2.error as e:
            self._lost = f"{self.name} init failed in OpenCV: {str(e).strip().splitlines()[-1]}"

    def _result(self, ok: bool, box, reason: str | None = None) -> TrackResult:
        x0, y0, w0, h0 = self._box0
        x, y, w, h = box
        du = (x + w / 2.0) - (x0 + w0 / 2.0)
        dv = (y + h / 2.0) - (y0 + h0 / 2.0)
        scale = math.sqrt(max(w, 0.0) * max(h, 0.0) / (w0 * h0))
        return TrackResult(ok=ok, bbox=tuple(float(v) for v in box), du=float(du), dv=float(dv), scale=float(scale),
                           reason=reason, rotation_rad=float(self._rotation_rad()))

    def _rotation_rad(self) -> float:
        """In-plane rotation since init; backends that estimate it override this."""
        return 0.0

    def _fail(self, reason: str) -> TrackResult:
        self._lost = reason
        return self._result(False, self._box, reason)

    def update(self, rgb: np.ndarray) -> TrackResult:
        """Track into the next frame ``rgb`` (H, W, 3) uint8 RGB (or (H, W) grey)."""
        if self._box0 is None:
            return TrackResult(ok=False, bbox=(0.0, 0.0, 0.0, 0.0), reason=f"{self.name} tracker not initialised")
        gray, img = self._prepare(rgb)
        if self._lost is not None:
            return self._result(False, self._box, f"lost earlier: {self._lost}")
        try:
            ok, box_w, why = self._update_backend(img)
        except cv2.error as e:
            return self._fail(f"{self.name} update raised in OpenCV: {str(e).strip().splitlines()[-1]}")
        if not ok:
            return self._fail(why or f"{self.name} update failed")
        sx, sy = self._work_scale(img, gray)
        box = (box_w[0] / sx, box_w[1] / sy, box_w[2] / sx, box_w[3] / sy)
        reason = self._implausible(box, gray)
        if reason is not None:
            return self._fail(reason)
        self._box = box
        return self._result(True, box)

    def _implausible(self, box, gray) -> str | None:
        x, y, w, h = box
        if not all(math.isfinite(v) for v in box) or w <= 0 or h <= 0:
            return f"degenerate box {box}"
        px, py, pw, ph = self._box
        dx, dy = (x + w / 2) - (px + pw / 2), (y + h / 2) - (py + ph / 2)
        if abs(dx) > self.max_jump_frac * pw or abs(dy) > self.max_jump_frac * ph:
            return (f"implausible jump of ({dx:.1f}, {dy:.1f}) px in one frame (limit {self.max_jump_frac:g} of the "
                    f"{pw:.0f}x{ph:.0f} box)")
        step = math.sqrt(w * h / (pw * ph))
        if not 1.0 / (1.0 + self.max_scale_step) <= step <= 1.0 + self.max_scale_step:
            return f"implausible scale change x{step:.3f} in one frame (limit {self.max_scale_step:g})"
        total = math.sqrt(w * h / (self._box0[2] * self._box0[3]))
        if not self.min_scale <= total <= self.max_scale:
            return f"scale x{total:.3f} since init outside [{self.min_scale:g}, {self.max_scale:g}]"
        vis = _visible_fraction(box, gray.shape)
        if vis < self.min_visible_frac:
            return f"box left the image ({vis:.0%} inside, limit {self.min_visible_frac:.0%})"
        if self.min_ncc is not None:
            cur, prev = _thumb(gray, box), self._thumb
            if cur is None:
                return "box left the image"
            if prev is not None:
                (t, std), (t0, std0) = cur, prev
                if std < self.min_texture:
                    # nothing to correlate: fine if the box was as plain before (a plain surface), lost if its
                    # texture vanished at once (a blank frame, the surface gone)
                    if std0 >= 3.0 * self.min_texture:
                        return (f"box content became uniform at once (contrast {std:.1f} grey levels, was "
                                f"{std0:.1f}): blank frame or surface gone")
                elif std0 >= self.min_texture:
                    ncc = float(np.dot(t.ravel(), t0.ravel()))
                    if ncc < self.min_ncc:
                        return (f"box content changed at once (NCC {ncc:.2f} with the previous frame, limit "
                                f"{self.min_ncc:g})")
            self._thumb = cur
        return None


# --- OpenCV trackers ----------------------------------------------------------------------------------------------

class _OpenCvTracker(_BoxTracker):
    _factory = None

    def _create(self):
        return type(self)._factory()

    def _init_backend(self, img, box):
        self._cv = self._create()
        self._cv.init(img, tuple(float(v) for v in box))

    def _update_backend(self, img):
        ok, box = self._cv.update(img)
        if not ok:
            return False, self._box, f"{self.name} update reported failure"
        return True, tuple(float(v) for v in box), None


def _legacy(name: str):
    def make():
        try:
            return getattr(cv2.legacy, name)()
        except AttributeError:
            raise ConfigError(
                f"OpenCV has no cv2.legacy.{name}: the contrib build is missing (was opencv-python installed over "
                "it, e.g. by ultralytics?). Fix: pip uninstall -y opencv-python && pip install --force-reinstall "
                "--no-deps opencv-contrib-python-headless") from None
    return make


@register("tracker", "medianflow")
class MedianFlowTracker(_OpenCvTracker):
    """OpenCV contrib's Median Flow (``cv2.legacy.TrackerMedianFlow_create``), the paper's tracker.

    Median Flow tracks a grid of points with forward-backward-checked Lucas-Kanade flow and moves and scales the
    box by their median displacement and median pairwise distance ratio; it reports failure itself when the
    median displacements disagree. Keyword arguments: the shared lost-track checks (module docstring).
    """

    name = "medianflow"
    _input = "gray"
    _factory = staticmethod(_legacy("TrackerMedianFlow_create"))


@register("tracker", "kcf")
class KcfTracker(_OpenCvTracker):
    """Kernelized correlation filter (``cv2.legacy.TrackerKCF_create``). Fixed-scale: ``scale`` stays 1."""

    name = "kcf"
    _input = "bgr"
    _factory = staticmethod(_legacy("TrackerKCF_create"))


@register("tracker", "csrt")
class CsrtTracker(_OpenCvTracker):
    """CSRT (``cv2.legacy.TrackerCSRT_create``): correlation filter with scale estimation; slow (~80 ms here for a
    300x200 px box)."""

    name = "csrt"
    _input = "bgr"
    _factory = staticmethod(_legacy("TrackerCSRT_create"))


# --- sparse optical flow ------------------------------------------------------------------------------------------

@register("tracker", "flow")
class FlowTracker(_BoxTracker):
    """Sparse optical flow with a RANSAC similarity: translation, scale and in-plane rotation of the surface.

    Features (``cv2.goodFeaturesToTrack``) inside the box are tracked frame to frame with pyramidal Lucas-Kanade
    (``cv2.calcOpticalFlowPyrLK``), forward and backward; points whose backward track misses their start by more
    than ``fb_max_px`` are dropped. A frame-to-frame similarity fitted with RANSAC (``cv2.estimateAffinePartial2D``)
    rejects points that move unlike the surface; the surface's similarity (rotation, uniform scale, translation)
    since initialisation is then fitted by least squares from each surviving point's position in the first frame
    to its position now (points that drifted from it are dropped and the fit repeated), so per-frame estimation
    noise does not accumulate as it would by chaining frame-to-frame fits. It moves the box centre and scales its
    size; the box stays axis-aligned and the rotation is reported as ``TrackResult.rotation_rad`` (a rolling drone
    turns the surface in the image by a few degrees, which moves the windows at the ends of a long box by several
    pixels). Features are topped up inside the new box when fewer than ``reseed_below`` remain (their first-frame
    positions through the current similarity); the track is lost when fewer than ``min_inliers`` points support
    the similarity.

    Args:
        max_corners, quality_level, min_distance_px: feature seeding (goodFeaturesToTrack).
        seed_margin_px: when the box holds too few features, they are seeded in the box grown by this margin (a
            plain surface, e.g. a sticky trap seen from afar, has its only corners on the box's corners).
        mask_margin_px: with a surface mask at init, features are taken only where the mask grown by this many
            pixels lies (mapped back to the initial frame through the current similarity, for top-ups too).
        win_px, max_level: Lucas-Kanade window size and pyramid levels.
        fb_max_px: forward-backward error limit, pixels (working resolution).
        ransac_px: RANSAC inlier threshold, pixels.
        min_inliers: fewer inliers than this is a lost track.
        reseed_below: re-seed when fewer tracked points than this remain.
        **checks: the shared lost-track checks and ``downscale`` (module docstring).
    """

    name = "flow"
    _input = "gray"

    def __init__(self, max_corners: int = 40, quality_level: float = 0.01, min_distance_px: float = 10.0,
                 win_px: int = 15, max_level: int = 2, fb_max_px: float = 1.0, ransac_px: float = 1.5,
                 min_inliers: int = 6, reseed_below: int = 20, seed_margin_px: float = 8.0,
                 mask_margin_px: float = 1.5, **checks):
        super().__init__(**checks)
        who = self.name
        self.mask_margin_px = _param(who, "mask_margin_px", mask_margin_px, "0..20 pixels", lambda v: 0 <= v <= 20)
        self._mask_seed: np.ndarray | None = None
        self.min_inliers = _param(who, "min_inliers", min_inliers, "an integer >= 3 (a similarity needs 2 points "
                                  "plus support)", lambda v: v >= 3, integer=True)
        self.max_corners = _param(who, "max_corners", max_corners, f"an integer >= min_inliers ({self.min_inliers}; "
                                  "fewer features lose every track at once)", lambda v: v >= self.min_inliers,
                                  integer=True)
        self.quality_level = _param(who, "quality_level", quality_level, "a number in (0, 1) (a corner's least "
                                    "quality relative to the best one, e.g. 0.01)", lambda v: 0 < v < 1)
        self.min_distance_px = _param(who, "min_distance_px", min_distance_px, "a number >= 0 (pixels)",
                                      lambda v: v >= 0)
        # cv2.calcOpticalFlowPyrLK asserts winSize > 2 and maxLevel >= 0
        win_px = _param(who, "win_px", win_px, "an integer >= 3 (the Lucas-Kanade window, pixels; e.g. 15)",
                        lambda v: v >= 3, integer=True)
        self.win = (win_px, win_px)
        self.max_level = _param(who, "max_level", max_level, "an integer >= 0 (pyramid levels above the image; "
                                "0: none)", lambda v: v >= 0, integer=True)
        self.fb_max_px = _param(who, "fb_max_px", fb_max_px, "a positive number (pixels)", lambda v: v > 0)
        self.ransac_px = _param(who, "ransac_px", ransac_px, "a positive number (pixels)", lambda v: v > 0)
        self.reseed_below = _param(who, "reseed_below", reseed_below, "an integer >= 0 (0: never top up)",
                                   lambda v: v >= 0, integer=True)
        self.seed_margin_px = _param(who, "seed_margin_px", seed_margin_px, "a number >= 0 (pixels)",
                                     lambda v: v >= 0)
        # the similarity since init: defined before any init, so that a failed one is a lost track, not a crash
        self._k, self._t, self._angle = 1.0 + 0.0j, 0.0 + 0.0j, 0.0
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)

    def _features(self, gray, box, margin: float) -> np.ndarray:
        H, W = gray.shape
        x, y, w, h = box
        x0, y0 = int(max(0, math.floor(x - margin))), int(max(0, math.floor(y - margin)))
        x1, y1 = int(min(W, math.ceil(x + w + margin))), int(min(H, math.ceil(y + h + margin)))
        if x1 - x0 < 4 or y1 - y0 < 4:
            return np.zeros((0, 1, 2), np.float32)
        # seed on the crop: cheaper than a mask over the whole frame
        p = cv2.goodFeaturesToTrack(gray[y0:y1, x0:x1], self.max_corners, self.quality_level, self.min_distance_px,
                                    blockSize=5)
        return np.zeros((0, 1, 2), np.float32) if p is None else (p + np.float32([x0, y0])).astype(np.float32)

    def _on_surface(self, p: np.ndarray, k: complex, t: complex) -> np.ndarray:
        """Which features (N, 1, 2), mapped back to the initial frame through ``z -> k z + t``, fall on the
        surface mask given at init (grown by ``mask_margin_px``: the surface's own corners lie on its outline);
        all of them when there is no mask."""
        if self._mask_seed is None or len(p) == 0:
            return np.ones(len(p), bool)
        q = p.reshape(-1, 2).astype(np.float64)
        z = (q[:, 0] + 1j * q[:, 1] - t) / k
        H, W = self._mask_seed.shape
        iu = np.clip(np.round(z.real).astype(int), 0, W - 1)
        iv = np.clip(np.round(z.imag).astype(int), 0, H - 1)
        inside = (z.real > -0.5) & (z.real < W - 0.5) & (z.imag > -0.5) & (z.imag < H - 0.5)
        return inside & self._mask_seed[iv, iu]

    def _seed(self, gray, box, keep: np.ndarray | None = None) -> np.ndarray:
        """Features in the box, added to ``keep`` (N, 1, 2) at least ``min_distance_px`` from them. When the box
        itself has fewer than ``reseed_below``, the box grown by ``seed_margin_px`` is searched instead: a plain
        surface has its only corners on its box's corners (growing it always would add background features,
        which move differently by parallax). With a surface mask at init, only features on it are taken."""
        p = self._features(gray, box, 0.0)
        p = p[self._on_surface(p, self._k, self._t)]
        if len(p) < self.reseed_below and self.seed_margin_px > 0:
            p = self._features(gray, box, self.seed_margin_px)
            p = p[self._on_surface(p, self._k, self._t)]
        if keep is None or len(keep) == 0:
            return p
        if len(p):
            d = np.linalg.norm(p.reshape(-1, 1, 2) - keep.reshape(1, -1, 2), axis=2).min(axis=1)
            p = p[d >= self.min_distance_px]
        return np.concatenate([keep, p[: max(0, self.max_corners - len(keep))]]).astype(np.float32)

    def _init_backend(self, img, box):
        self._prev = img
        self._wbox0 = self._wbox = tuple(box)
        self._k, self._t = 1.0 + 0.0j, 0.0 + 0.0j
        self._mask_seed = None
        if self._mask0 is not None:
            m = self._mask0.astype(np.uint8)
            if self.mask_margin_px > 0:
                r = int(math.ceil(self.mask_margin_px))
                m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
            self._mask_seed = m.astype(bool)
        self._pts = self._seed(img, box)
        # each point's position in the initial frame: the similarity is fitted from these anchors to the current
        # positions, so per-frame estimation noise does not accumulate as it would by chaining frame-to-frame fits
        self._anchors = self._pts.reshape(-1, 2).astype(np.float64)
        self._k, self._t = 1.0 + 0.0j, 0.0 + 0.0j  # the similarity z -> k z + t on complex pixel coordinates
        self._angle = 0.0

    def _rotation_rad(self) -> float:
        return self._angle

    def _lk(self, a, b, p, init=None):
        flags = 0 if init is None else cv2.OPTFLOW_USE_INITIAL_FLOW
        q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None if init is None else init.copy(), winSize=self.win,
                                            maxLevel=self.max_level, criteria=self._criteria, flags=flags)
        return q, st

    def _roi(self, shape) -> tuple[int, int, int, int]:
        """The image region LK needs: the box grown by the reach of the LK pyramid."""
        H, W = shape[:2]
        x, y, w, h = self._wbox
        m = self.win[0] * 2 ** self.max_level  # beyond what the pyramid reaches LK cannot follow anyway
        return (int(max(0, math.floor(x - m))), int(max(0, math.floor(y - m))),
                int(min(W, math.ceil(x + w + m))), int(min(H, math.ceil(y + h + m))))

    def _update_backend(self, img):
        pts = self._pts
        if len(pts) < self.min_inliers:
            return False, self._box, f"flow: only {len(pts)} features in the box (featureless surface?)"
        # LK on a crop around the box: building the image pyramids dominates the cost, and a crop of both frames
        # (motion above max_jump_frac is rejected anyway) makes it proportional to the box, not the frame.
        x0, y0, x1, y1 = self._roi(img.shape)
        off = np.array([x0, y0], np.float32)
        a_img, b_img = self._prev[y0:y1, x0:x1], img[y0:y1, x0:x1]
        p1, st1 = self._lk(a_img, b_img, pts - off)
        p0b, st2 = self._lk(b_img, a_img, p1)
        p1, p0b = p1 + off, p0b + off
        fb = np.linalg.norm((p0b - pts).reshape(-1, 2), axis=1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < self.fb_max_px)
        n_good = int(good.sum())
        if n_good < self.min_inliers:
            return False, self._box, (f"flow: {n_good} of {len(pts)} points passed the forward-backward check "
                                      f"(need {self.min_inliers})")
        a, b = pts[good].reshape(-1, 2), p1[good].reshape(-1, 2)
        # frame-to-frame RANSAC rejects the points that moved unlike the surface (background, occluders)
        M, inl = cv2.estimateAffinePartial2D(a, b, method=cv2.RANSAC, ransacReprojThreshold=self.ransac_px,
                                             maxIters=200, confidence=0.99, refineIters=0)
        n_in = 0 if inl is None else int(inl.sum())
        if M is None or n_in < self.min_inliers:
            return False, self._box, f"flow: {n_in} RANSAC inliers (need {self.min_inliers})"
        keep = np.flatnonzero(good)[inl.ravel() == 1]
        cur = p1.reshape(-1, 2)[keep].astype(np.float64)
        anchors = self._anchors[keep]
        k, t, res = _similarity(anchors, cur)
        # drop points that drifted from the surface's motion since init, then refit
        ok = res <= max(2.0 * self.ransac_px, 3.0 * float(np.median(res)))
        if ok.sum() >= self.min_inliers and not ok.all():
            cur, anchors = cur[ok], anchors[ok]
            k, t, _ = _similarity(anchors, cur)
        self._k, self._t = k, t
        self._angle = float(np.angle(k))  # v points down: a positive angle turns +u towards +v (clockwise)
        s_ = float(abs(k))
        x, y, w, h = self._wbox0
        c = k * complex(x + w / 2.0, y + h / 2.0) + t
        w, h = w * s_, h * s_
        box = (float(c.real - w / 2.0), float(c.imag - h / 2.0), float(w), float(h))
        self._wbox, self._prev = box, img
        self._pts = cur.reshape(-1, 1, 2).astype(np.float32)
        self._anchors = anchors
        if len(self._pts) < self.reseed_below:
            n_old = len(self._pts)
            self._pts = self._seed(img, box, keep=self._pts)
            new = self._pts.reshape(-1, 2)[n_old:].astype(np.float64)
            z = (new[:, 0] + 1j * new[:, 1] - t) / k  # back to the initial frame
            self._anchors = np.concatenate([anchors, np.stack([z.real, z.imag], 1)])
        return True, box, None


# --- an absolute check of the tracked similarity: the surface's outline --------------------------------------------

#: Least share of a mask's pixels in its largest connected part for the mask to serve as an anchor.
ANCHOR_MIN_MAIN_PART = 0.97
#: Least fill of its minimum-area rectangle (a board is about 1; a trunk's or a car's outline much less).
ANCHOR_MIN_FILL = 0.85
#: Least ratio of the principal axes' lengths for the mask's orientation to be defined (a square has none).
ANCHOR_MIN_ELONGATION = 1.3


@dataclass(frozen=True)
class SurfaceAnchor:
    """Where a compact surface lies in one navigation image, from its segmentation mask alone.

    Attributes:
        center_uv: (2,) the mask's centroid, pixels.
        area_px: its area, pixels.
        angle_rad: the direction of its long principal axis, radians from +u towards +v, in (-pi/2, pi/2];
            NaN when the mask is too round for an orientation.
    """

    center_uv: tuple[float, float]
    area_px: float
    angle_rad: float


def surface_anchor(mask) -> tuple[SurfaceAnchor | None, str | None]:
    """The anchor of a surface mask (H, W) bool, or (None, why) when its outline cannot serve as one.

    A mask anchors the track when the whole surface is in view (it does not touch the image border), is one
    piece (``ANCHOR_MIN_MAIN_PART``) and fills its minimum-area rectangle (``ANCHOR_MIN_FILL``): a sticky trap,
    a panel or a sign, whose outline moves rigidly with the surface. Its centroid is then good to about 0.2 px
    (each straight edge is quantised to a pixel, which averages out along the outline), far better than the drift
    of features tracked on a plain board. A tree trunk cut by the image border or a car's irregular outline is
    not an anchor: their masks change shape as the drone moves.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise InputError(f"surface_anchor: expected an (H, W) mask, got shape {m.shape}")
    H, W = m.shape
    n = int(m.sum())
    if n < 50:
        return None, f"surface of {n} px too small"
    if m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any():
        return None, "surface touches the image border"
    count, labels, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    main = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[main, cv2.CC_STAT_AREA] < ANCHOR_MIN_MAIN_PART * n:
        return None, "surface in several pieces"
    part = (labels == main).astype(np.uint8)
    contours, _ = cv2.findContours(part, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    (_, _), (rw, rh), _ = cv2.minAreaRect(max(contours, key=len))
    fill = stats[main, cv2.CC_STAT_AREA] / max(rw * rh, 1.0)
    if fill < ANCHOR_MIN_FILL:
        return None, f"surface outline not compact (fills {fill:.0%} of its rectangle)"
    mo = cv2.moments(part, binaryImage=True)
    cu, cv_ = mo["m10"] / mo["m00"], mo["m01"] / mo["m00"]
    mu20, mu02, mu11 = mo["mu20"] / mo["m00"], mo["mu02"] / mo["m00"], mo["mu11"] / mo["m00"]
    common = math.sqrt(4.0 * mu11 ** 2 + (mu20 - mu02) ** 2)
    l1, l2 = (mu20 + mu02 + common) / 2.0, (mu20 + mu02 - common) / 2.0
    angle = 0.5 * math.atan2(2.0 * mu11, mu20 - mu02) if l2 > 0 and math.sqrt(l1 / l2) >= ANCHOR_MIN_ELONGATION \
        else math.nan
    return SurfaceAnchor((float(cu), float(cv_)), float(mo["m00"]), float(angle)), None


def anchor_similarity(a0: SurfaceAnchor, a1: SurfaceAnchor, rotation_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The similarity ``uv1 = A @ uv0 + b`` that takes anchor ``a0`` onto ``a1``: (A (2, 2), b (2,)).

    Scale from the areas, rotation from the principal axes (``rotation_rad``, e.g. the tracker's, where either
    mask has no orientation), translation from the centroids.
    """
    s = math.sqrt(a1.area_px / a0.area_px)
    rot = rotation_rad
    if math.isfinite(a0.angle_rad) and math.isfinite(a1.angle_rad):
        rot = (a1.angle_rad - a0.angle_rad + math.pi / 2) % math.pi - math.pi / 2  # axes have no sign
    c, si = math.cos(rot), math.sin(rot)
    A = s * np.array([[c, -si], [si, c]])
    return A, np.asarray(a1.center_uv, float) - A @ np.asarray(a0.center_uv, float)
