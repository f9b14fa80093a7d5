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

import cv2
import numpy as np

from microinspect.errors import ConfigError
from microinspect.interfaces import Detection
from microinspect.interfaces.registry import register
from microinspect.perception import tiling as tiling_mod
from microinspect.perception import yolo

POLARITIES = ("both", "bright", "dark")
#: Rec. 601 luma weights (RGB order): the sign of a target's luma difference decides bright or dark.
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def _positive(name: str, v, integer: bool = False) -> float:
    ok = isinstance(v, int | float) and np.isfinite(v) and v > 0 and (not integer or int(v) == v)
    if not ok:
        raise ConfigError(f"blob detector {name}: expected a positive {'integer' if integer else 'number'}, got {v!r}")
    return v


HsvRange = tuple[tuple[int, int, int], tuple[int, int, int]]


def _hsv_range(v, name: str) -> HsvRange | None:
    if v is None:
        return None
    try:
        lo, hi = v
        lo, hi = tuple(int(x) for x in lo), tuple(int(x) for x in hi)
        if len(lo) != 3 or len(hi) != 3:
            raise ValueError
    except (TypeError, ValueError):
        raise ConfigError(f"blob detector {name}: expected ((h, s, v), (h, s, v)), got {v!r}") from None
    if not (0 <= lo[0] <= 179 and 0 <= hi[0] <= 179 and all(0 <= x <= 255 for x in lo[1:] + hi[1:])
            and lo[1] <= hi[1] and lo[2] <= hi[2]):
        raise ConfigError(f"blob detector {name}: expected OpenCV HSV units (H 0-179, S and V 0-255, S and V low "
                          f"<= high; only H may wrap), got {v!r}")
    return lo, hi


def _in_hsv(rgb_colours: np.ndarray, rng: HsvRange) -> np.ndarray:
    """Which of the RGB colours (K, 3) lie in the HSV range (hue wrapping through 0 when low > high)."""
    hsv = cv2.cvtColor(np.clip(rgb_colours, 0, 255).astype(np.uint8)[None], cv2.COLOR_RGB2HSV)[0].astype(int)
    (h0, s0, v0), (h1, s1, v1) = rng
    h = hsv[:, 0]
    hue = (h >= h0) & (h <= h1) if h0 <= h1 else (h >= h0) | (h <= h1)
    return hue & (hsv[:, 1] >= s0) & (hsv[:, 1] <= s1) & (hsv[:, 2] >= v0) & (hsv[:, 2] <= v1)


#: Blob detector settings for the simulated scenes, tuned on rendered inspection frames of each scene (see
#: docs/perception.md for the recall and precision they reach). :meth:`BlobDetector.from_scene` adds the scene's
#: surface colour range as ``surface_hsv`` except for the scenes in :data:`NO_SURFACE_GATE`.
BLOB_PRESETS: dict[str, dict] = {
    # pale egg clusters and caterpillars on brown bark with dark fissures, dark knots and grey lichen patches:
    # bright only, low saturation, lichen is larger than any target; caterpillars are 2-4 cm long, ~9:1, and a
    # curved one lying diagonally fills 0.087 of its box (the tree's day-0 caterpillar00, missed at 0.1)
    "tree": {"polarity": "bright", "target_hsv": ((0, 0, 60), (179, 70, 255)), "min_contrast": 60.0,
             "max_area_px": 1500, "max_aspect": 12.0, "min_fill": 0.05},
    # pale thin scratches (aspect up to ~10), orange rust spots and dark dents on blue paint
    "car": {"polarity": "both", "background_px": 81, "min_contrast": 55.0, "min_area_px": 20, "max_area_px": 1500,
            "max_aspect": 12.0, "min_fill": 0.05},
    # pale whiteflies (4-8 px) and dark thrips and gnats on a yellow trap with a dark grid
    "trap": {"polarity": "both", "min_contrast": 45.0, "max_area_px": 200},
}
#: Scenes whose surface does not surround its targets in colour: on the tree, egg clusters often sit against dark
#: fissures outside the bark's HSV range, so the surface gate would drop them (and the colour gate suffices).
NO_SURFACE_GATE = frozenset({"tree"})


