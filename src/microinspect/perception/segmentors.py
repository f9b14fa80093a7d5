"""Surface segmentors (registry kind ``segmentor``): find the target surface in a navigation frame.

Backends:

* ``color`` (:class:`ColorSegmentor`): an HSV range and a depth range, the default for the simulated scenes,
  whose :class:`~microinspect.sim.scenes.base.Scene` records both (``hsv_range``, ``depth_range_m``).
* ``yolo-onnx`` (:class:`YoloOnnxSegmentor`): a YOLO v8/11 segmentation model exported to ONNX, run with ONNX
  Runtime on the CPU (no torch).
* ``ultralytics`` (:class:`UltralyticsSegmentor`): a ``.pt`` checkpoint through the ultralytics package (an
  optional extra; see its docstring for what it does to OpenCV's contrib build).

Every backend returns a :class:`~microinspect.interfaces.SurfaceMask` holding only the **largest
connected component** of the surface it found, so that a stray blob elsewhere in the image does not stretch the
mask extents and shift the partition grid (Algorithm 1 starts its grid at the mask's min x and y). Finding no
surface is a normal event: ``segment`` returns None and ``last_reason`` says why, for the caller to log.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from microinspect.errors import ConfigError, InputError, MissingDependencyError
from microinspect.interfaces import NavFrame, SurfaceMask
from microinspect.interfaces.registry import register
from microinspect.perception import yolo

#: Instance selection rules of the YOLO segmentors (see :func:`select_instance`).
SELECT_RULES = ("score_area", "center", "confidence")


def _check_frame(frame: NavFrame, need_depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
    if not isinstance(frame, NavFrame):
        raise InputError(f"segment: expected a NavFrame, got {type(frame).__name__}")
    rgb = yolo.check_image(frame.rgb, "NavFrame.rgb")
    if not need_depth:
        return rgb, None
    depth = np.asarray(frame.depth_m)
    if depth.shape != rgb.shape[:2]:
        raise InputError(f"NavFrame.depth_m: expected shape {rgb.shape[:2]} (as the RGB image), got {depth.shape}")
    return rgb, depth


def _kernel(size_px: int) -> np.ndarray | None:
    return None if size_px <= 1 else cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size_px, size_px))


def select_instance(masks: np.ndarray, scores: np.ndarray, rule: str = "score_area") -> int | None:
    """Pick one instance among candidate masks; its index, or None when every mask is empty.

    Rules (the paper's implementation always took the first candidate, whatever its score):

    * ``score_area``: the largest ``confidence x mask area``. A confident but small fragment loses to the
      confident whole surface; a large but doubtful region loses to a confident one of similar size.
    * ``center``: the instance whose mask centroid is nearest the image centre (the operator flew the drone to
      face the surface); ties go to the higher confidence.
    * ``confidence``: the highest confidence.

    Args:
        masks: (K, H, W) bool candidate masks.
        scores: (K,) confidences.
        rule: one of :data:`SELECT_RULES`.
    """
    if rule not in SELECT_RULES:
        raise ConfigError(f"instance selection rule '{rule}': expected one of {SELECT_RULES}")
    masks = np.asarray(masks, dtype=bool)
    scores = np.asarray(scores, dtype=float).reshape(-1)
    if len(masks) == 0:
        return None
    areas = masks.reshape(len(masks), -1).sum(axis=1).astype(float)
    valid = areas > 0
    if not np.any(valid):
        return None
    if rule == "score_area":
        key = np.where(valid, scores * areas, -np.inf)
        return int(np.argmax(key))
    if rule == "confidence":
        return int(np.argmax(np.where(valid, scores, -np.inf)))
    h, w = masks.shape[1:]
    ys, xs = np.arange(h, dtype=float), np.arange(w, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = (masks.sum(axis=1) @ xs) / areas
        cy = (masks.sum(axis=2) @ ys) / areas
    dist = np.hypot(cx - (w - 1) / 2.0, cy - (h - 1) / 2.0)
    dist = np.where(valid, dist, np.inf)
    # lexicographic: nearest first, then the most confident (round so that equal distances tie)
    order = np.lexsort((-scores, np.round(dist, 6)))
    return int(order[0])


def fill_small_holes(mask: np.ndarray, max_fraction: float) -> np.ndarray:
    """``mask`` (H, W) bool with every hole (a 4-connected region of False enclosed by the mask, not touching the
    image border) of at most ``max_fraction`` of the mask's area filled: a printed label, an insect or a glare
    spot on a trap; a hole larger than that (a car's window) stays. ``max_fraction`` 0 returns the mask as is."""
    m = np.asarray(mask, dtype=bool)
    if max_fraction <= 0 or not m.any():
        return m
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~m).view(np.uint8), connectivity=4)
    if n <= 1:
        return m
    h, w = m.shape
    x, y, bw, bh = (stats[1:, i] for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                           cv2.CC_STAT_HEIGHT))
    inner = (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h)
    small = stats[1:, cv2.CC_STAT_AREA] <= max_fraction * m.sum()
    fill = np.zeros(n, dtype=bool)
    fill[1:] = inner & small
    return m | fill[labels]


