"""Micro detectors (registry kind ``detector``): find micro-targets in an inspection image.

Backends:

* ``blob`` (:class:`BlobDetector`): a classical small-target detector, the default for the simulated scenes,
  whose micro-targets are small objects of contrasting colour on the surface (egg clusters on bark, defects on a
  car body, 1-2 mm whiteflies: pale blobs about 4-8 px wide on a yellow trap at 1.5 m with fx 6089).
* ``yolo-onnx`` (:class:`YoloOnnxDetector`): a YOLO v8/11 detection model exported to ONNX, run with ONNX
  Runtime on the CPU (defaults conf 0.05, IoU 0.1 as the paper's implementation).

:func:`back_project` puts each detection's centre back on the surface in the navigation frame N.
Pixel coordinates: a Detection's ``bbox`` is in the core's pixel coordinates (:mod:`microinspect.geometry.camera`:
pixel (0, 0) is the *centre* of the top-left pixel), so ``Detection.center_uv`` goes straight into the kinematic
model. A box around the pixel columns 5..9 is therefore x0 = 4.5, x1 = 9.5 (OpenCV rectangles and YOLO boxes are
in edge coordinates, 0.5 px apart; the backends convert). The kinematic model works on undistorted pixels: undistort
the centres (:mod:`microinspect.perception.distortion`) first when the inspection lens has distortion.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from microinspect.errors import ConfigError, InputError
from microinspect.geometry._validate import as_values
from microinspect.geometry.kinematics import KinematicModel
from microinspect.perception import yolo
from microinspect.pipeline.protocols import Detection
from microinspect.pipeline.registry import register

POLARITIES = ("both", "bright", "dark")
#: Rec. 601 luma weights (RGB order): the sign of a target's luma difference decides bright or dark.
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def _positive(name: str, v, integer: bool = False) -> float:
    ok = isinstance(v, int | float) and np.isfinite(v) and v > 0 and (not integer or int(v) == v)
    if not ok:
        raise ConfigError(f"blob detector {name}: expected a positive {'integer' if integer else 'number'}, got {v!r}")
    return v


@register("detector", "blob")
class BlobDetector:
    """Small blobs that stand out in colour or brightness from a smooth local background.

    1. Background: a median filter ``background_px`` wide (robust to the targets themselves as long as they
       cover well under half of the window), computed on the image shrunk by ``background_scale`` for speed
       and resized back.
    2. Contrast: the colour distance ``|rgb - background|`` (Euclidean over R, G, B, grey levels), so a white
       fly on a yellow trap (mostly a blue-channel difference) stands out as well as a dark egg on pale bark.
       ``polarity`` keeps targets brighter (``bright``), darker (``dark``) or either (``both``) than the
       background, by the sign of their luma difference.
    3. Threshold: ``max(min_contrast, k_noise x median contrast)``; the median contrast of the image measures
       how much the surface texture itself differs from its background, so a rougher texture raises the bar. A
       noise-like texture reaches about 7 times its median contrast once in a megapixel, hence the default 8:
       targets must stand out more than the texture's own extremes.
    4. Connected components (8-connected) with size and shape limits: area in ``[min_area_px, max_area_px]``,
       bounding-box aspect at most ``max_aspect``, fill (area / box area) at least ``min_fill``.
    5. Score: ``peak / (peak + threshold)`` with the component's peak contrast: 0.5 at the threshold, towards 1
       for strong targets.

    All sizes are in pixels of the image passed in. For the simulation rig (fx 6089 px at 1.5 m, 1 mm = 4 px)
    the defaults take 3-20 px wide targets.

    Args:
        polarity: ``both``, ``bright`` or ``dark``.
        background_px: median window of the background estimate (full-resolution pixels).
        background_scale: resolution of the background estimate (1 = full; 0.25 is ~10x faster).
        min_contrast: the lowest contrast threshold, grey levels.
        k_noise: the threshold in multiples of the median contrast.
        min_area_px, max_area_px: component area limits.
        max_aspect: the largest bounding-box aspect ratio (long side / short side).
        min_fill: the smallest area / bounding-box area.
        max_detections: the most detections returned (strongest first).
        label: the Detection label.
    """

    def __init__(self, polarity: str = "both", background_px: int = 41, background_scale: float = 0.25,
                 min_contrast: float = 30.0, k_noise: float = 8.0, min_area_px: int = 6, max_area_px: int = 600,
                 max_aspect: float = 3.0, min_fill: float = 0.3, max_detections: int = 500, label: str = "target"):
        if polarity not in POLARITIES:
            raise ConfigError(f"blob detector polarity: expected one of {POLARITIES}, got {polarity!r}")
        _positive("background_px", background_px, integer=True)
        _positive("background_scale", background_scale)
        if background_scale > 1:
            raise ConfigError(f"blob detector background_scale: expected 0 < s <= 1, got {background_scale!r}")
        _positive("min_contrast", min_contrast)
        if not (isinstance(k_noise, int | float) and k_noise >= 0):
            raise ConfigError(f"blob detector k_noise: expected a number >= 0, got {k_noise!r}")
        _positive("min_area_px", min_area_px, integer=True)
        _positive("max_area_px", max_area_px, integer=True)
        if max_area_px < min_area_px:
            raise ConfigError(f"blob detector: max_area_px {max_area_px} < min_area_px {min_area_px}")
        _positive("max_aspect", max_aspect)
        if not 0 <= min_fill <= 1:
            raise ConfigError(f"blob detector min_fill: expected 0..1, got {min_fill!r}")
        _positive("max_detections", max_detections, integer=True)
        self.polarity = polarity
        self.background_px = int(background_px)
        self.background_scale = float(background_scale)
        self.min_contrast, self.k_noise = float(min_contrast), float(k_noise)
        self.min_area_px, self.max_area_px = int(min_area_px), int(max_area_px)
        self.max_aspect, self.min_fill = float(max_aspect), float(min_fill)
        self.max_detections = int(max_detections)
        self.label = str(label)
        #: the contrast threshold used by the last ``detect`` (grey levels), for logs and tuning
        self.last_threshold: float | None = None

    def background(self, rgb: np.ndarray) -> np.ndarray:
        """The smooth background (H, W, 3) uint8 of ``rgb`` (H, W, 3) uint8."""
        H, W = rgb.shape[:2]
        s = self.background_scale
        small = rgb if s == 1.0 else cv2.resize(rgb, (max(3, round(W * s)), max(3, round(H * s))),
                                                interpolation=cv2.INTER_AREA)
        k = max(3, int(round(self.background_px * s)) | 1)  # odd
        k = min(k, (min(small.shape[:2]) - 1) | 1 if min(small.shape[:2]) > 3 else 3)
        bg = cv2.medianBlur(small, k)
        return bg if s == 1.0 else cv2.resize(bg, (W, H), interpolation=cv2.INTER_LINEAR)

    def contrast(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(contrast (H, W) float32 grey levels, luma difference (H, W) float32, signed)."""
        d = cv2.subtract(rgb, self.background(rgb), dtype=cv2.CV_32F)
        # channel sums through cv2.transform: several times faster than numpy reductions over the last axis
        c = cv2.sqrt(cv2.transform(cv2.multiply(d, d), np.ones((1, 3), np.float32)))
        return c, cv2.transform(d, _LUMA[None])

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        rgb = yolo.check_image(rgb, "inspection image")
        c, luma = self.contrast(rgb)
        noise = float(np.median(c[::4, ::4]))  # a subsample is plenty for a median
        thr = max(self.min_contrast, self.k_noise * noise)
        self.last_threshold = thr
        m = c > thr
        if self.polarity == "bright":
            m &= luma > 0
        elif self.polarity == "dark":
            m &= luma < 0
        if not m.any():
            return []
        n, labels, stats, _ = cv2.connectedComponentsWithStats(m.view(np.uint8), connectivity=8)
        if n <= 1:
            return []
        st = stats[1:]
        x, y, w, h, area = (st[:, i] for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                               cv2.CC_STAT_HEIGHT, cv2.CC_STAT_AREA))
        aspect = np.maximum(w, h) / np.maximum(np.minimum(w, h), 1)
        fill = area / (w * h)
        ok = ((area >= self.min_area_px) & (area <= self.max_area_px) & (aspect <= self.max_aspect)
              & (fill >= self.min_fill))
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            return []
        # peak contrast per kept component from its own small box (scipy.ndimage.maximum over the labels of the
        # whole image sorts every pixel: ~100 ms at 1280x720)
        peak = np.array([c[y[i]:y[i] + h[i], x[i]:x[i] + w[i]][labels[y[i]:y[i] + h[i], x[i]:x[i] + w[i]] == i + 1]
                         .max() for i in idx], dtype=float)
        order = np.argsort(-peak, kind="stable")[: self.max_detections]
        out = []
        for j in order:
            i = idx[j]
            score = peak[j] / (peak[j] + thr)
            # component pixels x..x+w-1 span [x - 0.5, x + w - 0.5] in pixel-centre coordinates
            x0, y0, x1, y1 = (float(v) - 0.5 for v in (x[i], y[i], x[i] + w[i], y[i] + h[i]))
            out.append(Detection(bbox=(x0, y0, x1, y1),
                                 score=float(score), label=self.label))
        return out