class BlobDetector:
    """Small blobs that stand out in colour or brightness from a smooth local background.

    1. Background: a median filter ``background_px`` wide (robust to the targets themselves as long as they
       cover well under half of the window), computed on the image shrunk by ``background_scale`` for speed
       and resized back.
    2. Contrast: the colour distance ``|rgb - background|`` (Euclidean over R, G, B, grey levels), so a white
       fly on a yellow trap (mostly a blue-channel difference) stands out as well as a dark egg on pale bark.
       ``polarity`` keeps targets brighter (``bright``), darker (``dark``) or either (``both``) than the
       background, by the sign of their luma difference. Bright and dark pixels form separate components, so a
       pale target touching a dark line (a trap's grid, a bark fissure) is not swallowed by it.
    3. Threshold: ``max(min_contrast, k_noise x median contrast)``; the median contrast of the image measures
       how much the surface texture itself differs from its background, so a rougher texture raises the bar. A
       noise-like texture reaches about 7 times its median contrast once in a megapixel, hence the default 8:
       targets must stand out more than the texture's own extremes.
    4. Connected components (8-connected) with size and shape limits: area in ``[min_area_px, max_area_px]``,
       bounding-box aspect at most ``max_aspect``, fill (area / box area) at least ``min_fill``.
    5. Optional colour gates (OpenCV HSV units, a hue range with low > high wraps through 0): the component's
       mean colour in ``target_hsv``; the pixels just outside its box (3 px beyond each side) in ``surface_hsv``
       on at least ``surface_sides`` of the four sides (the target sits on the inspected surface: a corner of
       the surface against the sky or a tyre is not a target).
    6. Score: ``peak / (peak + threshold)`` with the component's peak contrast: 0.5 at the threshold, towards 1
       for strong targets.

    All sizes are in pixels of the image passed in. For the simulation rig (fx 6089 px at 1.5 m, 1 mm = 4 px)
    the defaults take 3-20 px wide compact targets. :data:`BLOB_PRESETS` holds settings for the simulated scenes
    (:meth:`with_preset`, :meth:`from_scene`; from the registry ``create("detector", "blob", preset="tree")``).

    Args:
        polarity: ``both``, ``bright`` or ``dark``.
        background_px: median window of the background estimate (full-resolution pixels).
        background_scale: resolution of the background estimate (1 = full; 0.25 is ~10x faster).
        min_contrast: the lowest contrast threshold, grey levels.
        k_noise: the threshold in multiples of the median contrast.
        min_area_px, max_area_px: component area limits.
        max_aspect: the largest bounding-box aspect ratio (long side / short side).
        min_fill: the smallest area / bounding-box area.
        target_hsv: ((h, s, v) low, (h, s, v) high) for the component's mean colour, or None.
        surface_hsv: ((h, s, v) low, (h, s, v) high) of the surface around a target, or None.
        surface_sides: on how many of the four sides the surface must be seen.
        max_detections: the most detections returned (strongest first).
        label: the Detection label.
    """

    def __init__(self, polarity: str = "both", background_px: int = 41, background_scale: float = 0.25,
                 min_contrast: float = 30.0, k_noise: float = 8.0, min_area_px: int = 6, max_area_px: int = 600,
                 max_aspect: float = 3.0, min_fill: float = 0.3, target_hsv=None, surface_hsv=None,
                 surface_sides: int = 4, max_detections: int = 500, label: str = "target"):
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
        self.target_hsv = _hsv_range(target_hsv, "target_hsv")
        self.surface_hsv = _hsv_range(surface_hsv, "surface_hsv")
        if surface_sides not in (1, 2, 3, 4):
            raise ConfigError(f"blob detector surface_sides: expected 1..4, got {surface_sides!r}")
        self.surface_sides = int(surface_sides)
        self.max_detections = int(max_detections)
        self.label = str(label)
        #: the contrast threshold used by the last ``detect`` (grey levels), for logs and tuning
        self.last_threshold: float | None = None

    @classmethod
    def with_preset(cls, preset: str, **kwargs) -> BlobDetector:
        """The settings of :data:`BLOB_PRESETS` ``[preset]``, with keyword arguments overriding them."""
        if preset not in BLOB_PRESETS:
            raise ConfigError(f"blob detector preset: expected one of {sorted(BLOB_PRESETS)}, got {preset!r}")
        return cls(**{**BLOB_PRESETS[preset], **kwargs})

    @classmethod
    def from_scene(cls, scene, **kwargs) -> BlobDetector:
        """The detector for a simulated scene (anything with ``name`` and ``hsv_range``): its preset when there is
        one and the scene's surface colour range as ``surface_hsv``; keyword arguments override both."""
        kw = dict(kwargs)
        if scene.name not in NO_SURFACE_GATE:
            kw.setdefault("surface_hsv", scene.hsv_range)
        return cls.with_preset(scene.name, **kw) if scene.name in BLOB_PRESETS else cls(**kw)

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
        if not m.any():
            return []
        found: list[tuple[float, tuple[float, float, float, float]]] = []
        if self.polarity in ("both", "bright"):
            found += self._components(m & (luma > 0), c, rgb)
        if self.polarity in ("both", "dark"):
            found += self._components(m & (luma <= 0), c, rgb)
        found.sort(key=lambda f: -f[0])
        return [Detection(bbox=b, score=float(p / (p + thr)), label=self.label)
                for p, b in found[: self.max_detections]]

    def _components(self, m: np.ndarray, c: np.ndarray, rgb: np.ndarray) \
            -> list[tuple[float, tuple[float, float, float, float]]]:
        """(peak contrast, bbox in pixel-centre coordinates) of the components of ``m`` that pass the limits."""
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
        idx = np.flatnonzero((area >= self.min_area_px) & (area <= self.max_area_px) & (aspect <= self.max_aspect)
                             & (fill >= self.min_fill))
        if len(idx) and self.surface_hsv is not None:
            # the surface must surround the component: look just outside its box on each side (a component at the
            # edge of the surface, where the sky or a tyre begins, has a side off it)
            H, W = m.shape
            cx, cy = (x[idx] + w[idx] // 2), (y[idx] + h[idx] // 2)
            gap = 3
            px = np.stack([x[idx] - gap, x[idx] + w[idx] - 1 + gap, cx, cx], 1).clip(0, W - 1)
            py = np.stack([cy, cy, y[idx] - gap, y[idx] + h[idx] - 1 + gap], 1).clip(0, H - 1)
            on = _in_hsv(rgb[py.ravel(), px.ravel()], self.surface_hsv).reshape(-1, 4)
            idx = idx[on.sum(axis=1) >= self.surface_sides]
        out, means = [], []
        for i in idx:
            # per component from its own small box (scipy.ndimage.maximum over the labels of the whole image sorts
            # every pixel: ~100 ms at 1280x720)
            sl = (slice(y[i], y[i] + h[i]), slice(x[i], x[i] + w[i]))
            own = labels[sl] == i + 1
            means.append(rgb[sl][own].mean(axis=0))
            # component pixels x..x+w-1 span [x - 0.5, x + w - 0.5] in pixel-centre coordinates
            box = tuple(float(v) - 0.5 for v in (x[i], y[i], x[i] + w[i], y[i] + h[i]))
            out.append((float(c[sl][own].max()), box))
        if out and self.target_hsv is not None:
            keep = _in_hsv(np.array(means), self.target_hsv)
            out = [o for o, k in zip(out, keep, strict=True) if k]
        return out


@register("detector", "blob", forwards_to=BlobDetector)
def blob_detector(preset: str | None = None, **kwargs) -> BlobDetector:
    """Registry factory: a :class:`BlobDetector`, from a preset of :data:`BLOB_PRESETS` when one is named."""
    return BlobDetector(**kwargs) if preset is None else BlobDetector.with_preset(preset, **kwargs)



@register("detector", "yolo-onnx", defaults=yolo.shipped_defaults("detector"))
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
        providers: ONNX Runtime execution providers ("auto": TensorRT, CUDA, then CPU, as present).
        tiling: ``off`` (the default: letterbox the whole image into the input, shrinking a larger one), ``auto``
            (tile an image larger than the input) or ``on`` (always tile): overlapping input-sized tiles run at
            1:1 and merged by NMS across tiles (:mod:`microinspect.perception.tiling`).
        tile_overlap_px: the least overlap of neighbouring tiles, pixels of the resized image; at least the largest
            target's size (a box shorter than this, cut by an inner tile edge, is dropped for the whole one in
            the neighbouring tile).
        tile_scale: resize factor applied before tiling (1: native resolution; 0.5 halves targets and tiles).
    """

    def __init__(self, checkpoint, conf: float = 0.05, iou: float = 0.1, classes=None, imgsz: int = 640,
                 max_det: int = 300, threads: int = 0, providers="auto", tiling: str = "off",
                 tile_overlap_px: int = 96, tile_scale: float = 1.0):
        if not 0.0 <= conf < 1.0:
            raise ConfigError(f"detector conf: expected 0 <= conf < 1, got {conf!r}")
        if not 0.0 < iou <= 1.0:
            raise ConfigError(f"detector iou: expected 0 < iou <= 1, got {iou!r}")
        self.model = yolo.YoloOnnxModel(checkpoint, imgsz=imgsz, threads=threads, providers=providers)
        self.model.require_task("detect", "yolo-onnx detector",
                                "pass a detection checkpoint (e.g. models/yolo11n-microtargets.onnx); a segmentation "
                                "model belongs to --segmentor yolo-onnx")
        self.conf, self.iou, self.max_det = float(conf), float(iou), int(max_det)
        self.class_ids = self.model.class_ids_for(classes)
        self.tiling, self.tile_overlap_px, self.tile_scale = tiling_mod.check_tiling(
            tiling, tile_overlap_px, tile_scale, self.model.input_hw)
        #: the number of tiles the last ``detect`` ran (1 without tiling)
        self.last_tiles = 0

    def _decode(self, outs, lb) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pred = outs[0]
        if np.ndim(pred) != 3:
            raise ConfigError(f"YOLO checkpoint '{self.model.path}': expected output (1, 4 + nc, N), got "
                              f"{[np.shape(o) for o in outs]}")
        # A segmentation model also works as a detector: its mask coefficients follow the class scores.
        nm = int(np.shape(outs[1])[1]) if len(outs) > 1 and np.ndim(outs[1]) == 4 else 0
        cand = yolo.decode_predictions(pred, nm=nm, conf=self.conf, iou=self.iou, classes=self.class_ids,
                                       max_det=self.max_det)
        return lb.boxes_to_image(cand.boxes_in), cand.scores, cand.class_ids

    def _tiled(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Boxes (image pixels), scores, classes by tiles; None when this image is not to be tiled."""
        if self.tiling == "off":
            return None
        h, w = rgb.shape[:2]
        s = self.tile_scale
        sh, sw = max(1, round(h * s)), max(1, round(w * s))
        H, W = self.model.input_hw
        if self.tiling == "auto" and sh <= H and sw <= W:
            return None
        img = rgb if (sh, sw) == (h, w) else cv2.resize(
            rgb, (sw, sh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        tiles = tiling_mod.tile_grid((sh, sw), (H, W), self.tile_overlap_px)
        per_tile = [self._decode(*self.model.run_native(img[t.y0:t.y0 + t.h, t.x0:t.x0 + t.w])) for t in tiles]
        self.last_tiles = len(tiles)
        boxes, scores, cls = tiling_mod.merge_tiles(per_tile, tiles, (sh, sw), self.tile_overlap_px, self.iou,
                                                    max_det=self.max_det)
        boxes = boxes / [sw / w, sh / h, sw / w, sh / h]
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0.0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0.0, h)
        return boxes, scores, cls

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        rgb = yolo.check_image(rgb, "inspection image")
        found = self._tiled(rgb)
        if found is None:
            self.last_tiles = 1
            found = self._decode(*self.model.run(rgb))
        boxes, scores, class_ids = found
        out = []
        for b, s, c in zip(boxes, scores, class_ids, strict=True):
            if b[2] <= b[0] or b[3] <= b[1]:
                continue  # entirely in the padding
            out.append(Detection(bbox=tuple(float(v) - 0.5 for v in b), score=float(s),  # edge -> centre coords
                                 label=self.model.class_name(c)))
        return out