def _check_fill_holes(v, who: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        f = float("nan")
    if not (math.isfinite(f) and 0.0 <= f <= 1.0) or isinstance(v, bool):
        raise ConfigError(f"{who} fill_holes={v!r}: expected the largest hole to fill, as a fraction of the "
                          "surface's area, between 0 (fill none) and 1")
    return f


def _surface_from_mask(mask: np.ndarray, min_area_px: int, score: float | None, label: str,
                       fill_holes: float = 0.0) -> tuple[SurfaceMask | None, str | None]:
    """The largest component of ``mask`` as a SurfaceMask (score = its share of the mask when ``score`` is None),
    its holes up to ``fill_holes`` of its area filled (:func:`fill_small_holes`)."""
    comp, area, total = yolo.largest_component(mask)
    if area == 0:
        return None, "mask is empty"
    if area < min_area_px:
        return None, f"largest component has {area} px, below min_area_px={min_area_px}"
    if fill_holes > 0:
        comp = fill_small_holes(comp, fill_holes)
    bbox = yolo.mask_bbox(comp)
    s = area / total if score is None else float(score)
    return SurfaceMask(mask=comp, bbox=bbox, score=float(np.clip(s, 0.0, 1.0)), label=label), None


# --- colour and depth ---------------------------------------------------------------------------------------------

def _hsv_triplet(v, name: str) -> tuple[int, int, int]:
    try:
        h, s, val = (round(float(x)) for x in v)
    except (TypeError, ValueError):
        raise ConfigError(f"color segmentor {name}: expected (h, s, v), got {v!r}") from None
    if not (0 <= h <= 179 and 0 <= s <= 255 and 0 <= val <= 255):
        raise ConfigError(f"color segmentor {name}: expected H in 0..179 and S, V in 0..255 (OpenCV units), got {v!r}")
    return h, s, val


@register("segmentor", "color")
class ColorSegmentor:
    """HSV range AND depth range, morphological clean-up, largest connected component.

    A pixel is surface when its hue, saturation and value lie in ``hsv_range`` (OpenCV units: H 0-179, S and V
    0-255) and its navigation depth lies in ``depth_range_m``. A hue range whose low end is above its high end
    wraps through H = 0 (e.g. red: ``((170, 80, 50), (10, 255, 255))`` means H >= 170 or H <= 10).
    An opening removes speckle, a closing fills small holes (kernel sizes in pixels, 0 or 1 disables), then the
    largest 8-connected component is kept. ``score`` is the kept component's share of all the pixels that passed,
    so a low score says the colour range also matched other things.

    Args:
        hsv_range: ((h, s, v) low, (h, s, v) high), inclusive.
        depth_range_m: (near, far) inclusive gate on ``NavFrame.depth_m``; None disables the depth gate. Invalid
            depth (NaN, inf, <= 0) never passes the gate.
        open_px, close_px: elliptical kernel sizes of the opening and the closing.
        min_area_px: the smallest accepted component.
        label: the SurfaceMask label.
        fill_holes: fill the kept component's holes of at most this fraction of its area (0, the default: none):
            on a sticky trap its printed label, glare and the insects are holes in the colour range but part of
            the trap's outline (:func:`fill_small_holes`).

    Attributes:
        last_reason: why the last ``segment`` returned None (None after a success).
    """

    def __init__(self, hsv_range=((0, 0, 0), (179, 255, 255)), depth_range_m=(0.2, 19.0), open_px: int = 3,
                 close_px: int = 7, min_area_px: int = 100, label: str = "surface", fill_holes: float = 0.0):
        try:
            lo, hi = hsv_range
        except (TypeError, ValueError):
            raise ConfigError(f"color segmentor hsv_range: expected ((h, s, v), (h, s, v)), got {hsv_range!r}") \
                from None
        self.hsv_low = _hsv_triplet(lo, "hsv_range low")
        self.hsv_high = _hsv_triplet(hi, "hsv_range high")
        if self.hsv_low[1] > self.hsv_high[1] or self.hsv_low[2] > self.hsv_high[2]:
            raise ConfigError(f"color segmentor hsv_range: S and V low must be <= high, got {hsv_range!r} "
                              "(only the hue may wrap)")
        if depth_range_m is None:
            self.depth_range_m = None
        else:
            try:
                near, far = (float(x) for x in depth_range_m)
            except (TypeError, ValueError):
                raise ConfigError(f"color segmentor depth_range_m: expected (near, far), got {depth_range_m!r}") \
                    from None
            if not 0 <= near < far:
                raise ConfigError(f"color segmentor depth_range_m: expected 0 <= near < far, got {depth_range_m!r}")
            self.depth_range_m = (near, far)
        for name, v in (("open_px", open_px), ("close_px", close_px), ("min_area_px", min_area_px)):
            if int(v) != v or v < 0:
                raise ConfigError(f"color segmentor {name}: expected a non-negative integer, got {v!r}")
        self._open = _kernel(int(open_px))
        self._close = _kernel(int(close_px))
        self.min_area_px = int(min_area_px)
        self.label = str(label)
        self.fill_holes = _check_fill_holes(fill_holes, "color segmentor")
        self.last_reason: str | None = None

    @classmethod
    def from_scene(cls, scene, **kwargs) -> ColorSegmentor:
        """The segmentor for a simulated scene (anything with ``hsv_range`` and ``depth_range_m``)."""
        return cls(hsv_range=scene.hsv_range, depth_range_m=scene.depth_range_m, **kwargs)

    @property
    def wraps_hue(self) -> bool:
        return self.hsv_low[0] > self.hsv_high[0]

    def color_mask(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) uint8 0/255: pixels of ``rgb`` (H, W, 3) uint8 RGB inside the HSV range."""
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        (h0, s0, v0), (h1, s1, v1) = self.hsv_low, self.hsv_high
        if not self.wraps_hue:
            return cv2.inRange(hsv, (h0, s0, v0), (h1, s1, v1))
        return cv2.inRange(hsv, (h0, s0, v0), (179, s1, v1)) | cv2.inRange(hsv, (0, s0, v0), (h1, s1, v1))

    def depth_gate(self, depth_m: np.ndarray) -> np.ndarray:
        """(H, W) uint8 0/255: valid depth inside the depth range (comparisons with NaN are False)."""
        near, far = self.depth_range_m
        d = np.asarray(depth_m)
        with np.errstate(invalid="ignore"):
            ok = (d >= max(near, np.finfo(np.float32).tiny)) & (d <= far)
        return ok.view(np.uint8) * np.uint8(255)

    def segment(self, frame: NavFrame) -> SurfaceMask | None:
        rgb, depth = _check_frame(frame, need_depth=self.depth_range_m is not None)
        m = self.color_mask(rgb)
        if not m.any():
            self.last_reason = f"no pixel in the HSV range {self.hsv_low}..{self.hsv_high}"
            return None
        if depth is not None:
            m &= self.depth_gate(depth)
            if not m.any():
                self.last_reason = (f"no pixel in the HSV range has valid depth in "
                                    f"[{self.depth_range_m[0]:g}, {self.depth_range_m[1]:g}] m")
                return None
        if self._open is not None:
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, self._open)
        if self._close is not None:
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, self._close)
        surface, reason = _surface_from_mask(m > 0, self.min_area_px, None, self.label, self.fill_holes)
        self.last_reason = None if surface else f"colour/depth mask after clean-up: {reason}"
        return surface


# --- YOLO segmentation --------------------------------------------------------------------------------------------

def _check_common(conf: float, iou: float, select: str, min_area_px: int) -> None:
    if not 0.0 <= conf < 1.0:
        raise ConfigError(f"segmentor conf: expected 0 <= conf < 1, got {conf!r}")
    if not 0.0 < iou <= 1.0:
        raise ConfigError(f"segmentor iou: expected 0 < iou <= 1, got {iou!r}")
    if select not in SELECT_RULES:
        raise ConfigError(f"segmentor select: expected one of {SELECT_RULES}, got {select!r}")
    if int(min_area_px) != min_area_px or min_area_px < 0:
        raise ConfigError(f"segmentor min_area_px: expected a non-negative integer, got {min_area_px!r}")


@register("segmentor", "yolo-onnx", defaults=yolo.shipped_defaults("segmentor"))
class YoloOnnxSegmentor:
    """A YOLO v8/11 segmentation model exported to ONNX, run with ONNX Runtime (CPU); see :mod:`.yolo`.

    Per frame: letterbox to the model's input size, run, keep candidates whose best class score exceeds ``conf``
    (and whose class is in ``classes``), class-aware NMS at ``iou``, assemble each survivor's mask
    (``sigmoid(coeffs @ protos)`` resampled to the original image, cropped to its box, thresholded at
    ``mask_threshold``), pick one instance by ``select`` (:func:`select_instance`), keep its largest component.
    ``box_margin`` > 0 crops each mask to its box grown by that fraction of the box's width and height on every
    side instead of to the box itself (ultralytics' rule, 0): a box regressed short (a trunk's root flare, a car's
    bumper) then no longer cuts off mask the prototypes do carry; the largest-component step still drops what bleeds
    away from the instance. ``uncut`` (the default) then pushes out every crop side that still cuts its mask
    along a straight run (:func:`~microinspect.perception.yolo.assemble_uncut_masks`): on a surface larger than
    the training frames showed (a sticky trap filling a close-up photo) the box falls far short and a fixed
    margin still cuts the surface; a mask that ends inside its crop is unchanged.

    Args:
        checkpoint: path of the exported ``.onnx`` segmentation model (required; nothing is downloaded).
        conf: confidence threshold (the paper's default 0.27).
        iou: NMS IoU threshold (the paper's default 0.3).
        classes: class indices or names to keep (names need the checkpoint's metadata); None keeps all.
        select: instance selection rule, one of :data:`SELECT_RULES` (default ``score_area``).
        mask_threshold: mask probability threshold.
        box_margin: growth of the mask's crop box, as a fraction of the box size per side (0: crop to the box).
        uncut: regrow the crop where it cuts the mask (True), or keep the fixed crop (False).
        fill_holes: fill the surface's holes of at most this fraction of its area (0: none; see
            :func:`fill_small_holes`).
        min_area_px: the smallest accepted surface component.
        imgsz: input size for a model with a dynamic input shape (a fixed shape in the model wins).
        max_det: the most candidates kept after NMS.
        threads: ONNX Runtime intra-op threads (0: its default).

    Attributes:
        last_reason: why the last ``segment`` returned None.
        last_candidates: the number of instances after NMS in the last call (for logs).
    """

    def __init__(self, checkpoint, conf: float = 0.27, iou: float = 0.3, classes=None, select: str = "score_area",
                 mask_threshold: float = 0.5, box_margin: float = 0.0, min_area_px: int = 100, imgsz: int = 640,
                 max_det: int = 30, threads: int = 0, providers="auto", uncut: bool = True,
                 fill_holes: float = 0.0):
        _check_common(conf, iou, select, min_area_px)
        # providers: ONNX Runtime execution providers ("auto": TensorRT, CUDA, then CPU, as present).
        self.model = yolo.YoloOnnxModel(checkpoint, imgsz=imgsz, threads=threads, providers=providers)
        if len(self.model.session.get_outputs()) < 2:
            raise ConfigError(f"YOLO checkpoint '{self.model.path}' has one output; a segmentation model has two "
                              "(boxes and mask prototypes). Is this a detection model? Use it as a detector.")
        self.model.require_task("segment", "yolo-onnx segmentor",
                                "pass a segmentation checkpoint (e.g. models/yolo11n-seg-surface.onnx)")
        self.conf, self.iou, self.select = float(conf), float(iou), select
        self.class_ids = self.model.class_ids_for(classes)
        self.mask_threshold = float(mask_threshold)
        if not (math.isfinite(float(box_margin)) and 0.0 <= float(box_margin) <= 2.0):
            raise ConfigError(f"yolo-onnx segmentor box_margin={box_margin}: expected a fraction of the box size "
                              "between 0 (crop masks to their boxes) and 2")
        self.box_margin = float(box_margin)
        if not isinstance(uncut, bool | np.bool_):
            raise ConfigError(f"yolo-onnx segmentor uncut={uncut!r}: expected true (regrow a crop that cuts the "
                              "mask) or false (keep the fixed crop)")
        self.uncut = bool(uncut)
        self.fill_holes = _check_fill_holes(fill_holes, "yolo-onnx segmentor")
        self.min_area_px = int(min_area_px)
        self.max_det = int(max_det)
        self.last_reason: str | None = None
        self.last_candidates = 0

    def instances(self, rgb: np.ndarray, *, outputs=None) -> tuple[np.ndarray, yolo.Candidates, np.ndarray]:
        """All instances after NMS: masks (K, H, W) bool, the candidates, and boxes (K, 4) in image pixels.

        ``outputs``: this image's ``(outputs, letterbox)`` from ``self.model.run`` when already computed (a
        threshold sweep runs the network once and decodes it several ways).
        """
        rgb = yolo.check_image(rgb, "image")
        (pred, protos), lb = self._run(rgb) if outputs is None else self._check_outputs(*outputs)
        cand = yolo.decode_predictions(pred, nm=protos.shape[1], conf=self.conf, iou=self.iou,
                                       classes=self.class_ids, max_det=self.max_det)
        boxes = lb.boxes_to_image(cand.boxes_in)
        crop = boxes
        if self.box_margin > 0 and len(boxes):
            grow = (boxes[:, 2:] - boxes[:, :2]) * self.box_margin
            crop = np.concatenate([boxes[:, :2] - grow, boxes[:, 2:] + grow], axis=1)
        if self.uncut:
            masks, _ = yolo.assemble_uncut_masks(protos, cand.coeffs, crop, lb, self.mask_threshold)
        else:
            masks = yolo.assemble_masks(protos, cand.coeffs, crop, lb, self.mask_threshold)
        return masks, cand, boxes

    def _run(self, rgb):
        return self._check_outputs(*self.model.run(rgb))

    def _check_outputs(self, outs, lb):
        if len(outs) < 2 or np.ndim(outs[0]) != 3 or np.ndim(outs[1]) != 4:
            raise ConfigError(f"YOLO checkpoint '{self.model.path}': expected outputs (1, 4+nc+nm, N) and "
                              f"(1, nm, mh, mw), got shapes {[np.shape(o) for o in outs]}")
        return (outs[0], outs[1]), lb

    def segment(self, frame: NavFrame, *, outputs=None) -> SurfaceMask | None:
        """The surface in ``frame`` (None with :attr:`last_reason` when there is none); ``outputs`` as in
        :meth:`instances`."""
        rgb, _ = _check_frame(frame, need_depth=False)
        masks, cand, _ = self.instances(rgb, outputs=outputs)
        self.last_candidates = len(cand)
        if len(cand) == 0:
            self.last_reason = f"no instance above conf={self.conf:g}"
            return None
        k = select_instance(masks, cand.scores, self.select)
        if k is None:
            self.last_reason = f"{len(cand)} instance(s) above conf but every mask is empty"
            return None
        surface, reason = _surface_from_mask(masks[k], self.min_area_px, float(cand.scores[k]),
                                             self.model.class_name(cand.class_ids[k]), self.fill_holes)
        self.last_reason = None if surface else f"selected instance: {reason}"
        return surface


@register("segmentor", "ultralytics")
class UltralyticsSegmentor:
    """A YOLO segmentation ``.pt`` checkpoint run through the ultralytics package (optional extra).

    The ultralytics package is not a dependency of microinspect: ``pip install ultralytics`` pulls torch and
    **opencv-python**, which shadows the **opencv-contrib-python-headless** build this project needs
    (``cv2.legacy`` Median Flow, ``cv2.aruco``): both install a ``cv2`` package and the last one wins, so
    ``cv2.legacy`` can vanish. Keep contrib with either of:

    * install ultralytics, then reinstall contrib over it:
      ``pip install ultralytics && pip uninstall -y opencv-python && pip install --force-reinstall
      --no-deps opencv-contrib-python-headless``
    * or install ultralytics without its dependencies (``pip install --no-deps ultralytics``) and then the
      requirements that ``pip show ultralytics`` lists, except opencv-python (torch, torchvision, pillow, psutil,
      requests and, by version, polars or pandas and ultralytics-thop).

    Check with ``python -c "import cv2; cv2.legacy.TrackerMedianFlow_create()"``. Prefer exporting the model to
    ONNX once (``yolo export model=best.pt format=onnx``) and using the ``yolo-onnx`` backend, which needs
    neither torch nor ultralytics. The selection rule and largest-component step are the same as ``yolo-onnx``.

    Raises:
        MissingDependencyError: ultralytics is not installed.
        ConfigError: the checkpoint file does not exist.
    """

    def __init__(self, checkpoint, conf: float = 0.27, iou: float = 0.3, classes=None, select: str = "score_area",
                 min_area_px: int = 100, imgsz: int = 640, device: str | int = "cpu"):
        _check_common(conf, iou, select, min_area_px)
        try:
            from ultralytics import YOLO
        except ImportError:
            raise MissingDependencyError(
                "ultralytics", "yolo",
                "the ultralytics segmentor (.pt checkpoints; it pulls torch and opencv-python, so reinstall "
                "opencv-contrib-python-headless afterwards, see docs/perception.md; or export to ONNX and use "
                "'yolo-onnx')") from None
        path = Path(checkpoint).expanduser()
        if not path.is_file():
            raise ConfigError(f"ultralytics checkpoint not found: '{path}' (nothing is downloaded)")
        self.model = YOLO(str(path))
        self.conf, self.iou, self.select = float(conf), float(iou), select
        self.classes = classes
        self.min_area_px, self.imgsz, self.device = int(min_area_px), int(imgsz), device
        self.last_reason: str | None = None

    def segment(self, frame: NavFrame) -> SurfaceMask | None:
        rgb, _ = _check_frame(frame, need_depth=False)
        # ultralytics treats numpy images as BGR (OpenCV order)
        res = self.model.predict(np.ascontiguousarray(rgb[..., ::-1]), conf=self.conf, iou=self.iou,
                                 classes=self.classes, imgsz=self.imgsz, device=self.device, retina_masks=True,
                                 verbose=False)[0]
        if res.masks is None or len(res.masks) == 0:
            self.last_reason = f"no instance above conf={self.conf:g}"
            return None
        masks = res.masks.data.cpu().numpy() > 0.5
        if masks.shape[1:] != rgb.shape[:2]:  # retina masks should already be at image size; be safe
            masks = np.stack([cv2.resize(m.astype(np.uint8), rgb.shape[1::-1], interpolation=cv2.INTER_NEAREST) > 0
                              for m in masks])
        scores = res.boxes.conf.cpu().numpy()
        k = select_instance(masks, scores, self.select)
        if k is None:
            self.last_reason = "every instance mask is empty"
            return None
        label = str(res.names.get(int(res.boxes.cls[k]), int(res.boxes.cls[k])))
        surface, reason = _surface_from_mask(masks[k], self.min_area_px, float(scores[k]), label)
        self.last_reason = None if surface else f"selected instance: {reason}"
        return surface