@register("detector", "yolo-onnx")
class YoloOnnxDetector:
    """A YOLO v8/11 detection model exported to ONNX, run with ONNX Runtime (CPU); see :mod:`.yolo`.

    Letterbox to the model input, decode ``output0`` (1, 4 + nc, N), keep best-class scores above ``conf`` (and
    classes in ``classes``), class-aware NMS at ``iou``, boxes back to the image (clipped).

    Args:
        checkpoint: path of the exported ``.onnx`` detection model (required; nothing is downloaded).
        conf: confidence threshold (the paper's default 0.05).
        iou: NMS IoU threshold (the paper's default 0.1).
        classes: class indices or names to keep; None keeps all.
        imgsz: input size for a model with a dynamic input shape.
        max_det: the most detections returned.
        threads: ONNX Runtime intra-op threads (0: its default).
    """

    def __init__(self, checkpoint, conf: float = 0.05, iou: float = 0.1, classes=None, imgsz: int = 640,
                 max_det: int = 300, threads: int = 0):
        if not 0.0 <= conf < 1.0:
            raise ConfigError(f"detector conf: expected 0 <= conf < 1, got {conf!r}")
        if not 0.0 < iou <= 1.0:
            raise ConfigError(f"detector iou: expected 0 < iou <= 1, got {iou!r}")
        self.model = yolo.YoloOnnxModel(checkpoint, imgsz=imgsz, threads=threads)
        self.conf, self.iou, self.max_det = float(conf), float(iou), int(max_det)
        self.class_ids = self.model.class_ids_for(classes)

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        rgb = yolo.check_image(rgb, "inspection image")
        outs, lb = self.model.run(rgb)
        pred = outs[0]
        if np.ndim(pred) != 3:
            raise ConfigError(f"YOLO checkpoint '{self.model.path}': expected output (1, 4 + nc, N), got "
                              f"{[np.shape(o) for o in outs]}")
        # A segmentation model also works as a detector: its mask coefficients follow the class scores.
        nm = int(np.shape(outs[1])[1]) if len(outs) > 1 and np.ndim(outs[1]) == 4 else 0
        cand = yolo.decode_predictions(pred, nm=nm, conf=self.conf, iou=self.iou, classes=self.class_ids,
                                       max_det=self.max_det)
        boxes = lb.boxes_to_image(cand.boxes_in)
        out = []
        for b, s, c in zip(boxes, cand.scores, cand.class_ids, strict=True):
            if b[2] <= b[0] or b[3] <= b[1]:
                continue  # entirely in the padding
            out.append(Detection(bbox=tuple(float(v) - 0.5 for v in b), score=float(s),  # edge -> centre coords
                                 label=self.model.class_name(c)))
        return out


# --- back-projection ----------------------------------------------------------------------------------------------

def depth_along_ins_axis(model: KinematicModel, G_R_Gt, p_N) -> float:
    """The depth along I's optical axis of a point ``p_N`` (3,) of N (e.g. a window's target point), metres.

    This is the ``depth_I_m`` :func:`back_project` wants: the surface is taken as fronto-parallel to the
    inspection camera at the window's target point.
    """
    p = np.asarray(p_N, dtype=float).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InputError(f"p_N: expected a finite point of shape (3,), got {np.shape(p_N)}")
    return float(model.I_T_N(G_R_Gt).apply(p[None])[0, 2])


def back_project(detections: list[Detection], model: KinematicModel, G_R_Gt, depth_I_m) -> list[Detection]:
    """Each detection's centre back to an approximate 3D position on the surface in N.

    The centre ``uv_I`` is lifted to ``p_I = depth_I_m K_ins^-1 [u, v, 1]`` and taken through the inverse chain
    ``p_N = N_T_G G_T_I(G_R_Gt) p_I`` (:meth:`KinematicModel.I_to_G`). With the window's depth along I
    (:func:`depth_along_ins_axis` of the window's target point) this places the target on the plane through that
    point, parallel to the inspection image: across a 12 deg field of view the error is the surface's slope times
    the target's offset from the image centre.

    Args:
        detections: detections in (undistorted) inspection pixels.
        model: the kinematic model (calibration).
        G_R_Gt: (3, 3) the gimbal orientation when the inspection image was captured.
        depth_I_m: depth along I's optical axis, metres: a scalar for all, or (len(detections),).

    Returns:
        New Detection objects with ``p_N`` set (N frame, metres), in the same order.
    """
    if not isinstance(model, KinematicModel):
        raise InputError(f"back_project: expected a KinematicModel, got {type(model).__name__}")
    if len(detections) == 0:
        return []
    depth = as_values(depth_I_m, len(detections), "depth_I_m", positive=True)
    uv_I = np.array([d.center_uv for d in detections], dtype=float)
    p_I = model.K_ins.backproject(uv_I, depth)
    p_N = model.N_T_G.apply(model.I_to_G(p_I, G_R_Gt))
    return [replace(d, p_N=tuple(float(v) for v in p)) for d, p in zip(detections, p_N, strict=True)]
